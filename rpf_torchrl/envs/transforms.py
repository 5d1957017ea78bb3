"""Per-episode ensemble-member sampling for Thompson-style exploration (paper Alg. 1: ν ~ U{1, K}).

:class:`SampleEnsembleMember` is an environment transform: at every (partial) reset it draws a new
member index for the rows being reset, and it carries the index unchanged through steps, so that the
index is present in the root and ``next`` tensordicts like ``step_count`` from
:class:`~torchrl.envs.StepCounter`.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from torchrl.data import Categorical, Composite, MultiOneHot, OneHot
from torchrl.envs.transforms import Transform

__all__ = ["SampleEnsembleMember"]


class SampleEnsembleMember(Transform):
    """Writes ``ensemble_index`` ν ~ U{0, …, K−1} at reset and carries it through the episode.

    Keys:
        * writes ``ensemble_index_key`` (default ``"ensemble_index"``): ``[*B]`` int64 in ``{0..K−1}``
          (``*B`` = the env's batch size), in the reset tensordict and in every ``next`` tensordict;
        * reads ``"_reset"`` (done-shaped, ``[*B, 1]``) on partial resets: only rows being reset get a new
          ν, the others keep theirs (read back from the input tensordict, which is why the key is also
          declared in the state spec, as ``StepCounter`` does with ``step_count``);
        * reads ``ensemble_index_key`` from the input tensordict at each step (it must come from reset);
        * checks, before the env below it steps, what the policy wrote: ``action_value_key`` (default
          ``"action_value"``, ``[*B, K, A]`` of an ensemble actor) must have ``K = num_members`` members
          (``SampleEnsembleMember(num_members=3)`` in front of a K = 5 network would use members 0–2
          only), and every action of the env's action spec must have the spec's shape (an integer index
          written into a one-hot env would be read as action 0). Either misuse raises ``ValueError``
          naming the argument to set; nothing is written.

    Specs: ``Categorical(K, shape=batch_size, dtype=int64)`` is added to the observation spec and to the
    full state spec.

    Randomness: a private CPU :class:`torch.Generator` (seeded by ``seed``; ``None`` draws a
    non-deterministic seed). A list of S seeds (population training) gives S generators: the batch's
    rows are S contiguous groups, group g drawing exactly what a transform seeded with ``seed[g]``
    draws for a batch of ``B / S`` rows. ``TransformedEnv.set_seed`` only seeds the base env in TorchRL, so seed the
    transform with its ``seed`` argument or :meth:`set_seed`. The generator state is saved in
    ``state_dict()`` (as extra state) and restored by ``load_state_dict()``, so a resumed run draws the
    same sequence of ν. Each reset draws one value per batch row (also for rows not reset), so the
    sequence does not depend on which rows are reset; with row groups, per group that has a row reset; a
    reset of no row draws nothing.

    Args (keyword-only):
        num_members: K (>= 1), the ensemble network's ``num_members``.
        seed: seed of the private generator (int), or one seed per row group (list of int).
        ensemble_index_key: output key.
        action_value_key: where an ensemble actor writes its ``[*B, K, A]`` values, checked against
            ``num_members`` at each step (``None``: not checked).

    >>> t = SampleEnsembleMember(num_members=10, seed=0)
    >>> t.num_members, t.ensemble_index_key
    (10, 'ensemble_index')
    >>> t2 = SampleEnsembleMember(num_members=10, seed=123)
    >>> t2.load_state_dict(t.state_dict())
    <All keys matched successfully>
    >>> bool((t._sample(torch.Size([20])) == t2._sample(torch.Size([20]))).all())
    True
    """

    def __init__(self, *, num_members: int, seed: int | list[int] | None = None, ensemble_index_key="ensemble_index",
                 action_value_key="action_value"):
        if isinstance(num_members, bool) or not isinstance(num_members, int) or num_members < 1:
            raise ValueError(f"SampleEnsembleMember: num_members must be a positive int (the network's K), "
                             f"got {num_members!r}")
        super().__init__(in_keys=[], out_keys=[ensemble_index_key])
        self.num_members = num_members
        self.ensemble_index_key = ensemble_index_key
        self.action_value_key = action_value_key
        self._action_shapes: dict | None = None  # the env's action specs below this transform (lazily)
        self.set_seed(seed)

    # ---------------------------------------------------------------- randomness
    def set_seed(self, seed: int | list[int] | None) -> None:
        """(Re)seed the private generator(s); ``None`` picks a non-deterministic seed."""
        if isinstance(seed, bool) or not (seed is None or isinstance(seed, int) or isinstance(seed, (list, tuple))):
            raise TypeError(f"SampleEnsembleMember: seed must be None, an int or a list of ints, got {seed!r}")
        seeds = [seed] if seed is None or isinstance(seed, int) else list(seed)
        if not seeds:
            raise ValueError("SampleEnsembleMember: seed is an empty list of group seeds; pass an int or one int per group")
        if any(isinstance(s, bool) or not isinstance(s, int) for s in seeds if s is not None):
            raise TypeError(f"SampleEnsembleMember: seed must be None, an int or a list of ints, got {seed!r}")
        self._generators = [torch.Generator(device="cpu") for _ in seeds]
        for g, s in zip(self._generators, seeds):
            g.seed() if s is None else g.manual_seed(int(s))

    @property
    def num_groups(self) -> int:
        """Row groups with a generator each (``len(seed)`` for a list of seeds, else 1)."""
        return len(self._generators)

    def get_extra_state(self):
        return {"generator_state": [g.get_state() for g in self._generators]}

    def set_extra_state(self, state) -> None:
        for g, st in zip(self._generators, state["generator_state"], strict=True):
            g.set_state(st)

    def _sample(self, shape: torch.Size, device=None, reset_B: torch.Tensor | None = None) -> torch.Tensor:
        """Draws for a batch of ``shape``; with several row groups, a group draws only if one of its rows
        is in ``reset_B`` (``None``: all are), so each group's sequence is that of a transform of its rows
        alone; the rows of a group that does not draw are 0 (the caller keeps their previous value)."""
        shape = tuple(shape)
        S = len(self._generators)
        if reset_B is not None and not bool(reset_B.any()):  # no row is reset: nothing is drawn
            return torch.zeros(shape, dtype=torch.int64, device=device)
        if S == 1:
            idx = torch.randint(0, self.num_members, shape, generator=self._generators[0], dtype=torch.int64)
            return idx if device is None else idx.to(device)
        if len(shape) == 0 or shape[0] % S:
            raise ValueError(f"{S} row groups need a batch whose first dim is divisible by {S}, got {shape}")
        n = shape[0] // S
        idx = torch.zeros(shape, dtype=torch.int64)
        for i, g in enumerate(self._generators):
            if reset_B is None or bool(reset_B[i * n : (i + 1) * n].any()):
                idx[i * n : (i + 1) * n] = torch.randint(0, self.num_members, (n, *shape[1:]), generator=g,
                                                         dtype=torch.int64)
        return idx if device is None else idx.to(device)

    # ---------------------------------------------------------------- env hooks
    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        batch = tensordict_reset.batch_size
        device = tensordict_reset.device
        prev_B = tensordict.get(self.ensemble_index_key, None) if tensordict is not None else None
        reset = tensordict.get("_reset", None) if tensordict is not None else None
        # done-shaped [*B, 1] (or [*B, ...]) -> [*B]
        reset_B = reset.reshape(*batch, -1).any(-1) if reset is not None else None
        new_B = self._sample(batch, device, reset_B)
        if prev_B is not None and reset_B is not None:
            new_B = torch.where(reset_B, new_B, prev_B.to(new_B.device).reshape(batch))
        tensordict_reset.set(self.ensemble_index_key, new_B)
        return tensordict_reset

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        idx = tensordict.get(self.ensemble_index_key, None)
        if idx is None:
            raise KeyError(
                f"SampleEnsembleMember: {self.ensemble_index_key!r} not in the step input; "
                "it is written at reset, call env.reset() first and pass its output on."
            )
        next_tensordict.set(self.ensemble_index_key, idx.clone())
        return next_tensordict

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        # the policy's output, before the env below this transform steps with it
        key = self.action_value_key
        value = None if key is None else tensordict.get(key, None)
        if value is not None and value.dim() == tensordict.batch_dims + 2 and value.shape[-2] != self.num_members:
            raise ValueError(
                f"SampleEnsembleMember(num_members={self.num_members}) draws members 0..{self.num_members - 1}, but "
                f"the actor's {key!r} has {value.shape[-2]} members (shape {list(value.shape)}): set "
                f"num_members={value.shape[-2]}, the network's num_members"
            )
        if self._action_shapes is None:  # the specs were not built yet (e.g. env.step before any spec access)
            try:
                parent = self.parent
                self._action_shapes = {} if parent is None else self._snapshot(parent.full_action_spec)
            except Exception:  # no parent to read (a detached transform): nothing to check against
                self._action_shapes = {}
        for action_key, (shape, what, one_hot) in self._action_shapes.items():
            action = tensordict.get(action_key, None)
            # a one-hot action must have the spec's shape; an index only its size (an env may squeeze [*B, 1])
            if action is not None and (action.shape != shape if one_hot else action.numel() != shape.numel()):
                raise ValueError(
                    f"the policy wrote {action_key!r} of shape {list(action.shape)} ({action.dtype}) but the env's "
                    f"action spec is {what} of shape {list(shape)}: build the actor with action_spec=env.action_spec "
                    f"(e.g. make_thompson_actor(net, action_spec=env.action_spec)) so it writes the env's encoding"
                )
        return tensordict

    @staticmethod
    def _snapshot(actions: Composite) -> dict:
        # {action key: (shape, description, one-hot?)} of a full action spec
        return {
            k: (spec.shape, type(spec).__name__ + (f"(n={spec.space.n})" if hasattr(spec.space, "n") else ""),
                isinstance(spec, (OneHot, MultiOneHot)))
            for k, spec in actions.items(True, True)
        }

    def _spec(self, shape, device) -> Categorical:
        return Categorical(self.num_members, shape=shape, dtype=torch.int64, device=device)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        spec = self._spec(observation_spec.shape, observation_spec.device)
        observation_spec[self.ensemble_index_key] = spec
        return observation_spec

    def transform_input_spec(self, input_spec: Composite) -> Composite:
        actions = input_spec.get("full_action_spec", None)
        if actions is not None:  # what the env below expects (checked in _inv_call); a snapshot, specs are mutable
            self._action_shapes = self._snapshot(actions)
        if input_spec["full_state_spec"] is None:
            input_spec["full_state_spec"] = Composite(shape=input_spec.shape, device=input_spec.device)
        input_spec["full_state_spec", self.ensemble_index_key] = self._spec(
            input_spec.shape, input_spec.device
        )
        return input_spec

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        raise NotImplementedError(
            "SampleEnsembleMember only acts through an env's reset/step (append it to a TransformedEnv)."
        )

    def __repr__(self) -> str:
        return (
            f"{self.__class__.__name__}(num_members={self.num_members}, "
            f"ensemble_index_key={self.ensemble_index_key!r})"
        )
