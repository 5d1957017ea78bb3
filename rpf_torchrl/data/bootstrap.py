"""Bootstrapped experience replay for the ensemble RPF agent (Hoel, Tram, Sjöberg 2020, Alg. 1, III-G).

Algorithm 1 gives every ensemble member ``k`` its own replay memory ``m_k``: each new experience is
added to ``m_k`` with probability ``p_add``, and member ``k`` trains on mini-batches drawn uniformly
from ``m_k``. As the paper notes, this can be done with negligibly more memory than one shared buffer;
:class:`BootstrapReplayBuffer` does exactly that:

* **one** shared :class:`BootstrapStorage` (TorchRL's ``LazyTensorStorage`` with a gather-only read,
  see its docstring) holds every transition once, together with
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

Reproducibility: two ``torch.Generator`` s, both derived from ``seed`` — the buffer's generator
(TorchRL's ``generator=``, used by the sampler) and the sampler's mask generator. Neither touches the
global RNG. Both states are saved by :meth:`~torchrl.data.ReplayBuffer.dumps` /
:meth:`~torchrl.data.ReplayBuffer.state_dict`, so a restored buffer continues exactly where the
original would have.
"""

from __future__ import annotations

import json
import math
from collections import OrderedDict
from pathlib import Path
from typing import Any, Sequence

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey, unravel_key
from torchrl.data import LazyMemmapStorage, LazyTensorStorage, TensorDictReplayBuffer
from torchrl.data.replay_buffers.samplers import Sampler
from torchrl.data.replay_buffers.storages import Storage

__all__ = [
    "BootstrapSampler",
    "BootstrapStorage",
    "BootstrapMemmapStorage",
    "BootstrapReplayBuffer",
    "check_memmap_sizes",
    "make_bootstrap_replay_buffer",
]

MASK_KEY = "bootstrap_mask"
BITS_KEY = "bootstrap_bits"
MAX_PACKED_MEMBERS = 63
#: what a bootstrap mask belongs to: "transition" (Algorithm 1: drawn at insertion, kept for the
#: transition's life) or "position" (the authors' Keras memory: a mask per position counted from the
#: oldest transition, drawn while the memory fills; once full, the transitions slide through the positions)
MASK_MODES = ("transition", "position")


