"""Networks and actors: the batched K-member RPF ensemble Q-network and the policies built on it."""

from rpf_torchrl.modules.actors import (
    FALLBACK_ACTION,
    ConfidenceGatedQValueModule,
    GroupedRNG,
    ThompsonQValueModule,
    make_dqn_actor,
    make_gated_actor,
    make_thompson_actor,
)
from rpf_torchrl.modules.ensemble import (
    EnsembleLinear,
    EnsembleQNetwork,
    EnsembleQNetworkMode,
    make_ensemble_value_module,
)

__all__ = [
    "FALLBACK_ACTION",
    "ConfidenceGatedQValueModule",
    "EnsembleLinear",
    "EnsembleQNetwork",
    "EnsembleQNetworkMode",
    "GroupedRNG",
    "ThompsonQValueModule",
    "make_dqn_actor",
    "make_ensemble_value_module",
    "make_gated_actor",
    "make_thompson_actor",
]
