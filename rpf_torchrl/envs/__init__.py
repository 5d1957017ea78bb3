"""Intersection environment (Hoel, Tram, Sjöberg, ITSC 2020) as batched TorchRL components.

``IntersectionEnv`` (TorchRL ``EnvBase``), its config ``IntersectionConfig``, rendering helpers
and the gymnasium registration ``"rpf_torchrl/Intersection-v0"`` (registered on import).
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
]