def _check_int(name: str, value, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        raise ValueError(f"{name} must be an int >= {minimum}, got {value!r}")
    return int(value)


def _check_masks(value) -> str:
    if value not in MASK_MODES:
        raise ValueError(f"masks must be one of {MASK_MODES}, got {value!r}")
    return value


def _check_p_add(value) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not (0.0 < value <= 1.0):
        raise ValueError(f"p_add must be a float in (0, 1], got {value!r}")
    return float(value)


def derived_seeds(seed: int | None) -> tuple[int | None, int | None]:
    """The seeds of a buffer's two generators (sampling, masks), both derived from the buffer's ``seed``."""
    if seed is None:
        return None, None
    sample_seed, mask_seed = torch.randint(0, 2**62, (2,), generator=_new_generator(seed)).tolist()
    return sample_seed, mask_seed


def timeout_rows(data: TensorDictBase, truncated_key: NestedKey, terminated_key: NestedKey) -> torch.Tensor | None:
    """``[N]`` bool of a flat batch ``[N]``: the time-limit transitions (``truncated & ~terminated``), which
    are not stored (paper Sect. III-G); ``None`` if the batch has no ``truncated`` entry."""
    truncated = data.get(truncated_key, None)
    if truncated is None:
        return None
    drop = truncated.reshape(data.shape[0], -1).any(-1)
    terminated = data.get(terminated_key, None)
    if terminated is not None:
        drop = drop & ~terminated.reshape(data.shape[0], -1).any(-1)
    return drop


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
        masks (str): ``"transition"`` (default, Algorithm 1): slot ``i``'s stored mask is its transition's.
            ``"position"`` (the authors' Keras code, ``BootstrappingMemory`` on keras-rl's ``RingBuffer``):
            the stored masks are a table over positions counted from the oldest transition, filled while
            the memory fills and never redrawn; once the memory is full, the transition in slot ``i`` has
            the mask of position ``(i - oldest) % capacity``, so each transition changes subsets at every
            write and, over its life, is drawn by every member. The buffer keeps :attr:`oldest` (the slot
            of the oldest transition once full, else 0) up to date.

    >>> from tensordict import TensorDict
    >>> storage = BootstrapStorage(100)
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
        masks: str = "transition",
    ) -> None:
        self.num_members = _check_int("num_members", num_members, 1)
        self.masks = _check_masks(masks)
        self.oldest = 0  # "position": the slot of position 0 (the oldest transition once full); else 0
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

    @property
    def generator(self) -> torch.Generator | None:
        """The sampling generator (TorchRL's ``generator=`` of the buffer, which sets it on its sampler)."""
        return getattr(self, "_rng", None)

    @generator.setter
    def generator(self, generator: torch.Generator | None) -> None:
        self._rng = generator

    # ------------------------------------------------------------------ masks
    def draw_masks(self, n: int) -> torch.Tensor:
        """``[n, K]`` bool, i.i.d. Bernoulli(``p_add``), from the sampler's own mask generator."""
        return torch.rand(n, self.num_members, generator=self._mask_rng) < self.p_add

    def new_masks(self, slots: torch.Tensor, length: int, capacity: int, stored: torch.Tensor | None) -> torch.Tensor:
        """What to store under :attr:`storage_key` for new transitions written to ``slots`` (in write order)
        of a memory holding ``length`` of ``capacity``: fresh masks (:meth:`draw_masks`) for every row with
        ``masks="transition"``; with ``"position"``, fresh masks only for the rows that fill the memory, and
        for the later ones the table's entry already at their slot (``stored``; the table is never redrawn),
        so that no mask is drawn once the memory is full."""
        n = slots.numel()
        if self.masks == "transition":
            return self.encode(self.draw_masks(n))
        fresh = self.encode(self.draw_masks(max(0, min(n, capacity - length))))
        if fresh.shape[0] == n:
            return fresh
        later = slots[fresh.shape[0]:]
        table = stored[later] if stored is not None else None
        if fresh.shape[0]:  # the slots filled by this very batch hold its fresh entries
            new = later >= length
            table = fresh[(later - length).clamp(min=0)] if table is None else \
                torch.where(new.view(-1, *[1] * (fresh.dim() - 1)), fresh[(later - length).clamp(min=0)], table)
        return torch.cat([fresh, table])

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
        if not callable(getattr(storage, "leaf", None)):
            raise TypeError(f"BootstrapSampler needs a BootstrapStorage, got {type(storage).__name__}")
        stored = storage.leaf(key)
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
            raise RuntimeError("Cannot sample from an empty BootstrapReplayBuffer: extend it with transitions first")
        if isinstance(batch_size, bool) or not isinstance(batch_size, int) or batch_size < 1:
            raise ValueError(f"sample: batch_size (M, transitions per member) must be an int >= 1, got {batch_size!r}")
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
            return self.to_slots(cand.gather(1, pos), n), {}
        if hit is None:
            hit = hit_bits.bool()
        return self.to_slots(self._complete_rows(stored, n, M, C, cand, hit), n), {}

    def to_slots(self, positions: torch.Tensor, n: int) -> torch.Tensor:
        """Storage slots of mask-table entries (the candidates are drawn as entries): the same tensor with
        ``masks="transition"`` or before a ``"position"`` memory is full, else shifted by :attr:`oldest`."""
        return positions if not self.oldest else (positions + self.oldest) % n

    def to_positions(self, slots: torch.Tensor, n: int) -> torch.Tensor:
        """Inverse of :meth:`to_slots`: where slot ``i``'s mask is stored."""
        return slots if not self.oldest else (slots - self.oldest) % n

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
        self.oldest = 0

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
        more = "" if self.masks == "transition" else f", masks={self.masks!r}"
        return f"{type(self).__name__}(num_members={self.num_members}, p_add={self.p_add}{more})"


