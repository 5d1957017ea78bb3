"""Shared fixtures: a tiny batched EnvBase with the project's observation/action-mask/action layout (module
and transform tests); one torch thread."""

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Binary, Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase


class MockIntersectionEnv(EnvBase):
    """Batch [*B]; observation [*B, 27] in [-1, 1], action_mask [*B, 6], action Categorical(7).

    Row ``i`` ends its episode after ``horizon[i]`` steps (different per row, so that rollouts without
    ``break_when_any_done`` trigger partial resets). Supports partial resets through ``"_reset"``.
    """

    def __init__(self, batch_size=(), horizons=None, seed=0):
        super().__init__(batch_size=torch.Size(batch_size))
        B = self.batch_size
        self.observation_spec = Composite(
            observation=Bounded(-1.0, 1.0, shape=(*B, 27), dtype=torch.float32),
            action_mask=Binary(n=6, shape=(*B, 6), dtype=torch.bool),
            shape=B,
        )
        self.action_spec = Categorical(7, shape=B, dtype=torch.int64)
        self.reward_spec = Unbounded(shape=(*B, 1))
        n = max(1, B.numel())
        if horizons is None:
            horizons = torch.arange(n) % 4 + 2
        self.horizon = torch.as_tensor(horizons, dtype=torch.int64).reshape(B)
        self.count = torch.zeros(B, dtype=torch.int64)
        self._gen = torch.Generator().manual_seed(seed)

    def _obs_td(self):
        B = self.batch_size
        obs = torch.rand(*B, 27, generator=self._gen) * 2 - 1
        mask = torch.rand(*B, 6, generator=self._gen) < 0.6
        mask[..., 1] = True  # give way always available
        return {"observation": obs, "action_mask": mask}

    def _reset(self, tensordict):
        B = self.batch_size
        reset = tensordict.get("_reset", None) if tensordict is not None else None
        if reset is None:
            self.count.zero_()
        else:
            self.count = torch.where(reset.reshape(B), torch.zeros_like(self.count), self.count)
        return TensorDict(
            {**self._obs_td(), "done": torch.zeros(*B, 1, dtype=torch.bool),
             "terminated": torch.zeros(*B, 1, dtype=torch.bool)},
            batch_size=B,
        )

    def _step(self, tensordict):
        B = self.batch_size
        self.count = self.count + 1
        done = (self.count >= self.horizon).reshape(*B, 1)
        return TensorDict(
            {**self._obs_td(), "reward": torch.zeros(*B, 1), "done": done, "terminated": done.clone()},
            batch_size=B,
        )

    def _set_seed(self, seed):
        self._gen.manual_seed(int(seed) if seed is not None else 0)


@pytest.fixture
def mock_env_cls():
    """The :class:`MockIntersectionEnv` class (a fixture, so tests need no package imports)."""
    return MockIntersectionEnv


@pytest.fixture
def one_thread():
    """One torch thread for the test, as training runs (thousands of tiny ops: faster, immune to other
    processes on the cores, and a matmul's sums split the same way every time)."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)
