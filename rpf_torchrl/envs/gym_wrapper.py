"""gymnasium view of a single :class:`~rpf_torchrl.envs.IntersectionEnv` (``"rpf_torchrl/Intersection-v0"``).

Registered by ``import rpf_torchrl`` (gymnasium 1.x loads no plugins); ``gymnasium.make`` also
accepts the ``"module:id"`` form, ``gymnasium.make("rpf_torchrl:rpf_torchrl/Intersection-v0")``,
which imports the package first.

* observation: ``Dict(observation=Box(-1, 1, (27,), float32), action_mask=MultiBinary(7))``
  (the mask as int8 0/1; column 6, the fallback a_safe, is always 1), also in
  ``info["action_mask"]`` as bool;
* action: ``Discrete(7)`` (:class:`MaskedDiscrete`): 0 take way, 1 give way, 2..5 follow car 1..4,
  6 the fallback a_safe. gymnasium's convention for masks is ``action_space.sample(mask=obs["action_mask"])``
  (also through ``make_vec``: ``envs.action_space.sample(mask=tuple(obs["action_mask"]))``);
  a bare ``sample()`` on the single env draws among its current legal actions too, so
  ``gymnasium.utils.env_checker.check_env`` and random agents never hit a masked action;
* ``action_masks()`` returns the current mask (bool ``[7]``), the method sb3-contrib's
  ``MaskablePPO`` reads;
* ``illegal_action``: ``"raise"`` (default) refuses a masked action with ``ValueError``;
  ``"fallback"`` replaces a masked action by the fallback a_safe (6), for agents that cannot mask
  (e.g. stable-baselines3's DQN); ``info["illegal_action"]`` then says that it happened.
  An action that is not an integer in 0..6 (``1.9``, ``"2"``, ``7``) is always refused;
* ``info``: ``collision``, ``goal_reached`` (bool), ``action_mask`` and ``illegal_action``.
"""

from __future__ import annotations

import dataclasses
import numbers
from typing import Any, Optional

import gymnasium as gym
import numpy as np
import torch

from rpf_torchrl.envs.config import IntersectionConfig
from rpf_torchrl.envs.intersection import FALLBACK_ACTION, N_ACTIONS, OBS_DIM, IntersectionEnv

__all__ = ["MaskedDiscrete", "IntersectionGymEnv", "GYM_ID", "register_gym"]

GYM_ID = "rpf_torchrl/Intersection-v0"
_N = N_ACTIONS + 1
_ENV_KWARGS = {f.name for f in dataclasses.fields(IntersectionConfig)} | {"config", "seed", "device"}


class MaskedDiscrete(gym.spaces.Discrete):
    """``Discrete(n)`` whose bare :meth:`sample` respects ``self.legal``; ``sample(mask=...)`` is gymnasium's own."""

    def __init__(self, n: int, legal: Optional[np.ndarray] = None, seed: Any = None):
        super().__init__(n, seed=seed)
        self.legal = np.ones(n, dtype=bool) if legal is None else np.asarray(legal, dtype=bool)

    def sample(self, mask: Optional[np.ndarray] = None, probability: Optional[np.ndarray] = None) -> np.int64:
        if mask is None and probability is None:
            mask = self.legal.astype(np.int8)
        return super().sample(mask=mask, probability=probability)


class IntersectionGymEnv(gym.Env):
    """gymnasium ``Env`` around a batch-``[]`` :class:`IntersectionEnv` (other keyword args go to it).

    Args:
        render_mode: ``None`` or ``"rgb_array"``.
        illegal_action: ``"raise"`` (default) or ``"fallback"`` (a masked action becomes a_safe, 6).
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 4}

    def __init__(self, render_mode: Optional[str] = None, illegal_action: str = "raise", **env_kwargs: Any):
        unknown = sorted(set(env_kwargs) - _ENV_KWARGS)
        if unknown:  # the standard message: torchrl's GymEnv retries without e.g. 'frameskip'
            raise TypeError(f"IntersectionGymEnv.__init__() got an unexpected keyword argument {unknown[0]!r}")
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode={render_mode!r} must be None or 'rgb_array'")
        if illegal_action not in ("raise", "fallback"):
            raise ValueError(f"illegal_action={illegal_action!r} must be 'raise' or 'fallback'")
        self.render_mode = render_mode
        self.illegal_action = illegal_action
        self.env = IntersectionEnv(batch_size=[], **env_kwargs)
        self.observation_space = gym.spaces.Dict(
            {
                "observation": gym.spaces.Box(-1.0, 1.0, (OBS_DIM,), dtype=np.float32),
                "action_mask": gym.spaces.MultiBinary(_N),
            }
        )
        self.action_space = MaskedDiscrete(_N)
        self._td = None
        self._mask = np.ones(_N, dtype=bool)

    def _convert(self, td, illegal: bool = False) -> tuple[dict, dict]:
        mask = td["action_mask"].cpu().numpy().astype(bool)
        self._mask = mask
        self.action_space.legal = mask
        obs = {
            "observation": td["observation"].cpu().numpy().astype(np.float32),
            "action_mask": mask.astype(np.int8),
        }
        info = {
            "action_mask": mask.copy(),
            "collision": bool(td["collision"]),
            "goal_reached": bool(td["goal_reached"]),
            "illegal_action": illegal,
        }
        return obs, info

    def action_masks(self) -> np.ndarray:
        """Current legal actions, bool ``[7]`` (sb3-contrib ``MaskablePPO``'s convention)."""
        return self._mask.copy()

    def reset(self, *, seed: Optional[int] = None, options: Optional[dict] = None):
        super().reset(seed=seed)
        if seed is not None:
            self.env.set_seed(int(seed))
            self.action_space.seed(int(seed))
        self._td = self.env.reset()
        return self._convert(self._td)

    @staticmethod
    def _as_action(action) -> int:
        a = action
        if isinstance(a, torch.Tensor):
            a = a.detach().cpu().numpy()
        if isinstance(a, np.ndarray) and a.size == 1 and a.dtype.kind in "iu":
            a = a.reshape(()).item()
        if isinstance(a, (bool, np.bool_)) or not isinstance(a, numbers.Integral):
            raise ValueError(
                f"action={action!r} ({type(action).__name__}) must be an integer in 0..{FALLBACK_ACTION} "
                "(0 take way, 1 give way, 2..5 follow car 1..4, 6 fallback)"
            )
        a = int(a)
        if not 0 <= a <= FALLBACK_ACTION:
            raise ValueError(f"action={a} is out of range 0..{FALLBACK_ACTION}")
        return a

    def step(self, action):
        if self._td is None:
            raise RuntimeError("call reset() before step()")
        a = self._as_action(action)
        illegal = not bool(self._mask[a])
        if illegal and self.illegal_action == "fallback":
            a = FALLBACK_ACTION
        td = self._td.clone(False)
        td["action"] = torch.tensor(a, dtype=torch.int64, device=self.env.device)
        nxt = self.env.step(td)["next"]
        self._td = nxt
        obs, info = self._convert(nxt, illegal)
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
