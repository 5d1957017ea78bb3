"""gymnasium view of a single :class:`~rpf_torchrl.envs.IntersectionEnv` (``"rpf_torchrl/Intersection-v0"``).

* observation: ``Dict(observation=Box(-1, 1, (27,), float32), action_mask=MultiBinary(6))``
  (the mask as int8 0/1, also in ``info["action_mask"]`` as bool);
* action: :class:`MaskedDiscrete` ``Discrete(7)`` (0..5 learned actions, 6 the fallback a_safe)
  whose ``sample()`` draws uniformly among the currently legal learned actions, so that
  ``gymnasium.utils.env_checker.check_env`` and random agents never hit a masked action;
  a masked action passed explicitly to ``step`` still raises ``ValueError``;
* ``info``: ``collision``, ``goal_reached`` (bool) and ``action_mask``.
"""

from __future__ import annotations

from typing import Any, Optional

import gymnasium as gym
import numpy as np
import torch

from rpf_torchrl.envs.intersection import N_ACTIONS, OBS_DIM, IntersectionEnv

__all__ = ["MaskedDiscrete", "IntersectionGymEnv", "GYM_ID", "register_gym"]

GYM_ID = "rpf_torchrl/Intersection-v0"


class MaskedDiscrete(gym.spaces.Discrete):
    """``Discrete(n)`` whose :meth:`sample` respects ``self.legal`` (bool array of length ``n``) unless a mask is given."""

    def __init__(self, n: int, legal: Optional[np.ndarray] = None, seed: Any = None):
        super().__init__(n, seed=seed)
        self.legal = np.ones(n, dtype=bool) if legal is None else np.asarray(legal, dtype=bool)

    def sample(self, mask: Optional[np.ndarray] = None, probability: Optional[np.ndarray] = None) -> np.int64:
        if mask is None and probability is None:
            mask = self.legal.astype(np.int8)
        return super().sample(mask=mask, probability=probability)


class IntersectionGymEnv(gym.Env):
    """gymnasium ``Env`` around a batch-``[]`` :class:`IntersectionEnv` (keyword args go to it)."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 4}

    def __init__(self, render_mode: Optional[str] = None, **env_kwargs: Any):
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode={render_mode!r} must be None or 'rgb_array'")
        self.render_mode = render_mode
        env_kwargs.pop("batch_size", None)
        self.env = IntersectionEnv(batch_size=[], **env_kwargs)
        self.observation_space = gym.spaces.Dict(
            {
                "observation": gym.spaces.Box(-1.0, 1.0, (OBS_DIM,), dtype=np.float32),
                "action_mask": gym.spaces.MultiBinary(N_ACTIONS),
            }
        )
        self.action_space = MaskedDiscrete(N_ACTIONS + 1)
        self._td = None

    def _convert(self, td) -> tuple[dict, dict]:
        mask = td["action_mask"].cpu().numpy().astype(bool)
        legal = np.concatenate([mask, np.zeros(1, dtype=bool)])  # the fallback is never sampled
        self.action_space.legal = legal
        obs = {
            "observation": td["observation"].cpu().numpy().astype(np.float32),
            "action_mask": mask.astype(np.int8),
        }
        info = {
            "action_mask": mask,
            "collision": bool(td["collision"]),
            "goal_reached": bool(td["goal_reached"]),
        }
        return obs, info

    def reset(self, *, seed: Optional[int] = None, options: Optional[dict] = None):
        super().reset(seed=seed)
        if seed is not None:
            self.env.set_seed(int(seed))
            self.action_space.seed(int(seed))
        self._td = self.env.reset()
        return self._convert(self._td)

    def step(self, action):
        if self._td is None:
            raise RuntimeError("call reset() before step()")
        a = int(action)
        td = self._td.clone(False)
        td["action"] = torch.tensor(a, dtype=torch.int64, device=self.env.device)
        nxt = self.env.step(td)["next"]
        self._td = nxt
        obs, info = self._convert(nxt)
        return obs, float(nxt["reward"]), bool(nxt["terminated"]), bool(nxt["truncated"]), info

    def render(self):
        if self.render_mode == "rgb_array":
            return self.env.render(0)
        return None

    def close(self):
        pass


def register_gym() -> None:
    """Register ``"rpf_torchrl/Intersection-v0"`` with gymnasium (idempotent)."""
    if GYM_ID not in gym.registry:
        gym.register(id=GYM_ID, entry_point="rpf_torchrl.envs.gym_wrapper:IntersectionGymEnv")