class _BootstrapReads:
    """The read path shared by :class:`BootstrapStorage` and :class:`BootstrapMemmapStorage` (a mixin in
    front of TorchRL's ``LazyTensorStorage`` / ``LazyMemmapStorage``)."""

    def __init__(self, max_size: int, *, keys: Sequence[NestedKey] | None = None, mask_codec=None, **kwargs) -> None:
        _check_int("max_size", max_size, 1)
        super().__init__(max_size, **kwargs)
        self.keys = None if keys is None else [unravel_key(k) for k in keys]
        self.mask_codec = mask_codec

    def leaf(self, key: NestedKey) -> torch.Tensor | None:
        """The full-capacity stored tensor of ``key`` (a view, no copy), or ``None`` if nothing was stored
        under it yet. Rows ``[len(self), capacity)`` are unwritten."""
        data = self._storage  # LazyTensorStorage's TensorDict (None until the first write)
        return None if data is None else data.get(key, None)

    def stored_keys(self) -> list:
        """Every stored leaf's key (the writer's ``index`` included); empty before the first write."""
        data = self._storage
        return [] if data is None else list(data.keys(include_nested=True, leaves_only=True))

    def _read_keys(self) -> list:
        codec = self.mask_codec
        stored = self.stored_keys() if self.keys is None else ()  # only needed without a selection (hot path)
        return read_keys(self.keys, stored, None if codec is None else codec.storage_key)

    def get(self, index):
        codec = self.mask_codec
        if not isinstance(index, torch.Tensor) or index.dtype == torch.bool or self._storage is None:
            data = super().get(index).select(*self._read_keys(), strict=False)
        else:
            keys = self._read_keys()
            gathered = gather_keys(self.leaf, keys, index)
            if len(gathered) != len(keys) and self.keys is not None:
                missing = [k for k in keys if k not in gathered]
                raise KeyError(
                    f"sample_keys {missing} are not stored (stored: {sorted(map(str, self.stored_keys()))}); "
                    "set rb.sample_keys to stored keys (None returns every one)"
                )
            data = TensorDict(gathered, batch_size=index.shape)
        if codec is not None and codec.oldest and codec.storage_key in data.keys():  # masks="position", full
            idx = index if isinstance(index, torch.Tensor) and index.dtype != torch.bool else \
                torch.arange(self.max_size)[index]
            data.set(codec.storage_key, self.leaf(codec.storage_key)[codec.to_positions(idx, self.max_size)])
        if codec is not None and codec.packed and codec.storage_key in data.keys():
            data.set(MASK_KEY, codec.decode(data.pop(codec.storage_key)))
        return data


class BootstrapStorage(_BootstrapReads, LazyTensorStorage):
    """TorchRL's :class:`~torchrl.data.LazyTensorStorage` whose reads gather only the keys asked for and
    return the bit-packed bootstrap masks as ``bootstrap_mask`` ``[*I, K]`` bool.

    :meth:`get` is what :meth:`~torchrl.data.ReplayBuffer.sample` calls with the sampler's index: for
    a tensor index ``[*I]`` (the member-aligned ``[K, M]``) every selected leaf ``[N, *S]`` is gathered
    with the one op of least fixed cost for its shape (``take``, ``embedding`` or ``index_select``),
    ``[*I, *S]``, instead of indexing the whole nested TensorDict (about 3x more at the paper's sizes,
    where the few gathered rows make per-op overheads dominate). Other indices (ints, slices) go
    through :meth:`LazyTensorStorage.get <torchrl.data.LazyTensorStorage.get>`; both return the same
    keys, values and dtypes. Writes, ``dumps`` / ``loads`` and ``state_dict`` are TorchRL's.

    Keyword Args:
        max_size (int): capacity.
        keys (list of NestedKey, optional): stored keys a read returns (``None``: every stored key but
            the writer's ``index``, which ``ReplayBuffer.sample`` sets itself).
        mask_codec (BootstrapSampler, optional): decodes the stored masks (its ``storage_key``) to
            ``bootstrap_mask``; ``None``: stored values are returned as they are.
        **kwargs: forwarded to :class:`~torchrl.data.LazyTensorStorage`.
    """


class BootstrapMemmapStorage(_BootstrapReads, LazyMemmapStorage):
    """TorchRL's disk-backed :class:`~torchrl.data.LazyMemmapStorage` with :class:`BootstrapStorage`'s reads:
    every leaf is a memory-mapped file (``scratch_dir``; a temporary folder by default), for a replay
    memory larger than RAM. Reads return ordinary in-memory tensors, bit for bit those of a
    :class:`BootstrapStorage` holding the same data.

    Keyword Args:
        max_size (int): capacity.
        keys, mask_codec: as :class:`BootstrapStorage`.
        **kwargs: forwarded to :class:`~torchrl.data.LazyMemmapStorage` (``scratch_dir``, ``device``,
            ``existsok``, ...).
    """


