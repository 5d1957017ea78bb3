"""The bootstrap replay memories of a population of agents (one per seed) in one storage.

A population trains S independent agents in lockstep (``training.seeds``); each has its own replay memory,
exactly a :class:`~rpf_torchrl.data.BootstrapReplayBuffer` of its seed. :class:`PopulationReplayBuffer`
keeps the S memories in one TensorDict ``[S * capacity]`` (seed ``i``'s slots ``[i * capacity, (i + 1) *
capacity)``, with its own cursor, length, sampling generator and bootstrap-mask generator), so that
storing a step of every agent is one write per key and a sample of every agent's ``[K, M]`` batch one
gather per key, instead of S of each through TorchRL's generic writer and sampler: the fixed cost per call
is what a population step is made of (README, "Benchmarks"). Seed ``i``'s memory is bit for bit the single
buffer's: the same transitions dropped (time-outs), the same masks, slots and samples (a test compares
them), and :meth:`dumps` / :meth:`loads` read and write a seed's memory in the single buffer's folder
format, so a seed trained in a population and resumed alone (or the reverse) continues exactly.

Keys read at :meth:`extend` (batch ``[S, n]``: row ``i`` is seed ``i``'s ``n`` transitions):
``("next", "truncated")`` and ``("next", "terminated")`` ``[S, n, 1]`` (with ``drop_truncated``); every key
is stored. :meth:`sample` returns batch ``[S * K, M]``: rows ``[i K, (i+1) K)`` are seed ``i``'s member-
aligned batch, with the ``sample_keys`` (``bootstrap_mask`` ``[S K, M, K]`` bool if asked for) and
``index`` (each seed's own slot indices, as its single buffer gives them).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Sequence

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey, unravel_key

from rpf_torchrl.data.bootstrap import (
    BITS_KEY,
    MASK_KEY,
    BootstrapReplayBuffer,
    BootstrapSampler,
    _check_int,
    _new_generator,
    derived_seeds,
    gather_keys,
    read_keys,
    timeout_rows,
)

__all__ = ["PopulationReplayBuffer"]


class _SeedView:
    """What :meth:`BootstrapSampler.sample` reads of a storage, for seed ``i``'s slots: its length and its
    stored masks."""

    def __init__(self, owner: "PopulationReplayBuffer", i: int) -> None:
        self.owner, self.i = owner, i

    def __len__(self) -> int:
        return self.owner.lengths[self.i]

    def leaf(self, key: NestedKey) -> torch.Tensor | None:
        value = self.owner._leaves.get(unravel_key(key))
        cap = self.owner.capacity
        return None if value is None else value[self.i * cap : (self.i + 1) * cap]


class PopulationReplayBuffer:
    """S bootstrap replay memories (one per seed) in one storage; see the module docstring.

    Keyword Args:
        seeds (list of int): one per agent; seed ``s``'s memory is ``BootstrapReplayBuffer(seed=s, ...)``.
        capacity, num_members, p_add, batch_size, drop_truncated, truncated_key, terminated_key,
        sample_keys, masks: as :class:`~rpf_torchrl.data.BootstrapReplayBuffer` (each seed's memory has
            ``capacity`` slots).

    >>> rb = PopulationReplayBuffer(seeds=[0, 1], capacity=100, num_members=3, batch_size=4)
    >>> td = TensorDict({"observation": torch.randn(2, 5, 27),
    ...                  ("next", "truncated"): torch.zeros(2, 5, 1, dtype=torch.bool)}, [2, 5])
    >>> rb.extend(td)
    >>> rb.lengths
    [5, 5]
    >>> batch = rb.sample()  # seed 0's [3, 4] batch, then seed 1's
    >>> batch.batch_size, batch["observation"].shape
    (torch.Size([6, 4]), torch.Size([6, 4, 27]))
    """

    def __init__(
        self,
        *,
        seeds: Sequence[int],
        capacity: int = 500_000,
        num_members: int = 10,
        p_add: float = 0.5,
        batch_size: int = 32,
        drop_truncated: bool = True,
        truncated_key: NestedKey = ("next", "truncated"),
        terminated_key: NestedKey = ("next", "terminated"),
        sample_keys: Sequence[NestedKey] | None = None,
        masks: str = "transition",
    ) -> None:
        if len(seeds) == 0:
            raise ValueError("PopulationReplayBuffer needs at least one seed, got seeds=[]")
        # the single buffer's checks and messages, for one of them
        self._single_kwargs = dict(capacity=capacity, num_members=num_members, p_add=p_add, batch_size=batch_size,
                                   drop_truncated=drop_truncated, truncated_key=truncated_key,
                                   terminated_key=terminated_key, sample_keys=sample_keys, masks=masks)
        BootstrapReplayBuffer(seed=int(seeds[0]), **self._single_kwargs)
        self.seeds = [int(s) for s in seeds]
        self.capacity = _check_int("capacity", capacity, 1)
        self.num_members = int(num_members)
        self.batch_size = int(batch_size)
        self.drop_truncated = bool(drop_truncated)
        self.truncated_key, self.terminated_key = truncated_key, terminated_key
        self.sample_keys = None if sample_keys is None else list(dict.fromkeys(unravel_key(k) for k in sample_keys))
        # per seed, as its BootstrapReplayBuffer: the sampler (with its mask generator) and the sampling generator
        self.samplers: list[BootstrapSampler] = []
        for s in self.seeds:
            sample_seed, mask_seed = derived_seeds(s)
            sampler = BootstrapSampler(num_members=num_members, p_add=p_add, mask_seed=mask_seed, masks=masks)
            sampler.generator = _new_generator(sample_seed)
            self.samplers.append(sampler)
        S = len(self.seeds)
        self.lengths = [0] * S
        self.cursors = [0] * S
        self.write_counts = [0] * S
        self._leaves: dict = {}  # {key: [S * capacity, ...] tensor}, allocated at the first extend
        self._views = [_SeedView(self, i) for i in range(S)]

    @property
    def num_seeds(self) -> int:
        return len(self.seeds)

    def __len__(self) -> int:
        return sum(self.lengths)

    # ------------------------------------------------------------------ writing
    def _allocate(self, data: TensorDictBase) -> None:
        total = self.num_seeds * self.capacity
        for key, value in data.items(include_nested=True, leaves_only=True):
            self._leaves[key] = torch.zeros((total, *value.shape[1:]), dtype=value.dtype)

    def extend(self, data: TensorDictBase, *, keep: torch.Tensor | None = None) -> None:
        """Store seed ``i``'s transitions ``data[i]`` (``[S, n]``) in its memory, each with fresh masks from
        its own generator; time-outs are dropped first (``drop_truncated``), as its single buffer does.
        ``keep`` (``[S, n]`` bool, optional): store only these rows (a seed's memory sees only its kept rows,
        as its own buffer given just those)."""
        S = self.num_seeds
        if not isinstance(data, TensorDictBase) or data.ndim < 2 or data.shape[0] != S:
            raise ValueError(f"extend expects a TensorDict of batch [{S}, n], got "
                             f"{getattr(data, 'batch_size', type(data).__name__)}")
        n = data.shape[1:].numel()
        if keep is not None:
            if not isinstance(keep, torch.Tensor) or keep.dtype != torch.bool or keep.numel() != S * n:
                raise ValueError(f"keep must be a bool tensor of {S * n} entries (batch {list(data.shape)}), got "
                                 f"{getattr(keep, 'dtype', type(keep).__name__)} {list(getattr(keep, 'shape', []))}")
            keep = keep.reshape(S, n)
        flat = data.reshape(S * n).exclude(MASK_KEY, BITS_KEY, "index")
        drop = timeout_rows(flat, self.truncated_key, self.terminated_key) if self.drop_truncated else None
        if drop is not None and bool(drop.any()):
            keep = ~drop.view(S, n) if keep is None else keep & ~drop.view(S, n)
        rows, slots, logical, bits = [], [], [], []
        cap = self.capacity
        for i, sampler in enumerate(self.samplers):
            if keep is None:
                rows_i = torch.arange(i * n, (i + 1) * n)
            else:
                rows_i = keep[i].nonzero().view(-1) + i * n
            k = rows_i.numel()
            if k == 0:
                continue
            index_i = torch.arange(self.cursors[i], self.cursors[i] + k) % cap
            table = self._leaves.get(sampler.storage_key)
            bits.append(sampler.new_masks(index_i, self.lengths[i], cap,
                                          None if table is None else table[i * cap : (i + 1) * cap]))
            self.cursors[i] = (self.cursors[i] + k) % cap
            self.lengths[i] = min(self.lengths[i] + k, cap)
            self.write_counts[i] += k
            self._sync_oldest(i)
            rows.append(rows_i)
            logical.append(index_i)
            slots.append(index_i + i * cap)
        if not rows:
            return
        rows_t, slots_t = torch.cat(rows), torch.cat(slots)
        if keep is not None:
            flat = flat[rows_t]
        flat.set("index", torch.cat(logical))
        flat.set(self.samplers[0].storage_key, torch.cat(bits))
        if not self._leaves:
            self._allocate(flat)
        for key, value in flat.items(include_nested=True, leaves_only=True):
            leaf = self._leaves.get(key)
            if leaf is None:
                raise KeyError(f"{key!r} was not in the first stored batch; every batch must have the same keys")
            leaf.index_copy_(0, slots_t, value)

    def _sync_oldest(self, i: int) -> None:
        # masks="position": seed i's mask table starts at its oldest transition once its memory is full
        sampler = self.samplers[i]
        full = sampler.masks == "position" and self.lengths[i] == self.capacity
        sampler.oldest = self.cursors[i] if full else 0

    # ------------------------------------------------------------------ sampling
    def _read_keys(self) -> list:
        return read_keys(self.sample_keys, list(self._leaves), self.samplers[0].storage_key)

    def sample(self) -> TensorDictBase:
        """Every seed's member-aligned batch, ``[S K, M]`` (seed ``i``'s rows ``[i K, (i+1) K)``), each drawn
        from its own memory with its own generator exactly as its single buffer draws it."""
        M, cap = self.batch_size, self.capacity
        index = [sampler.sample(view, M)[0] for sampler, view in zip(self.samplers, self._views)]
        slots = torch.cat([idx + i * cap for i, idx in enumerate(index)]) if len(index) > 1 else index[0]
        out = self._gather(slots)
        codec = self.samplers[0]
        if codec.storage_key in out and any(sm.oldest for sm in self.samplers):  # masks="position", full
            table = torch.cat([sm.to_positions(idx, cap) + i * cap for i, (sm, idx) in enumerate(zip(self.samplers, index))])
            out[codec.storage_key] = self._leaves[codec.storage_key][table]
        if codec.packed and codec.storage_key in out:
            out[MASK_KEY] = codec.decode(out.pop(codec.storage_key))
        out["index"] = torch.cat(index) if len(index) > 1 else index[0]
        return TensorDict(out, batch_size=slots.shape)

    def _gather(self, slots: torch.Tensor) -> dict:
        # {key: leaf[slots]} for the keys read, one op per leaf (the op of least fixed cost for its shape)
        return gather_keys(self._leaves.get, self._read_keys(), slots)

    # ------------------------------------------------------------------ seed i as a single buffer
    def single(self, i: int) -> BootstrapReplayBuffer:
        """Seed ``i``'s memory as its own :class:`BootstrapReplayBuffer` (a copy of the transitions; the
        generators are shared, so sampling from either advances both)."""
        rb = BootstrapReplayBuffer(seed=self.seeds[i], **self._single_kwargs)
        n, cap = self.lengths[i], self.capacity
        if n:
            part = TensorDict({k: v[i * cap : i * cap + n] for k, v in self._leaves.items()}, batch_size=[n])
            rb.storage.set(torch.arange(n), part)
        rb.writer.load_state_dict({"_cursor": self.cursors[i], "_write_count": self.write_counts[i]})
        rb.sampler.load_state_dict(self.samplers[i].state_dict())
        rb.set_rng(self.samplers[i].generator)
        rb._sync_oldest()
        return rb

    def dump_bytes(self, i: int) -> int:
        """About how many bytes :meth:`dumps` writes for seed ``i`` (its filled slots, every key)."""
        return self.lengths[i] * sum(v[0].numel() * v.element_size() for v in self._leaves.values())

    def _filled(self, i: int) -> BootstrapReplayBuffer:
        """Seed ``i``'s memory as a single buffer of its filled slots only (capacity = length): what
        :meth:`dumps` writes, so that a checkpoint is sized by what the memory holds, not by its capacity."""
        n = self.lengths[i]
        if n in (0, self.capacity):
            return self.single(i)
        rb = BootstrapReplayBuffer(seed=self.seeds[i], **{**self._single_kwargs, "capacity": n})
        cap = self.capacity
        rb.storage.set(torch.arange(n), TensorDict({k: v[i * cap : i * cap + n] for k, v in self._leaves.items()},
                                                   batch_size=[n]))
        rb.writer.load_state_dict({"_cursor": self.cursors[i], "_write_count": self.write_counts[i]})
        rb.sampler.load_state_dict(self.samplers[i].state_dict())
        rb.set_rng(self.samplers[i].generator)
        rb._sync_oldest()
        return rb

    def _stored_rows(self, path: Path) -> int | None:
        """The rows of a dumped storage (its ``storage/meta.json``); None if there is no storage."""
        meta = path / "storage" / "meta.json"
        if not meta.is_file():
            return None
        try:
            rows = json.loads(meta.read_text())["shape"][0]
        except (OSError, ValueError, KeyError, IndexError, TypeError, RecursionError) as e:
            raise ValueError(f"{meta} is unreadable ({type(e).__name__})") from None
        if not (isinstance(rows, int) and 1 <= rows <= self.capacity):
            raise ValueError(f"{meta} gives {rows!r} stored transitions; this memory holds 1 to "
                             f"{self.capacity} (training.replay_capacity)")
        return rows

    def dumps(self, i: int, path) -> None:
        """Write seed ``i``'s memory in its single buffer's :meth:`~BootstrapReplayBuffer.dumps` format, the
        storage holding only the filled slots (a memory that is not yet full is written as a buffer of
        capacity = its length; a full one exactly as the single buffer writes it)."""
        self._filled(i).dumps(path)

    def loads(self, i: int, path, *, shapes: dict | None = None) -> None:
        """Restore seed ``i``'s memory from a single buffer's (or :meth:`dumps`') folder, written full
        (capacity rows) or sized by its fill (fewer rows, never more than this memory's capacity).

        ``shapes`` (``{key: (shape of one transition's value, dtype)}``): the stored keys must be these, with
        these shapes and dtypes (a memory from another environment or a tampered one is refused here,
        not at the next write)."""
        rows = self._stored_rows(Path(path))
        rb = BootstrapReplayBuffer(seed=self.seeds[i], **{**self._single_kwargs, "capacity": rows or self.capacity})
        rb.loads(Path(path))
        n, cap = len(rb), self.capacity
        writer = rb.writer.state_dict()
        cursor, count = writer.get("_cursor"), writer.get("_write_count")
        if not (isinstance(cursor, int) and isinstance(count, int) and 0 <= cursor < cap and count >= n
                and (n == cap or cursor == n == count)):
            raise ValueError(f"{Path(path) / 'writer'}: cursor {cursor!r} and write count {count!r} do not fit "
                             f"a memory of {n} transitions and capacity {cap}")
        if n:
            stored = {k: rb.storage.leaf(k) for k in rb.storage.stored_keys()}
            for key, (shape, dtype) in (shapes or {}).items():
                value = stored.get(unravel_key(key))
                if value is None:
                    raise ValueError(f"{path}: the stored memory has no {key!r}")
                if tuple(value.shape[1:]) != tuple(shape) or value.dtype != dtype:
                    raise ValueError(f"{path}: {key!r} is stored as {list(value.shape[1:])} {value.dtype} per "
                                     f"transition; this run stores {list(shape)} {dtype}")
            if not self._leaves:
                self._allocate(TensorDict({k: v[:1] for k, v in stored.items()}, batch_size=[1]))
            for key, leaf in self._leaves.items():
                value = stored.get(key)
                if value is None:
                    raise KeyError(f"{path}: the stored memory has no {key!r}")
                leaf[i * cap : i * cap + n] = value[:n]
        self.lengths[i], self.cursors[i], self.write_counts[i] = n, int(writer["_cursor"]), int(writer["_write_count"])
        self._sync_oldest(i)
        self.samplers[i].load_state_dict(rb.sampler.state_dict())
        self.samplers[i].generator.set_state(rb.sampler.generator.get_state())

    def __repr__(self) -> str:
        return (f"{type(self).__name__}(seeds={self.seeds}, lengths={self.lengths}, capacity={self.capacity}, "
                f"num_members={self.num_members}, batch_size={self.batch_size})")
