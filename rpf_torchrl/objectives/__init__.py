"""Objectives: the member-aligned ensemble Double-DQN loss (Huber δ) and its factories."""

from rpf_torchrl.objectives.ensemble_dqn import (
    EnsembleDQNLoss,
    make_ensemble_dqn_loss,
    make_loss_and_updater,
    make_optimizer,
    update_step,
)

__all__ = ["EnsembleDQNLoss", "make_ensemble_dqn_loss", "make_loss_and_updater", "make_optimizer", "update_step"]
