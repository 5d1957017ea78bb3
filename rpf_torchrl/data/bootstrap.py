"""Bootstrapped experience replay for the ensemble RPF agent (Hoel, Tram, Sjöberg 2020, Alg. 1, III-G).

Algorithm 1 gives every ensemble member ``k`` its own replay memory ``m_k``: each new experience is
added to ``m_k`` with probability ``p_add``, and member ``k`` trains on mini-batches drawn uniformly
from ``m_k``. As the paper notes, this can be done with negligibly more memory than one shared buffer;
:class:`BootstrapReplayBuffer` does exactly that:

* **one** shared :class:`~torchrl.data.LazyTensorStorage` holds every transition once, together with
  its ``bootstrap_mask`` ``[K]`` bool drawn ``~ Bernoulli(p_add)`` per member at :meth:`extend` time
  (``mask[k]`` is "this transition is in ``m_k``"); the mask is the only memory beyond a plain buffer.
  For ``K <= 63`` it is stored bit-packed in one integer per transition (key ``bootstrap_bits``:
  int16 for K <= 15, i.e. 2 bytes for the paper's K = 10, small enough to stay in cache, which is what
  makes sampling cheap); for larger ``K`` as the ``[K]`` bool itself (key ``bootstrap_mask``).
  :meth:`~BootstrapReplayBuffer.get_bootstrap_mask` / :meth:`~BootstrapReplayBuffer.set_bootstrap_mask`
  read and write it as ``[N, K]`` bool either way;
* :class:`BootstrapSampler` (a TorchRL :class:`~torchrl.data.replay_buffers.Sampler`) returns a
  *member-aligned* index ``[K, M]`` whose row ``k`` is ``M`` i.i.d. uniform draws (with replacement)
  from member ``k``'s transitions, by vectorised rejection sampling — the cost does not depend on the
  number of stored transitions;
* the last transition of an episode that ended by the time limit (``("next", "truncated")`` True and
  ``("next", "terminated")`` False) is not stored (paper Sect. III-G), see
  :meth:`BootstrapReplayBuffer.extend`.

Keys read at :meth:`~BootstrapReplayBuffer.extend` (``[N]`` or any ``[*B]`` batch, flattened to
``[N]``): ``("next", "truncated")`` ``[*B, 1]`` bool and ``("next", "terminated")`` ``[*B, 1]`` bool
(only with ``drop_truncated=True``; both optional); every other key is stored untouched.
Keys written (storage): ``bootstrap_bits`` ``[N]`` int (or ``bootstrap_mask`` ``[N, K]`` bool for
K > 63), ``index`` (TorchRL's storage index).
:meth:`~BootstrapReplayBuffer.sample` returns a TensorDict of batch ``[K, M]`` with every stored key
(e.g. ``observation`` ``[K, M, 27]``), ``bootstrap_mask`` ``[K, M, K]`` and ``index`` ``[K, M]``
(int64 storage indices).

Packed sample cache (optional, only with ``sample_keys``): :meth:`~BootstrapReplayBuffer.sample` of a
large buffer is dominated by one scattered gather per returned key. With ``sample_keys`` the buffer
therefore keeps, by default, a byte-exact *copy* of those keys' rows side by side in one contiguous
``[capacity, D]`` buffer (:class:`_PackedRows`; each field's raw bytes, no value conversion), so that a
sample is ONE row gather plus a view per key; the indices, values and dtypes returned are exactly those
of the generic path (the returned tensors are views of one ``[K, M, D]`` block instead of separate
contiguous tensors). It costs ``D`` bytes per storage slot: for the loss keys (``observation``,
``action``, ``("next", ...)`` observation / action_mask / reward / done / terminated) D = 240 bytes,
i.e. about 120 MB at the paper's capacity of 500k, on top of the transitions themselves. It is a cache,
not part of the replay memory: the paper's "negligible memory beyond a plain buffer" is about the
bootstrap masks (2 bytes per transition), which is unchanged, and the cache is off without
``sample_keys`` or with ``packed_cache=False``. It is kept in sync by :meth:`~BootstrapReplayBuffer.extend`
and :meth:`~BootstrapReplayBuffer.set_bootstrap_mask`, and rebuilt (once, O(N)) whenever a cached
storage leaf was replaced or written any other way (``loads``, ``load_state_dict``, direct storage
writes: detected through the tensors' identities and version counters); it is never saved.

Reproducibility: two ``torch.Generator`` s, both derived from ``seed`` — the buffer's generator
(TorchRL's ``generator=``, used by the sampler) and the sampler's mask generator. Neither touches the
global RNG. Both states are saved by :meth:`~torchrl.data.ReplayBuffer.dumps` /
:meth:`~torchrl.data.ReplayBuffer.state_dict`, so a restored buffer continues exactly where the
original would have.
"""

from __future__ import annotations

import json
import math
import mmap
from collections import OrderedDict
from pathlib import Path
from typing import Any, Sequence

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey, unravel_key
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.data.replay_buffers.samplers import Sampler
from torchrl.data.replay_buffers.storages import Storage

__all__ = ["BootstrapSampler", "BootstrapReplayBuffer", "check_memmap_sizes", "make_bootstrap_replay_buffer"]

MASK_KEY = "bootstrap_mask"
BITS_KEY = "bootstrap_bits"
MAX_PACKED_MEMBERS = 63