#: the TorchRL storages a BootstrapReplayBuffer adopts (``storage=``), and the class each becomes
_ADOPTED_STORAGES = {LazyTensorStorage: BootstrapStorage, LazyMemmapStorage: BootstrapMemmapStorage}


def _adopt_storage(storage, capacity: int | None, keys, mask_codec) -> _BootstrapReads:
    """A user's empty ``LazyTensorStorage`` / ``LazyMemmapStorage`` (or Bootstrap one) as the buffer's storage."""
    if isinstance(storage, _BootstrapReads):
        cls = type(storage)
    else:
        cls = _ADOPTED_STORAGES.get(type(storage))
    if cls is None:
        raise TypeError(
            f"BootstrapReplayBuffer: storage must be a torchrl LazyTensorStorage or LazyMemmapStorage (or a "
            f"BootstrapStorage / BootstrapMemmapStorage), got {type(storage).__name__}"
        )
    if len(storage) or getattr(storage, "_storage", None) is not None:
        raise ValueError(
            f"BootstrapReplayBuffer: storage= must be empty (it holds {len(storage)} transitions): the bootstrap "
            "masks are drawn when transitions are added; pass a fresh storage, or use loads() to restore one"
        )
    if getattr(storage, "ndim", 1) != 1:
        raise ValueError(f"BootstrapReplayBuffer: storage= must have ndim=1 (a flat [capacity] storage), got ndim={storage.ndim}")
    if capacity is not None and capacity != storage.max_size:
        raise ValueError(
            f"BootstrapReplayBuffer: capacity={capacity} but the storage's max_size is {storage.max_size}; "
            "pass one of them (capacity=None takes the storage's)"
        )
    storage.__class__ = cls  # the same object, with the bootstrap reads (a subclass: nothing else changes)
    storage.keys = None if keys is None else [unravel_key(k) for k in keys]
    storage.mask_codec = mask_codec
    return storage


