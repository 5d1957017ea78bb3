"""The factories that training and evaluation share, so that imports run one way.

``rpf_torchrl.train`` (the trainer) and ``rpf_torchrl.evaluation`` (the test sets, ``load_agent``) both
build networks from an :class:`~rpf_torchrl.config.AgentConfig`; the factory lives here, below both:
scripts → reproduce → evaluation / train → factory → config, modules. It imports nothing of
``train`` or ``evaluation`` (``tests/test_imports.py`` checks it).

``rpf_torchrl.train.make_network`` and ``rpf_torchrl.train.SEED_OFFSETS`` stay importable (re-exports).
"""

from __future__ import annotations

import torch

from rpf_torchrl.config import AgentConfig
from rpf_torchrl.modules import EnsembleQNetwork

#: Offsets of the derived seeds from the run's seed (one place for every RNG of a run). The network is
#: initialised from the global torch RNG seeded with ``seed + SEED_OFFSETS["network"]``.
SEED_OFFSETS = {"env": 0, "replay": 1, "member": 2, "network": 0, "explore": 4}


def make_network(agent: AgentConfig, *, seed: int | None = None) -> EnsembleQNetwork:
    """The ensemble Q-network of one agent (K=1, beta=0 for DQN); with ``seed``, initialised from the
    global torch RNG seeded with ``seed + SEED_OFFSETS["network"]`` (the caller's RNG state is kept)."""
    net = agent.network
    kwargs = dict(
        num_members=agent.num_members,
        prior_scale=agent.prior_scale,
        slot_hidden=list(net.slot_hidden),
        ego_hidden=net.ego_hidden,
        joint_hidden=net.joint_hidden,
        prior_joint_hidden=net.prior_joint_hidden,
        dueling=net.dueling,
        init=net.init,
    )
    if seed is None:
        return EnsembleQNetwork(**kwargs)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed + SEED_OFFSETS["network"])
        return EnsembleQNetwork(**kwargs)


__all__ = ["SEED_OFFSETS", "make_network"]
