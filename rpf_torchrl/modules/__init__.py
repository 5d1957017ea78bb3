"""Networks and actors: the batched K-member RPF ensemble Q-network and the policies built on it."""

from rpf_torchrl.modules.ensemble import (
    EnsembleLinear,
    EnsembleQNetwork,
    EnsembleQNetworkMode,
    make_ensemble_value_module,
)

__all__ = [
    "EnsembleLinear",
    "EnsembleQNetwork",
    "EnsembleQNetworkMode",
    "make_ensemble_value_module",
]
