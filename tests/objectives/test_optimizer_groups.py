"""An Adam state saved with all parameters in one group (before the fused group) resumes in make_optimizer's groups."""

import torch

from rpf_torchrl.modules import EnsembleQNetwork
from rpf_torchrl.objectives import EnsembleDQNLoss, make_optimizer
from rpf_torchrl.train import _regroup_optim_state


def test_a_one_group_adam_state_loads_into_the_fused_and_single_groups_parameter_by_parameter():
    torch.manual_seed(0)
    loss = EnsembleDQNLoss(EnsembleQNetwork(num_members=1, prior_scale=0.0))  # DQN: groups interleave
    params = list(loss.parameters())
    old = torch.optim.Adam(params, lr=5e-4, foreach=False, fused=False)  # the layout before round 3
    for p in params:
        p.grad = torch.randn_like(p)
    old.step()
    new = make_optimizer(loss, lr=5e-4)
    assert len(new.param_groups) == 2
    order = [p for g in new.param_groups for p in g["params"]]
    assert [id(p) for p in order] != [id(p) for p in params]  # a parameter's index differs between the layouts
    new.load_state_dict(_regroup_optim_state(old.state_dict(), new, params))
    for p in params:
        for key in ("exp_avg", "exp_avg_sq", "step"):
            assert torch.equal(new.state[p][key], old.state[p][key]), key
    assert all(g["lr"] == 5e-4 for g in new.param_groups)
    # the current layout passes through unchanged
    same = new.state_dict()
    assert _regroup_optim_state(same, new, params) is same