def _check_int(name: str, value, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        raise ValueError(f"{name} must be an int >= {minimum}, got {value!r}")
    return int(value)


def _check_p_add(value) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not (0.0 < value <= 1.0):
        raise ValueError(f"p_add must be a float in (0, 1], got {value!r}")
    return float(value)


def _new_generator(seed: int | None) -> torch.Generator:
    g = torch.Generator()
    if seed is None:
        g.seed()  # non-deterministic, from the OS; never the global torch RNG
    else:
        g.manual_seed(int(seed))
    return g


class BootstrapSampler(Sampler):
    """Member-aligned bootstrap sampler: row ``k`` of an ``[K, M]`` index is drawn from member ``k``'s subset.

    Member ``k``'s subset is the set of filled storage slots ``i`` whose mask has member ``k`` (bit
    ``k`` of ``storage["bootstrap_bits"][i]``, or ``storage["bootstrap_mask"][i, k]`` for K > 63).
    :meth:`sample` uses rejection sampling, vectorised over members: draw ``C`` uniform candidate
    slots per member (``C`` fixed by ``batch_size`` and ``p_add`` only, see
    :meth:`candidates_per_member`), keep those in the member's subset, take the first ``M`` per row.
    Kept candidates of an i.i.d. uniform stream are i.i.d. uniform on the subset, so every row is
    ``M`` uniform draws with replacement from ``m_k``. Rows still short (rare: ``C`` is ``M/p_add``
    plus four binomial standard deviations) are redrawn, only for those rows. After ``max_rounds``
    unlucky rounds the sampler checks the member's subset exactly (one O(N) pass, only then), raises
    if it is empty and otherwise completes the row exactly. No work grows with the storage size in
    the normal path: :attr:`last_num_candidates` reports the number of candidates drawn.

    The sampler also owns the bootstrap masks' generator and their storage format: :meth:`draw_masks`
    returns the ``[N, K]`` Bernoulli(``p_add``) masks for ``N`` new transitions, :meth:`encode` /
    :meth:`decode` convert them to / from what is stored under :attr:`storage_key`. The generator's
    state is part of :meth:`state_dict` / :meth:`dumps`.

    Keyword Args:
        num_members (int): K, ensemble size (>= 1). Default 10 (paper, Table II).
        p_add (float): probability that a transition is added to each member's memory, in (0, 1].
            Default 0.5 (Table II). With 1 every mask is all True (the DQN baseline).
        mask_seed (int, optional): seed of the mask generator. ``None``: seeded from the OS.
        max_rounds (int): rejection rounds before the exact fallback. Default 8.

    >>> from tensordict import TensorDict
    >>> from torchrl.data import LazyTensorStorage
    >>> storage = LazyTensorStorage(100)
    >>> sampler = BootstrapSampler(num_members=3, p_add=0.5, mask_seed=0)
    >>> masks = sampler.draw_masks(50)
    >>> storage.set(torch.arange(50), TensorDict({sampler.storage_key: sampler.encode(masks)}, batch_size=[50]))
    >>> sampler._rng = torch.Generator().manual_seed(0)
    >>> index, info = sampler.sample(storage, 8)
    >>> index.shape
    torch.Size([3, 8])
    >>> bool(masks[index].diagonal(dim1=0, dim2=2).all())  # row k only from member k's transitions
    True
    """

    def __init__(
        self,
        *,
        num_members: int = 10,
        p_add: float = 0.5,
        mask_seed: int | None = None,
        max_rounds: int = 8,
    ) -> None:
        self.num_members = _check_int("num_members", num_members, 1)
        self.p_add = _check_p_add(p_add)
        self.packed = self.num_members <= MAX_PACKED_MEMBERS
        self.storage_key = BITS_KEY if self.packed else MASK_KEY
        K = self.num_members
        self.bits_dtype = torch.int16 if K <= 15 else torch.int32 if K <= 31 else torch.int64
        self.max_rounds = _check_int("max_rounds", max_rounds, 1)
        self._mask_rng = _new_generator(mask_seed)
        self.last_num_candidates = 0
        self.last_num_rounds = 0
        self.last_used_fallback = False

    # ------------------------------------------------------------------ masks
    def draw_masks(self, n: int) -> torch.Tensor:
        """``[n, K]`` bool, i.i.d. Bernoulli(``p_add``), from the sampler's own mask generator."""
        return torch.rand(n, self.num_members, generator=self._mask_rng) < self.p_add

    def encode(self, mask: torch.Tensor) -> torch.Tensor:
        """``[*N, K]`` bool → what is stored: ``[*N]`` packed ints (bit ``k`` = member ``k``), or the mask."""
        if mask.shape[-1] != self.num_members or mask.dtype != torch.bool:
            raise ValueError(f"expected a [..., {self.num_members}] bool mask, got {mask.dtype} {tuple(mask.shape)}")
        if not self.packed:
            return mask
        weights = torch.ones((), dtype=torch.int64) << torch.arange(self.num_members)
        return (mask.to(torch.int64) * weights).sum(-1).to(self.bits_dtype)

    def decode(self, stored: torch.Tensor) -> torch.Tensor:
        """Inverse of :meth:`encode`: ``[*N, K]`` bool."""
        if not self.packed:
            return stored
        shifts = torch.arange(self.num_members, dtype=stored.dtype)
        return ((stored.unsqueeze(-1) >> shifts) & 1).to(torch.bool)

    def _hits(self, stored: torch.Tensor, cand: torch.Tensor, members: torch.Tensor) -> torch.Tensor:
        # [R, C] bool: is candidate slot cand[r, c] in member members[r]'s subset.
        if self.packed:
            bit = torch.ones((), dtype=stored.dtype) << members.to(stored.dtype)
            return (stored[cand] & bit).to(torch.bool)
        return stored.view(-1)[cand * self.num_members + members]

    def _member_bits(self, dtype: torch.dtype) -> torch.Tensor:
        # [K, 1]: member k's bit (1 << k), cached.
        cache = self.__dict__.get("_member_bits_cache")
        if cache is None or cache.dtype != dtype:
            K = self.num_members
            cache = torch.ones((), dtype=dtype) << torch.arange(K, dtype=dtype).unsqueeze(1)
            self.__dict__["_member_bits_cache"] = cache
        return cache

    def _member_column(self, stored: torch.Tensor, n: int, k: int) -> torch.Tensor:
        # [n] bool, member k's subset over the filled storage: O(N), used by the exact fallback only.
        if self.packed:
            return ((stored[:n] >> k) & 1).to(torch.bool)
        return stored[:n, k]

    # --------------------------------------------------------------- sampling
    def candidates_per_member(self, batch_size: int) -> int:
        """Candidates drawn per member in the first round: ``⌈(M + 4·√(M(1−p))) / p⌉``.

        The number of hits is ~ Binomial(C, p_add); this C puts ``M`` about four standard deviations
        below its mean, so a second round is needed for roughly one row in several thousand. It
        depends only on ``M`` and ``p_add``, never on the storage size.
        """
        p = self.p_add
        return int(math.ceil((batch_size + 4.0 * math.sqrt(batch_size * (1.0 - p))) / p))

    def _stored_masks(self, storage: Storage) -> torch.Tensor:
        # The storage's full-capacity mask tensor (a view, no copy); only candidates' entries are read.
        key = self.storage_key
        data = getattr(storage, "_storage", None)
        if not isinstance(data, TensorDictBase):
            raise TypeError(
                f"BootstrapSampler needs a TensorDict tensor storage (e.g. LazyTensorStorage), got {type(storage).__name__}"
            )
        stored = _leaf(data, (key,))
        if stored is None:
            raise KeyError(
                f"storage has no {key!r} entry: fill it through BootstrapReplayBuffer.extend, which draws the masks"
            )
        if self.packed and stored.dtype != self.bits_dtype:
            raise ValueError(f"stored {key!r} is {stored.dtype}, expected {self.bits_dtype} for K={self.num_members}")
        if not self.packed and stored.shape[-1] != self.num_members:
            raise ValueError(
                f"stored {key!r} has {stored.shape[-1]} members but the sampler has num_members={self.num_members}"
            )
        return stored

    def sample(self, storage: Storage, batch_size: int) -> tuple[torch.Tensor, dict]:
        n = len(storage)
        if n == 0:
            raise RuntimeError("Cannot sample from an empty BootstrapReplayBuffer.")
        K, M = self.num_members, int(batch_size)
        stored = self._stored_masks(storage)
        C = self._candidates(M)
        # Round 1, all members at once: C candidates per member; row k keeps its first M hits, in draw
        # order. ``count`` is the running number of hits along a row (non-decreasing), so the j-th hit
        # is at the first position where count >= j: one searchsorted for all rows and j = 1..M, then
        # one gather (no sort, no boolean indexing). The row has >= M hits iff its M-th position is < C.
        cand = torch.randint(n, (K, C), generator=self._rng)
        self.last_num_candidates, self.last_num_rounds, self.last_used_fallback = K * C, 1, False
        if self.packed:
            hit_bits = _take(stored, cand) & self._member_bits(stored.dtype)
            if self.bits_dtype == torch.int64:  # bit k up to 2**62: count hits as 0 / 1 (no overflow)
                hit = hit_bits.bool()
                count, targets = hit.cumsum(1), self._targets(M, None)
            else:  # a hit of member k is worth 1 << k: count in units of it, one op less
                hit = None
                count, targets = hit_bits.cumsum(1), self._targets(M, stored.dtype)
        else:
            hit = _take(stored, cand * K + self._member_offsets())  # [N, K] bool: entry (i, k) is i * K + k
            count, targets = hit.cumsum(1), self._targets(M, None)
        pos = torch.searchsorted(count, targets)
        if int(pos.max()) < C:  # rows' positions increase: the max is the M-th hits' max
            return cand.gather(1, pos), {}
        if hit is None:
            hit = hit_bits.bool()
        return self._complete_rows(stored, n, M, C, cand, hit), {}

    def _targets(self, batch_size: int, bits_dtype: torch.dtype | None) -> torch.Tensor:
        # [K, M] int64: j = 1..M per row, times member k's bit (1 << k) for the packed count; cached.
        cache = self.__dict__.setdefault("_targets_cache", {})
        key = (batch_size, bits_dtype)
        targets = cache.get(key)
        if targets is None:
            targets = torch.arange(1, batch_size + 1).expand(self.num_members, batch_size)
            if bits_dtype is not None:
                targets = targets * self._member_bits(bits_dtype).to(torch.int64)
            targets = cache[key] = targets.contiguous()
        return targets

    def _candidates(self, batch_size: int) -> int:
        # candidates_per_member, cached per batch size (sample() is called with the same M every time)
        cache = self.__dict__.setdefault("_candidates_cache", {})
        C = cache.get(batch_size)
        if C is None:
            C = cache[batch_size] = self.candidates_per_member(batch_size)
        return C

    def _member_offsets(self) -> torch.Tensor:
        # [K, 1]: k, the column of member k in the flat [N * K] bool mask (unpacked format), cached.
        cache = self.__dict__.get("_member_offsets_cache")
        if cache is None:
            cache = self.__dict__["_member_offsets_cache"] = torch.arange(self.num_members).unsqueeze(1)
        return cache

    def _complete_rows(self, stored, n, M, C, cand, hit) -> torch.Tensor:
        # Slow path (rare): rows with fewer than M hits keep their hits, in order, then get more rounds.
        K, g = self.num_members, self._rng
        index = torch.zeros(K, M, dtype=torch.long)
        filled = torch.zeros(K, dtype=torch.long)

        def place(rows: torch.Tensor, cand: torch.Tensor, hit: torch.Tensor) -> None:
            rank = filled[rows].unsqueeze(1) + hit.cumsum(1) - 1
            take = hit & (rank < M)
            r, c = take.nonzero(as_tuple=True)
            index[rows[r], rank[r, c]] = cand[r, c]
            filled[rows] = torch.clamp(filled[rows] + hit.sum(1), max=M)

        place(torch.arange(K), cand, hit)
        for _ in range(self.max_rounds - 1):
            rows = (filled < M).nonzero(as_tuple=True)[0]
            if rows.numel() == 0:
                return index
            cand = torch.randint(n, (rows.numel(), C), generator=g)
            place(rows, cand, self._hits(stored, cand, rows.unsqueeze(1)))
            self.last_num_candidates += rows.numel() * C
            self.last_num_rounds += 1
        rows = (filled < M).nonzero(as_tuple=True)[0]
        for k in rows.tolist():  # exact fallback: only a member with (almost) no transitions gets here
            self.last_used_fallback = True
            members_k = self._member_column(stored, n, k).nonzero(as_tuple=True)[0]
            if members_k.numel() == 0:
                raise RuntimeError(
                    f"ensemble member {k} has no transitions in the replay buffer (size {n}, "
                    f"p_add={self.p_add}); add more data before sampling"
                )
            need = M - int(filled[k])
            draw = torch.randint(members_k.numel(), (need,), generator=g)
            index[k, int(filled[k]) :] = members_k[draw]
            filled[k] = M
        return index

    # ------------------------------------------------------------ TorchRL API
    def _empty(self) -> None:
        # The masks live in the storage and are emptied with it; the generator keeps running.
        return

    def state_dict(self) -> dict[str, Any]:
        return OrderedDict(
            num_members=self.num_members,
            p_add=self.p_add,
            mask_rng_state=self._mask_rng.get_state().clone(),
        )

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        if int(state_dict["num_members"]) != self.num_members or float(state_dict["p_add"]) != self.p_add:
            raise ValueError(
                f"sampler state has num_members={state_dict['num_members']}, p_add={state_dict['p_add']}; "
                f"this sampler has num_members={self.num_members}, p_add={self.p_add}"
            )
        self._mask_rng.set_state(torch.as_tensor(state_dict["mask_rng_state"], dtype=torch.uint8).clone())

    def dumps(self, path) -> None:
        path = Path(path)
        path.mkdir(exist_ok=True, parents=True)
        torch.save(dict(self.state_dict()), path / "bootstrap_sampler.pt")

    def loads(self, path) -> None:
        self.load_state_dict(torch.load(Path(path) / "bootstrap_sampler.pt", weights_only=True))

    def __repr__(self) -> str:
        return f"{type(self).__name__}(num_members={self.num_members}, p_add={self.p_add})"


class BootstrapReplayBuffer(TensorDictReplayBuffer):
    """Shared-storage bootstrapped replay memory; :meth:`sample` returns a member-aligned ``[K, M]`` batch.

    See the module docstring for the keys. ``rb.sample()`` row ``k`` holds ``batch_size`` transitions
    drawn uniformly with replacement from member ``k``'s memory ``m_k`` (transitions whose
    ``bootstrap_mask[k]`` is True), plus their storage ``index`` ``[K, M]``.

    Keyword Args:
        capacity (int): storage size (>= 1), shared by all members. Default 500_000 (Table II). When
            full, the oldest transition (and its mask) is overwritten.
        num_members (int): K (>= 1). Default 10.
        p_add (float): in (0, 1]. Default 0.5. ``p_add=1`` (masks all True) with ``num_members=1``
            is the DQN baseline's plain uniform replay.
        batch_size (int): M, per-member mini-batch (>= 1). Default 32.
        seed (int, optional): seeds both generators (sampling and masks). ``None``: from the OS.
        drop_truncated (bool): do not store time-limit transitions (``truncated & ~terminated``),
            paper Sect. III-G. Default True.
        truncated_key, terminated_key (NestedKey): where those flags are read.
            Defaults ``("next", "truncated")``, ``("next", "terminated")``.
        sample_keys (list of NestedKey, optional): keys :meth:`sample` returns (plus ``index``);
            ``None`` (default) returns every stored key. Everything is stored either way; restricting
            the sample to what the loss reads (``loss.in_keys``) saves memory traffic per update, and
            (by default) turns on the packed sample cache, see ``packed_cache``.
        packed_cache (bool, optional): keep the packed copy of the ``sample_keys`` rows that makes
            :meth:`sample` one gather (module docstring, "Packed sample cache"). ``None`` (default): on
            with ``sample_keys`` for an in-memory storage (not memory-mapped or shared between
            processes, whose writes this process would not see); ``True``: on with ``sample_keys`` for
            any TensorDict tensor storage; ``False``: off. Never changes what :meth:`sample` returns.
        storage (Storage, optional): replaces the default ``LazyTensorStorage(capacity)`` (must be a
            TensorDict tensor storage, e.g. ``LazyMemmapStorage``).
        **kwargs: forwarded to :class:`~torchrl.data.TensorDictReplayBuffer` (e.g. ``transform``).

    >>> from tensordict import TensorDict
    >>> rb = BootstrapReplayBuffer(capacity=1000, num_members=4, batch_size=8, seed=0)
    >>> td = TensorDict({"observation": torch.randn(100, 27),
    ...                  ("next", "truncated"): torch.zeros(100, 1, dtype=torch.bool),
    ...                  ("next", "terminated"): torch.zeros(100, 1, dtype=torch.bool)}, [100])
    >>> td["next", "truncated"][-1] = True  # a timeout: not stored
    >>> rb.extend(td).shape
    torch.Size([99])
    >>> batch = rb.sample()
    >>> batch.batch_size, batch["observation"].shape, batch["index"].shape
    (torch.Size([4, 8]), torch.Size([4, 8, 27]), torch.Size([4, 8]))
    """

    def __init__(
        self,
        *,
        capacity: int = 500_000,
        num_members: int = 10,
        p_add: float = 0.5,
        batch_size: int = 32,
        seed: int | None = None,
        drop_truncated: bool = True,
        truncated_key: NestedKey = ("next", "truncated"),
        terminated_key: NestedKey = ("next", "terminated"),
        sample_keys: Sequence[NestedKey] | None = None,
        packed_cache: bool | None = None,
        storage: Storage | None = None,
        **kwargs,
    ) -> None:
        if packed_cache is not None and not isinstance(packed_cache, bool):
            raise ValueError(f"packed_cache must be None, True or False, got {packed_cache!r}")
        capacity = _check_int("capacity", capacity, 1)
        num_members = _check_int("num_members", num_members, 1)
        p_add = _check_p_add(p_add)
        batch_size = _check_int("batch_size", batch_size, 1)
        for forbidden in ("sampler", "generator", "writer"):
            if forbidden in kwargs:
                raise TypeError(f"BootstrapReplayBuffer builds its own {forbidden}; do not pass {forbidden}=")
        if seed is None:
            sample_seed = mask_seed = None
        else:
            seeds = torch.randint(0, 2**62, (2,), generator=_new_generator(seed)).tolist()
            sample_seed, mask_seed = seeds
        self.seed = seed
        self.capacity = capacity
        self.num_members = num_members
        self.p_add = p_add
        self.drop_truncated = bool(drop_truncated)
        self.truncated_key = truncated_key
        self.terminated_key = terminated_key
        self.sample_keys = None if sample_keys is None else list(dict.fromkeys(sample_keys))
        self.packed_cache = packed_cache
        sampler = BootstrapSampler(num_members=num_members, p_add=p_add, mask_seed=mask_seed)
        self._storage_mask_key = sampler.storage_key
        super().__init__(
            storage=storage if storage is not None else LazyTensorStorage(capacity),
            sampler=sampler,
            batch_size=batch_size,
            generator=_new_generator(sample_seed),
            **kwargs,
        )

    def get_bootstrap_mask(self, index: torch.Tensor | None = None) -> torch.Tensor:
        """Stored masks as bool: ``[len(self), K]`` (``index=None``) or ``[*index.shape, K]``."""
        stored = self._sampler._stored_masks(self._storage)
        return self._sampler.decode(stored[: len(self)] if index is None else stored[index])

    def set_bootstrap_mask(self, index: torch.Tensor, mask: torch.Tensor) -> None:
        """Overwrite the masks of stored transitions ``index`` with ``mask`` ``[*index.shape, K]`` bool."""
        stored = self._sampler._stored_masks(self._storage)
        packed = self._packed_in_sync()
        stored[index] = self._sampler.encode(mask)
        # any other index (a slice, ...): the cache no longer matches and is rebuilt at the next sample
        tensor = isinstance(index, torch.Tensor)
        if packed is not None and tensor and (index.dtype != torch.bool or index.dim() == 1):
            rows = index.nonzero().view(-1) if index.dtype == torch.bool else index.reshape(-1).to(torch.long)
            self._packed_after_write(packed, rows)

    def _sample_key_selection(self) -> list | None:
        if self.sample_keys is None:
            return None
        return [self._storage_mask_key if k == MASK_KEY else k for k in self.sample_keys]

    def _decode_masks(self, data: TensorDictBase) -> TensorDictBase:
        # member-aligned [K, M] packed ints -> bootstrap_mask [K, M, K] bool
        if self._sampler.packed and BITS_KEY in data.keys():
            data.set(MASK_KEY, self._sampler.decode(data.pop(BITS_KEY)))
        return data

    def _lean(self) -> bool:
        # The lean sampling path handles the plain case: no transform, sample unit, pinned memory,
        # prefetch, generation tracking or pending conditional updates; otherwise TorchRL's own path.
        transform = self._transform
        return not (
            self._sample_unit is not None
            or self._pin_memory
            or self._prefetch
            or self._sample_dependency is not None
            or (transform is not None and len(transform))
            or self._writer.tracks_generations
            or not isinstance(getattr(self._storage, "_storage", None), TensorDictBase)
        )

    def sample(self, batch_size: int | None = None, return_info: bool = False, **kwargs):
        """Member-aligned batch ``[K, batch_size]`` (default ``batch_size`` from the constructor).

        Row ``k``: ``batch_size`` transitions drawn uniformly with replacement from member ``k``'s
        memory. Returns every stored key (or ``sample_keys``) plus ``index`` ``[K, M]``; with
        ``return_info=True`` also the info dict (``{"index": ...}``).
        """
        if kwargs or not self._lean():
            return super().sample(batch_size, return_info=return_info, **kwargs)
        data, info = self._lean_sample(self._batch_size if batch_size is None else batch_size)
        return (data, info) if return_info else data

    def _sample(self, batch_size: int) -> tuple[TensorDictBase, dict]:
        # Called by TorchRL's ReplayBuffer.sample (the generic path) only.
        if self._lean():
            return self._lean_sample(batch_size)
        keys = self._sample_key_selection()
        data, info = super()._sample(batch_size)
        if keys is not None:
            data = data.select(*keys, "index", strict=False)
        return self._decode_masks(data), info

    def _lean_sample(self, batch_size: int) -> tuple[TensorDictBase, dict]:
        # Lean path: one gather per (selected) stored leaf with the [K, M] index (see _gather_rows),
        # assembled into a TensorDict directly. TorchRL's generic path (advanced indexing of
        # the whole TensorDict with a 2-D index, collate, info handling) costs several times more;
        # it is kept for the features _lean() excludes. With sample_keys, the keys' paths are
        # resolved once (cached per key list) and the leaves are read straight from the storage's
        # (nested) TensorDict each call, so a storage whose leaves were replaced (loads, ...) is read
        # correctly. With sample_keys and the packed cache (_PackedRows, see the module docstring) the
        # per-leaf gathers are replaced by one gather of the packed rows and a view per key: the same
        # index, the same values.
        with self._replay_lock, self._write_lock:
            index, info = self._sampler.sample(self._storage, batch_size)
            info["index"] = index
            K, M = index.shape
            flat = index.view(-1)
            stored = self._storage._storage
            paths = self._sample_paths()
            packed = None if paths is None or self.packed_cache is False else self._packed_rows(stored, paths)
            if packed is not None:
                tree, decode = packed.gather(index), None
                if BITS_KEY in tree and self._sampler.packed:
                    decode = tree.pop(BITS_KEY)
                leaves = ()
            elif paths is None:
                leaves = list(stored.items(include_nested=True, leaves_only=True))
            else:
                leaves = [(path, _leaf(stored, path)) for path in paths]
            if packed is None:
                tree: dict = {}
                decode = None
            views: dict = {}
            for key, value in leaves:
                if value is None:
                    continue
                key = (key,) if isinstance(key, str) else key
                out = _gather_rows(value, index, flat, views)
                if key == (BITS_KEY,) and self._sampler.packed:
                    decode = out
                    continue
                node = tree
                for part in key[:-1]:
                    node = node.setdefault(part, {})
                node[key[-1]] = out
        tree["index"] = index
        if decode is not None:  # member-aligned [K, M] packed ints -> bootstrap_mask [K, M, K] bool
            tree[MASK_KEY] = self._sampler.decode(decode)
        data = _tensordict_from_tree(tree, torch.Size([K, M]), stored.device)
        return data, info

    def _sample_paths(self) -> list | None:
        # sample_keys as tuple paths (bootstrap_mask -> the storage's mask key), cached per key list;
        # sample_keys is a public attribute, so the cache is checked against its current value.
        keys = self.sample_keys
        if keys is None:
            return None
        cache = self.__dict__.get("_sample_paths_cache")
        if cache is not None and cache[0] == keys:
            return cache[1]
        paths = []
        for key in self._sample_key_selection():
            key = unravel_key(key)
            path = (key,) if isinstance(key, str) else key
            if path not in paths:
                paths.append(path)
        self.__dict__["_sample_paths_cache"] = (list(keys), paths)
        return paths

    def _packed_rows(self, stored: TensorDictBase, paths: list) -> "_PackedRows | None":
        # The packed cache of ``paths``, (re)built if missing or stale; None if it cannot be used.
        leaves = tuple(_leaf(stored, path) for path in paths)
        packed = self.__dict__.get("_packed_rows_cache")
        if packed is not None and packed.paths is paths and packed.matches(leaves):
            return packed if packed.usable else None
        packed = _PackedRows(paths, leaves, len(self._storage), strict=self.packed_cache is None)
        self.__dict__["_packed_rows_cache"] = packed
        return packed if packed.usable else None

    def _packed_in_sync(self) -> "_PackedRows | None":
        # The packed cache, if it exists and matches the storage now (checked before a write).
        packed = self.__dict__.get("_packed_rows_cache")
        if packed is None or not packed.usable or self.packed_cache is False:
            return None
        stored = getattr(self._storage, "_storage", None)
        if not isinstance(stored, TensorDictBase):
            return None
        if packed.paths is not self._sample_paths():
            return None
        if not packed.matches(tuple(_leaf(stored, path) for path in packed.paths)):
            return None
        return packed

    def _packed_after_write(self, packed: "_PackedRows", index: torch.Tensor) -> None:
        # After a write of storage rows ``index`` to a storage the cache matched: copy those rows in.
        leaves = tuple(_leaf(self._storage._storage, path) for path in packed.paths)
        if not packed.write(leaves, index):
            self.__dict__.pop("_packed_rows_cache", None)  # leaves replaced: rebuilt at the next sample

    def _drop_timeouts(self, data: TensorDictBase) -> TensorDictBase:
        """Remove ``truncated & ~terminated`` rows, vectorised (one boolean index over the batch)."""
        truncated = data.get(self.truncated_key, None)
        if truncated is None:
            return data
        drop = truncated.reshape(data.shape[0], -1).any(-1)
        terminated = data.get(self.terminated_key, None)
        if terminated is not None:
            drop = drop & ~terminated.reshape(data.shape[0], -1).any(-1)
        if bool(drop.any()):
            return data[~drop]
        return data

    def extend(self, tensordicts: TensorDictBase, *, update_priority: bool | None = None) -> torch.Tensor:
        """Store a batch of transitions, each with a fresh ``bootstrap_mask`` ``[K]``.

        A batch with several dims (e.g. a collector's ``[B, T]``) is flattened to ``[B*T]``. With
        ``drop_truncated=True`` the transitions with ``truncated`` True and ``terminated`` False (the
        last step of a timed-out episode) are removed first — one vectorised boolean index, no loop.
        A ``bootstrap_mask`` already present in the input is replaced. The input is not modified.

        Returns:
            the storage indices written, ``[N_kept]``.
        """
        if not isinstance(tensordicts, TensorDictBase):
            raise TypeError(f"{type(self).__name__}.extend expects a TensorDict, got {type(tensordicts).__name__}")
        data = tensordicts.reshape(-1) if tensordicts.ndim != 1 else tensordicts
        if self.drop_truncated:
            data = self._drop_timeouts(data)
        n = data.shape[0]
        if n == 0:
            return torch.zeros(0, dtype=torch.long)
        # shallow copy: our keys never land in the caller's td; a mask from an earlier sample is dropped
        data = data.exclude(MASK_KEY, BITS_KEY)
        data.set(self._sampler.storage_key, self._sampler.encode(self._sampler.draw_masks(n)))
        packed = self._packed_in_sync()
        index = super().extend(data, update_priority=False)
        if packed is not None:
            self._packed_after_write(packed, index.reshape(-1))
        return index

    def add(self, data: TensorDictBase) -> int:
        """Store one transition (batch ``[]``); same rules as :meth:`extend`. Returns its index or -1 if dropped."""
        index = self.extend(data.unsqueeze(0))
        return int(index[0]) if index.numel() else -1

    def dumps(self, path) -> None:
        """TorchRL's :meth:`~torchrl.data.ReplayBuffer.dumps` (memmaps, JSON metadata, the sampler's and the
        generator's states as tensors) without the pickled prefetch queue: this buffer never prefetches."""
        if self._prefetch:
            raise ValueError("BootstrapReplayBuffer.dumps does not save a prefetch queue (prefetch must be off)")
        super().dumps(path)
        (Path(path) / "prefetch.pkl").unlink(missing_ok=True)

    def loads(self, path) -> None:
        """Load what :meth:`dumps` wrote. Nothing is unpickled: a folder with a ``prefetch.pkl`` or
        ``transform.t`` is refused, and every storage memmap must have the size its metadata gives
        (a truncated or padded file is named, not loaded as zeros)."""
        path = Path(path)
        for name in ("prefetch.pkl", "transform.t"):
            if (path / name).exists():
                raise ValueError(f"{path / name}: this buffer never writes it and does not load it (pickle)")
        check_memmap_sizes(path)
        super().loads(path)

    def __getstate__(self) -> dict[str, Any]:
        # the packed cache is derived data: never pickled (rebuilt at the first sample)
        state = super().__getstate__()
        state.pop("_packed_rows_cache", None)
        return state

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(size={len(self)}, capacity={self.capacity}, num_members={self.num_members}, "
            f"p_add={self.p_add}, batch_size={self.batch_size}, drop_truncated={self.drop_truncated})"
        )


class _PackedRows:
    """Byte-exact packed copy of some storage leaves' rows: one ``[capacity, D]`` buffer, one gather a sample.

    Field ``f`` (a leaf ``[capacity, *S]`` of any fixed-size dtype) occupies bytes ``[off_f, off_f +
    nbytes_f)`` of every row, its raw bytes (no conversion: every dtype and value is kept exactly).
    Fields are laid out by decreasing item size, so each starts at a multiple of its item size, and
    the row is padded to a multiple of 8 bytes; the buffer is int64 ``[capacity, D / 8]`` (an integer
    type: the copy is bit-exact). :meth:`gather` copies the ``K * M`` sampled rows with one
    ``torch.embedding`` (an index_select over rows, shaped like the index) and returns each field as a
    view ``[K, M, *S]`` of its bytes, reinterpreted (``Tensor.view(dtype)``) as the leaf's dtype, so the
    values are those of ``leaf[index]`` exactly.

    Staleness: the leaves' identities and version counters (``Tensor._version``, bumped by every
    in-place write) are recorded whenever the buffer is brought up to date; :meth:`matches` compares them.
    """

    CHUNK = 1 << 16  # rows per step of the initial build (bounds its temporary memory)

    def __init__(self, paths: list, leaves: tuple, n: int, *, strict: bool) -> None:
        self.paths = paths
        self.leaves = leaves
        self.versions = None
        self.usable = self._layout(leaves, strict)
        if self.usable:
            capacity = self.capacity
            self.buffer = _empty_rows(capacity, self.row_bytes // 8)
            self.bytes = self.buffer.view(torch.uint8)
            for start in range(0, n, self.CHUNK):
                self._copy_rows(leaves, start, min(n, start + self.CHUNK))
        self.versions = self._versions(leaves)

    @staticmethod
    def _versions(leaves: tuple):
        try:
            return tuple(-1 if leaf is None else leaf._version for leaf in leaves)
        except RuntimeError:  # inference tensors have no version counter: the cache cannot track them
            return None

    def _layout(self, leaves: tuple, strict: bool) -> bool:
        present = [(i, leaf) for i, leaf in enumerate(leaves) if leaf is not None]
        if not present or self._versions(leaves) is None:
            return False
        capacity = present[0][1].shape[0]
        for _, leaf in present:
            if (
                type(leaf) is not torch.Tensor
                and (strict or not isinstance(leaf, torch.Tensor))  # MemoryMappedTensor: not in auto mode
                or leaf.dim() == 0
                or leaf.shape[0] != capacity
                or leaf.device.type != "cpu"
                or leaf.is_complex()
                or leaf.layout != torch.strided
                or leaf.requires_grad
                or (strict and leaf.is_shared())
            ):
                return False
        self.capacity = capacity
        # decreasing item size: every field starts at a multiple of its own item size
        order = sorted(present, key=lambda p: -p[1].element_size())
        offset, places = 0, {}
        for i, leaf in order:
            nbytes = leaf[0].numel() * leaf.element_size()
            places[i] = (offset, nbytes)
            offset += nbytes
        self.row_bytes = max(8, -(-offset // 8) * 8)
        # (path, byte offset, bytes, dtype, trailing shape, item offset, items), in ``paths`` order
        self.fields = []
        for i, leaf in present:
            offset, nbytes = places[i]
            size = leaf.element_size()
            shape = tuple(leaf.shape[1:])
            self.fields.append((self.paths[i], offset, nbytes, leaf.dtype, shape, offset // size, nbytes // size))
        # (position in ``leaves``, byte offset, bytes), in row order, for writing
        self.layout = sorted(((i, *places[i]) for i, _ in present), key=lambda f: f[1])
        return True

    def _copy_rows(self, leaves: tuple, start: int, stop: int) -> None:
        # buffer rows [start, stop) <- the fields' bytes of storage rows [start, stop), field by field
        n = stop - start
        rows = self.bytes[start:stop]
        for i, offset, nbytes in self.layout:
            values = leaves[i][start:stop].reshape(n, -1).contiguous()
            rows[:, offset : offset + nbytes].copy_(values.view(torch.uint8))

    def _pack(self, leaves: tuple, index: torch.Tensor) -> torch.Tensor:
        # [n, row_bytes] uint8: the fields' bytes of storage rows ``index``
        n = index.numel()
        parts = [leaves[i].index_select(0, index).reshape(n, -1).view(torch.uint8) for i, _, _ in self.layout]
        place = self.layout[-1][1] + self.layout[-1][2]
        if place < self.row_bytes:
            parts.append(torch.zeros(n, self.row_bytes - place, dtype=torch.uint8))
        return torch.cat(parts, dim=1)

    def matches(self, leaves: tuple) -> bool:
        if self.versions is None:
            return False
        for leaf, mine, version in zip(leaves, self.leaves, self.versions):
            if leaf is not mine or (leaf is not None and leaf._version != version):
                return False
        return True

    def write(self, leaves: tuple, index: torch.Tensor) -> bool:
        # Copy storage rows ``index`` in after a write; False if the leaves were replaced (rebuild).
        if any(a is not b for a, b in zip(leaves, self.leaves)):
            return False
        n = index.numel()
        if n:
            index = index.to(torch.long)
            start = int(index[0])
            if start + n - 1 == int(index[-1]) and torch.equal(index, torch.arange(start, start + n)):
                self._copy_rows(leaves, start, start + n)  # the usual case: one run of the circular writer
            else:
                self.bytes.index_copy_(0, index, self._pack(leaves, index))
        self.versions = self._versions(leaves)
        return self.versions is not None

    def gather(self, index: torch.Tensor) -> dict:
        # {path: leaf[index]} as a nested dict of views of one [K, M, row_bytes] gather
        K, M = index.shape
        rows = torch.embedding(self.buffer, index)  # [K, M, row_bytes // 8] int64: one op for the whole gather
        typed = {torch.int64: rows}
        tree: dict = {}
        for path, _, _, dtype, shape, start, items in self.fields:
            # the [K, M, row_bytes // itemsize] typed view of the rows, shared by the fields of one dtype
            view = typed.get(dtype)
            if view is None:
                view = typed[dtype] = rows.view(dtype)
            if not shape:  # [K, M]
                out = view[..., start]
            elif len(shape) == 1:  # [K, M, items]
                out = view[..., start : start + items]
            else:
                out = view[..., start : start + items].view(K, M, *shape)
            node = tree
            for part in path[:-1]:
                node = node.setdefault(part, {})
            node[path[-1]] = out
        return tree


def check_memmap_sizes(folder) -> None:
    """Raise ``ValueError`` naming the first ``*.memmap`` under ``folder`` whose size differs from the
    shape x dtype its TensorDict ``meta.json`` gives (a truncated, padded or missing file)."""
    folder = Path(folder)
    for meta_path in sorted(folder.rglob("meta.json")):
        try:
            meta = json.loads(meta_path.read_text())
        except (OSError, ValueError) as e:
            raise ValueError(f"{meta_path} is unreadable ({type(e).__name__}: {e})") from None
        for key, entry in meta.items():
            if not (isinstance(entry, dict) and "shape" in entry and "dtype" in entry):
                continue
            file = meta_path.parent / f"{key}.memmap"
            dtype = getattr(torch, str(entry["dtype"]).replace("torch.", ""), None)
            if not isinstance(dtype, torch.dtype):
                raise ValueError(f"{meta_path} gives an unknown dtype {entry['dtype']!r} for {key}")
            expected = math.prod(entry["shape"]) * torch.empty((), dtype=dtype).element_size()
            size = file.stat().st_size if file.is_file() else None
            if size != expected:
                raise ValueError(f"{file} has {'no file' if size is None else f'{size} bytes'}; "
                                 f"its shape {entry['shape']} ({entry['dtype']}) needs {expected} bytes")


def _empty_rows(rows: int, words: int) -> torch.Tensor:
    # [rows, words] int64 (zeros), for the packed cache. A large one is an anonymous mapping advised to
    # use transparent huge pages where the OS has them: the sampled rows are scattered over the whole
    # buffer, so with 4 KiB pages nearly every row is also a TLB miss (about 15 % of a cold gather).
    nbytes = rows * words * 8
    if nbytes >= 1 << 22:
        try:
            buf = mmap.mmap(-1, nbytes, flags=mmap.MAP_PRIVATE | mmap.MAP_ANONYMOUS)
            buf.madvise(mmap.MADV_HUGEPAGE)
            return torch.frombuffer(buf, dtype=torch.int64).view(rows, words)  # keeps ``buf`` alive
        except (AttributeError, OSError, ValueError):  # no mmap flags / madvise / THP here
            pass
    return torch.zeros(rows, words, dtype=torch.int64)


def _take(values: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    # values.view(-1)[index], shaped like index: torch.take (one op) on a contiguous tensor.
    if values.is_contiguous():
        return values.take(index)
    return values.reshape(-1)[index]


def _gather_rows(value: torch.Tensor, index: torch.Tensor, flat: torch.Tensor, views: dict) -> torch.Tensor:
    # value[index] for a storage leaf ``value`` [N, *S] and an index [K, M] (``flat`` its [K * M] view):
    # [K, M, *S], by the single op with the least fixed cost for the leaf's shape (the rows are few,
    # the fixed per-op cost is a large part of the gather). All are the same copy of the same rows.
    # ``views``: the index viewed as [K, M, 1, ...], per trailing shape, shared by the call's leaves.
    if value.is_contiguous():
        if value.dim() == 1:
            return value.take(index)
        if value.numel() == value.shape[0]:  # [N, 1, ...]: one element per row
            trailing = value.shape[1:]
            view = views.get(trailing)
            if view is None:
                view = views[trailing] = index.view(*index.shape, *trailing)
            return value.take(view)
        if value.dim() == 2:  # [N, D]: embedding lookup = index_select(0) + view, in one call
            return torch.embedding(value, index)
    return value.index_select(0, flat).view(*index.shape, *value.shape[1:])


def _leaf(td: TensorDictBase, path: tuple):
    # td.get(path, None), straight from the plain TensorDicts' own dicts (what TensorDict.get returns
    # for them, minus its key handling, which costs more than the gather of a small leaf).
    node = td
    for part in path:
        if type(node) is not TensorDict:
            return td.get(path, None)
        node = node._tensordict.get(part)
        if node is None:
            return None
    return node


def _tensordict_from_tree(tree: dict, batch_size: torch.Size, device) -> TensorDictBase:
    # Nested dict of already-shaped tensors -> TensorDict, without re-validating every leaf
    # (TensorDict._new_unsafe; the public constructor re-checks shapes and costs ~3x more here).
    source = {
        k: _tensordict_from_tree(v, batch_size, device) if isinstance(v, dict) else v for k, v in tree.items()
    }
    return TensorDict._new_unsafe(source=source, batch_size=batch_size, device=device)


def make_bootstrap_replay_buffer(
    *,
    capacity: int = 500_000,
    num_members: int = 10,
    p_add: float = 0.5,
    batch_size: int = 32,
    seed: int | None = None,
    drop_truncated: bool = True,
    **kwargs,
) -> BootstrapReplayBuffer:
    """Factory with the paper's defaults (Table II); see :class:`BootstrapReplayBuffer`."""
    return BootstrapReplayBuffer(
        capacity=capacity,
        num_members=num_members,
        p_add=p_add,
        batch_size=batch_size,
        seed=seed,
        drop_truncated=drop_truncated,
        **kwargs,
    )
