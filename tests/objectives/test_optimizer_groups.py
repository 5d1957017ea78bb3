"""make_optimizer's parameter groups: the fused kernel where a population stays bit for bit its seeds, or
(``fused=False``, ``training.fused_adam=false``) the single-tensor kernel everywhere, as before round 3."""

import tempfile

import pytest
import torch

from rpf_torchrl.config import compose, to_config
from rpf_torchrl.modules import EnsembleQNetwork
from rpf_torchrl.objectives import EnsembleDQNLoss, make_optimizer
from rpf_torchrl.objectives.ensemble_dqn import FUSED_BLOCK
from rpf_torchrl.train import Trainer


def test_fused_group_holds_exactly_the_tensors_whose_per_agent_block_is_whole_vectors():
    loss = EnsembleDQNLoss(EnsembleQNetwork(num_members=2, population_size=3))
    fused, single = make_optimizer(loss, lr=5e-4).param_groups
    assert fused["fused"] and not single["fused"] and not single["foreach"]
    assert all((p.numel() // 3) % FUSED_BLOCK == 0 for p in fused["params"])
    assert all((p.numel() // 3) % FUSED_BLOCK != 0 for p in single["params"])
    assert len(fused["params"]) + len(single["params"]) == len(list(loss.parameters()))


def test_unfused_is_one_single_tensor_group_over_every_parameter():
    loss = EnsembleDQNLoss(EnsembleQNetwork(num_members=2))
    (group,) = make_optimizer(loss, lr=1e-3, fused=False).param_groups
    assert group["fused"] is False and group["foreach"] is False and group["lr"] == 1e-3
    assert [id(p) for p in group["params"]] == [id(p) for p in loss.parameters()]


@pytest.mark.parametrize("fused", [True, False])
def test_the_trainer_builds_the_optimizer_the_config_names(fused):
    cfg = to_config(compose(["training=debug", "agent=rpf", f"training.fused_adam={str(fused).lower()}"]))
    trainer = Trainer(cfg, tempfile.mkdtemp())
    assert [bool(g["fused"]) for g in trainer.optim.param_groups] == ([True, False] if fused else [False])
