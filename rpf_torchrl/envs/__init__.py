"""Intersection environment (Hoel, Tram, Sjöberg, ITSC 2020) as batched TorchRL components.

``IntersectionEnv`` (TorchRL ``EnvBase``), its config ``IntersectionConfig``, rendering helpers,
the gymnasium registration ``"rpf_torchrl/Intersection-v0"`` (registered on import), and the
environment transform ``SampleEnsembleMember`` (the per-episode ensemble member of Thompson
exploration, for any TorchRL env).
"""

from rpf_torchrl.envs.config import MAX_VEHICLES, SCENARIOS, IntersectionConfig
from rpf_torchrl.envs.intersection import (
    ACTION_NAMES,
    FALLBACK_ACTION,
    N_ACTIONS,
    OBS_DIM,
    OBS_FEATURES,
    IntersectionEnv,
)
from rpf_torchrl.envs.render import render_scene, save_gif
from rpf_torchrl.envs.transforms import SampleEnsembleMember
from rpf_torchrl.envs.gym_wrapper import GYM_ID, IntersectionGymEnv, MaskedDiscrete, register_gym

register_gym()

__all__ = [
    "IntersectionEnv",
    "IntersectionConfig",
    "N_ACTIONS",
    "FALLBACK_ACTION",
    "OBS_DIM",
    "OBS_FEATURES",
    "ACTION_NAMES",
    "MAX_VEHICLES",
    "SCENARIOS",
    "render_scene",
    "save_gif",
    "GYM_ID",
    "IntersectionGymEnv",
    "MaskedDiscrete",
    "register_gym",
    "SampleEnsembleMember",
]
