"""Networks and actors: the batched K-member RPF ensemble Q-network and the policies built on it.

Moved: ``SampleEnsembleMember`` (an environment transform) lives in :mod:`rpf_torchrl.envs`; importing it
from here still works for one release, with a ``DeprecationWarning`` naming the new location.
"""

import warnings as _warnings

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

#: names that moved out of this package: name -> (new module, release in which the alias goes)
_MOVED = {"SampleEnsembleMember": "rpf_torchrl.envs"}


def __getattr__(name: str):
    if name in _MOVED:
        import importlib

        new = _MOVED[name]
        _warnings.warn(
            f"rpf_torchrl.modules.{name} moved to {new}.{name}: import it as `from {new} import {name}` "
            "(this alias is removed in the next release)",
            DeprecationWarning,
            stacklevel=2,
        )
        return getattr(importlib.import_module(new), name)
    raise AttributeError(f"module 'rpf_torchrl.modules' has no attribute {name!r}")
