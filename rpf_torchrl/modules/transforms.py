"""Deprecated location: ``SampleEnsembleMember`` moved to :mod:`rpf_torchrl.envs` (``rpf_torchrl.envs.transforms``).

Importing this module still works for one release, with a ``DeprecationWarning`` naming the new location.
"""

import warnings

from rpf_torchrl.envs.transforms import SampleEnsembleMember

warnings.warn(
    "rpf_torchrl.modules.transforms moved to rpf_torchrl.envs.transforms: import SampleEnsembleMember as "
    "`from rpf_torchrl.envs import SampleEnsembleMember` (this module is removed in the next release)",
    DeprecationWarning,
    stacklevel=2,
)

__all__ = ["SampleEnsembleMember"]