class BootstrapReplayBuffer(TensorDictReplayBuffer):
    """Shared-storage bootstrapped replay memory; :meth:`sample` returns a member-aligned ``[K, M]`` batch.

    See the module docstring for the keys. ``rb.sample()`` row ``k`` holds ``batch_size`` transitions
    drawn uniformly with replacement from member ``k``'s memory ``m_k`` (transitions whose
    ``bootstrap_mask[k]`` is True), plus their storage ``index`` ``[K, M]``.

    Keyword Args:
        capacity (int, optional): storage size (>= 1), shared by all members. Default 500_000 (Table II),
            or the ``storage``'s ``max_size``. When full, the oldest transition (and its mask) is overwritten.
        storage (optional): where the transitions live: ``None`` (default) an in-memory
            :class:`BootstrapStorage`; or an empty TorchRL ``LazyTensorStorage`` or ``LazyMemmapStorage``
            (disk-backed, for a memory larger than RAM or big observations), which the buffer adopts (it
            becomes a :class:`BootstrapStorage` / :class:`BootstrapMemmapStorage`, same object, same
            settings). Masks, member-aligned sampling and the generators are the same whatever the
            storage: a memmap-backed buffer samples bit for bit as the in-memory one.
        num_members (int): K (>= 1). Default 10.
        p_add (float): in (0, 1]. Default 0.5. ``p_add=1`` (masks all True) with ``num_members=1``
            is the DQN baseline's plain uniform replay.
        batch_size (int): M, per-member mini-batch (>= 1). Default 32.
        seed (int, optional): seeds both generators (sampling and masks). ``None``: from the OS.
        drop_truncated (bool): do not store time-limit transitions (``truncated & ~terminated``),
            paper Sect. III-G. Default True.
        truncated_key, terminated_key (NestedKey): where those flags are read.
            Defaults ``("next", "truncated")``, ``("next", "terminated")``.
        masks (str): ``"transition"`` (default, Algorithm 1) or ``"position"`` (the authors' Keras memory):
            see :class:`BootstrapSampler`. Before the memory is full both are the same, bit for bit.
        sample_keys (list of NestedKey, optional): keys :meth:`sample` returns (plus ``index``);
            ``None`` (default) returns every stored key. Everything is stored either way; restricting
            the sample to what the loss reads (``loss.in_keys``) saves memory traffic per update.
        **kwargs: forwarded to :class:`~torchrl.data.TensorDictReplayBuffer` (e.g. ``transform``).
            The buffer builds its own sampler, writer and generator, and never prefetches (``prefetch``
            is refused: a prefetch queue is pickled by ``dumps``).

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
        capacity: int | None = None,
        num_members: int = 10,
        p_add: float = 0.5,
        batch_size: int = 32,
        seed: int | None = None,
        drop_truncated: bool = True,
        truncated_key: NestedKey = ("next", "truncated"),
        terminated_key: NestedKey = ("next", "terminated"),
        sample_keys: Sequence[NestedKey] | None = None,
        storage=None,
        masks: str = "transition",
        **kwargs,
    ) -> None:
        if capacity is not None:
            capacity = _check_int("capacity", capacity, 1)
        num_members = _check_int("num_members", num_members, 1)
        p_add = _check_p_add(p_add)
        batch_size = _check_int("batch_size", batch_size, 1)
        if seed is not None and (isinstance(seed, bool) or not isinstance(seed, int)):
            raise TypeError(f"BootstrapReplayBuffer: seed must be None or an int, got {seed!r}")
        for forbidden in ("sampler", "generator", "writer", "prefetch"):
            if forbidden in kwargs:
                raise TypeError(f"BootstrapReplayBuffer builds its own {forbidden}; do not pass {forbidden}=")
        sample_seed, mask_seed = derived_seeds(seed)
        self.seed = seed
        self.num_members = num_members
        self.p_add = p_add
        self.drop_truncated = bool(drop_truncated)
        self.truncated_key = truncated_key
        self.terminated_key = terminated_key
        sampler = BootstrapSampler(num_members=num_members, p_add=p_add, mask_seed=mask_seed, masks=masks)
        if storage is None:
            storage = BootstrapStorage(500_000 if capacity is None else capacity, keys=sample_keys, mask_codec=sampler)
        else:
            storage = _adopt_storage(storage, capacity, sample_keys, sampler)
        self.capacity = storage.max_size
        super().__init__(
            storage=storage,
            sampler=sampler,
            batch_size=batch_size,
            generator=_new_generator(sample_seed),
            **kwargs,
        )

    @property
    def sample_keys(self) -> list | None:
        """The keys :meth:`sample` returns (plus ``index``); ``None``: every stored key. Settable."""
        keys = self.storage.keys
        return None if keys is None else list(keys)

    @sample_keys.setter
    def sample_keys(self, keys: Sequence[NestedKey] | None) -> None:
        self.storage.keys = None if keys is None else list(dict.fromkeys(unravel_key(k) for k in keys))

    def get_bootstrap_mask(self, index: torch.Tensor | None = None) -> torch.Tensor:
        """Stored masks as bool: ``[len(self), K]`` (``index=None``) or ``[*index.shape, K]``."""
        stored = self.sampler._stored_masks(self.storage)
        index = torch.arange(len(self)) if index is None else index
        return self.sampler.decode(stored[self.sampler.to_positions(index, self.capacity)])

    def set_bootstrap_mask(self, index: torch.Tensor, mask: torch.Tensor) -> None:
        """Overwrite the masks of stored transitions ``index`` with ``mask`` ``[*index.shape, K]`` bool."""
        stored = self.sampler._stored_masks(self.storage)
        stored[self.sampler.to_positions(index, self.capacity)] = self.sampler.encode(mask)

    def _drop_timeouts(self, data: TensorDictBase) -> TensorDictBase:
        """Remove ``truncated & ~terminated`` rows, vectorised (one boolean index over the batch)."""
        drop = timeout_rows(data, self.truncated_key, self.terminated_key)
        if drop is not None and bool(drop.any()):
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
        self._check_layout(data)
        sampler = self.sampler
        length, cursor = len(self), self.writer.state_dict()["_cursor"]
        slots = (cursor + torch.arange(n)) % self.capacity
        data.set(sampler.storage_key, sampler.new_masks(slots, length, self.capacity, self.storage.leaf(sampler.storage_key)))
        index = super().extend(data, update_priority=False)
        self._sync_oldest()
        return index

    def _sync_oldest(self) -> None:
        # masks="position": the mask table's position 0 is the oldest transition's slot once the memory is full
        full = self.sampler.masks == "position" and len(self) == self.capacity
        self.sampler.oldest = int(self.writer.state_dict()["_cursor"]) % self.capacity if full else 0

    def _check_layout(self, data: TensorDictBase) -> None:
        """Refuse a batch whose keys, per-transition shapes or dtypes differ from the stored ones (TorchRL's
        storage would drop a new key, leave a missing one stale in its slot, or fail naming no key)."""
        stored = self.storage._storage if isinstance(self.storage, _BootstrapReads) else None
        if stored is None:
            return
        skip = {"index", MASK_KEY, BITS_KEY}
        have = {k: v for k, v in stored.items(True, True) if k not in skip}
        new = {k: v for k, v in data.items(True, True) if k not in skip}
        if have.keys() != new.keys():
            lacks = sorted(map(str, have.keys() - new.keys()))
            extra = sorted(map(str, new.keys() - have.keys()))
            raise KeyError(
                f"{type(self).__name__}.extend: the batch's keys differ from the stored transitions' "
                f"(missing {lacks}, new {extra}); every transition must carry the same keys (a new buffer for another layout)"
            )
        for key, value in new.items():
            old = have[key]
            if value.shape[1:] != old.shape[1:] or value.dtype != old.dtype:
                raise ValueError(
                    f"{type(self).__name__}.extend: {key!r} is {value.dtype} {list(value.shape[1:])} per transition, "
                    f"the stored ones {old.dtype} {list(old.shape[1:])}; store transitions of one layout"
                )

    def add(self, data: TensorDictBase) -> int:
        """Store one transition (batch ``[]``); same rules as :meth:`extend`. Returns its index or -1 if dropped."""
        if not isinstance(data, TensorDictBase) or data.batch_dims != 0:
            what = list(data.batch_size) if isinstance(data, TensorDictBase) else type(data).__name__
            raise ValueError(f"{type(self).__name__}.add stores one transition (a TensorDict of batch []), got {what}: "
                             "use extend for a batch")
        index = self.extend(data.unsqueeze(0))
        return int(index[0]) if index.numel() else -1

    def dumps(self, path) -> None:
        """TorchRL's :meth:`~torchrl.data.ReplayBuffer.dumps` (memmaps, JSON metadata, the sampler's and the
        generator's states as tensors) without the pickled prefetch queue: this buffer never prefetches."""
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
        meta = path / "storage" / "meta.json"
        try:
            rows = json.loads(meta.read_text())["shape"][0] if meta.is_file() else None
        except (OSError, ValueError, KeyError, IndexError, TypeError, RecursionError):
            rows = None  # TorchRL's own load names the problem
        if isinstance(rows, int) and rows != self.capacity:
            raise ValueError(
                f"{path} holds a storage of {rows} rows and this buffer has capacity {self.capacity}: a memory "
                f"saved before it was full is sized by its fill; load it with BootstrapReplayBuffer(capacity={rows}, "
                "...) (or PopulationReplayBuffer.loads, which takes either)"
            )
        super().loads(path)
        self._sync_oldest()

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(size={len(self)}, capacity={self.capacity}, num_members={self.num_members}, "
            f"p_add={self.p_add}, batch_size={self.batch_size}, drop_truncated={self.drop_truncated})"
        )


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


def read_keys(selected: Sequence | None, stored: Sequence, storage_key: NestedKey | None) -> list:
    """The stored keys a read returns: ``selected`` with ``bootstrap_mask`` read as its stored form
    ``storage_key`` (``None``: as is), or, with ``selected=None``, every ``stored`` key but the writer's
    ``index``."""
    if selected is None:
        return [k for k in stored if k != "index"]
    if storage_key is None:
        return list(dict.fromkeys(selected))
    return list(dict.fromkeys(storage_key if k == MASK_KEY else k for k in selected))


def gather_keys(leaf, keys: Sequence, index: torch.Tensor) -> dict:
    """``{key: leaf(key)[index]}`` for the ``keys`` stored (``leaf(key)`` not ``None``), one op per key
    (see :func:`_gather_rows`); ``index`` any shape ``[*I]``."""
    flat, views, out = index.reshape(-1), {}, {}
    for key in keys:
        value = leaf(key)
        if value is not None:
            out[key] = _gather_rows(value, index, flat, views)
    return out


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


def make_bootstrap_replay_buffer(
    *,
    capacity: int | None = None,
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
