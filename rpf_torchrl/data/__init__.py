"""Replay: the bootstrapped shared-storage replay buffer and its member-aligned sampler."""

from rpf_torchrl.data.bootstrap import (
    BITS_KEY,
    MASK_KEY,
    BootstrapMemmapStorage,
    BootstrapReplayBuffer,
    BootstrapSampler,
    BootstrapStorage,
    make_bootstrap_replay_buffer,
)
from rpf_torchrl.data.population import PopulationReplayBuffer

__all__ = [
    "BITS_KEY",
    "MASK_KEY",
    "BootstrapMemmapStorage",
    "BootstrapReplayBuffer",
    "BootstrapSampler",
    "BootstrapStorage",
    "make_bootstrap_replay_buffer",
    "PopulationReplayBuffer",
]
