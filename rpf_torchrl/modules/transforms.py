"""Per-episode ensemble-member sampling for Thompson-style exploration (paper Alg. 1: ν ~ U{1, K}).

:class:`SampleEnsembleMember` is an environment transform: at every (partial) reset it draws a new
member index for the rows being reset, and it carries the index unchanged through steps, so that the
index is present in the root and ``next`` tensordicts like ``step_count`` from
:class:`~torchrl.envs.StepCounter`.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from torchrl.data import Categorical, Composite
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
        * reads ``ensemble_index_key`` from the input tensordict at each step (it must come from reset).

    Specs: ``Categorical(K, shape=batch_size, dtype=int64)`` is added to the observation spec and to the
    full state spec.

    Randomness: a private CPU :class:`torch.Generator` (seeded by ``seed``; ``None`` draws a
    non-deterministic seed). ``TransformedEnv.set_seed`` only seeds the base env in TorchRL, so seed the
    transform with its ``seed`` argument or :meth:`set_seed`. The generator state is saved in
    ``state_dict()`` (as extra state) and restored by ``load_state_dict()``, so a resumed run draws the
    same sequence of ν. Each reset draws one value per batch row (also for rows not reset), so the
    sequence does not depend on which rows are reset.

    Args (keyword-only):
        num_members: K (>= 1).
        seed: seed of the private generator.
        ensemble_index_key: output key.

    >>> t = SampleEnsembleMember(num_members=10, seed=0)
    >>> t.num_members, t.ensemble_index_key
    (10, 'ensemble_index')
    >>> t2 = SampleEnsembleMember(num_members=10, seed=123)
    >>> t2.load_state_dict(t.state_dict())
    <All keys matched successfully>
    >>> bool((t._sample(torch.Size([20])) == t2._sample(torch.Size([20]))).all())
    True
    """

    def __init__(self, *, num_members: int, seed: int | None = None, ensemble_index_key="ensemble_index"):
        if isinstance(num_members, bool) or not isinstance(num_members, int) or num_members < 1:
            raise ValueError(f"num_members must be a positive int, got {num_members!r}")
        super().__init__(in_keys=[], out_keys=[ensemble_index_key])
        self.num_members = num_members
        self.ensemble_index_key = ensemble_index_key
        self._generator = torch.Generator(device="cpu")
        self.set_seed(seed)

    # ---------------------------------------------------------------- randomness
    def set_seed(self, seed: int | None) -> None:
        """(Re)seed the private generator; ``None`` picks a non-deterministic seed."""
        if seed is None:
            self._generator.seed()
        else:
            self._generator.manual_seed(int(seed))

    def get_extra_state(self):
        return {"generator_state": self._generator.get_state()}

    def set_extra_state(self, state) -> None:
        self._generator.set_state(state["generator_state"])

    def _sample(self, shape: torch.Size, device=None) -> torch.Tensor:
        idx = torch.randint(0, self.num_members, tuple(shape), generator=self._generator, dtype=torch.int64)
        return idx if device is None else idx.to(device)

    # ---------------------------------------------------------------- env hooks
    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        batch = tensordict_reset.batch_size
        device = tensordict_reset.device
        new_B = self._sample(batch, device)
        prev_B = tensordict.get(self.ensemble_index_key, None) if tensordict is not None else None
        reset = tensordict.get("_reset", None) if tensordict is not None else None
        if prev_B is not None and reset is not None:
            # done-shaped [*B, 1] (or [*B, ...]) -> [*B]
            reset_B = reset.reshape(*batch, -1).any(-1)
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

    def _spec(self, shape, device) -> Categorical:
        return Categorical(self.num_members, shape=shape, dtype=torch.int64, device=device)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        spec = self._spec(observation_spec.shape, observation_spec.device)
        observation_spec[self.ensemble_index_key] = spec
        return observation_spec

    def transform_input_spec(self, input_spec: Composite) -> Composite:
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
