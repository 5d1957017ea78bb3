"""EnsembleDQNLoss.loss_and_grad: the analytic (TorchScript) gradients equal autograd's, in every mode of
the loss and the network, accumulate like backward(), and fall back to autograd where they do not apply."""

from __future__ import annotations

import copy
import importlib.util
from pathlib import Path

import pytest
import torch
from tensordict.nn import TensorDictModule
from torchrl.objectives import HardUpdate

from rpf_torchrl.modules import EnsembleQNetwork
from rpf_torchrl.objectives import EnsembleDQNLoss, make_loss_and_updater

# the batches and perturbations of the loss's own tests (tests are not a package: load by path)
_spec = importlib.util.spec_from_file_location("_loss_tests", Path(__file__).with_name("test_ensemble_dqn_loss.py"))
_loss_tests = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(_loss_tests)
batch, perturb_ = _loss_tests.batch, _loss_tests.perturb_

CASES = [
    # (K, net kwargs, loss kwargs)
    (10, dict(), dict()),  # the paper's RPF agent
    (1, dict(prior_scale=0.0), dict()),  # the DQN baseline
    (3, dict(prior_scale=2.0), dict(double_dqn=False)),
    (3, dict(), dict(double_dqn=False, delay_value=False)),
    (2, dict(dueling=False, slot_hidden=(8, 4, 5), ego_hidden=3, joint_hidden=7), dict()),
    (2, dict(slot_hidden=(5,)), dict(use_action_mask=False)),
]


def _pair(K, net_kwargs, loss_kwargs):
    torch.manual_seed(3)
    net = EnsembleQNetwork(num_members=K, **net_kwargs)
    perturb_(net, scale=0.2)
    net_ref = copy.deepcopy(net)
    analytic = EnsembleDQNLoss(net, **loss_kwargs)
    reference = EnsembleDQNLoss(net_ref, analytic_grad=False, **loss_kwargs)
    if loss_kwargs.get("delay_value", True):
        # a target that differs from the online network
        with torch.no_grad():
            for a, b in zip(analytic.target_value_network_params.values(True, True),
                            reference.target_value_network_params.values(True, True)):
                b.copy_(a.add_(0.1 * torch.randn_like(a)))
    return net, net_ref, analytic, reference


@pytest.mark.parametrize("K, net_kwargs, loss_kwargs", CASES)
def test_analytic_gradients_equal_autograd(K, net_kwargs, loss_kwargs):
    net, net_ref, analytic, reference = _pair(K, net_kwargs, loss_kwargs)
    assert analytic._fast_weights() is not None
    for seed in range(3):
        data = batch(K, 9 + seed, seed=seed)  # large rewards: both branches of the Huber loss
        for p in (*net.parameters(), *net_ref.parameters()):
            p.grad = None
        out = analytic.loss_and_grad(data)
        ref = reference(data)
        ref["loss"].backward()
        assert not out["loss"].requires_grad
        for key in ref.keys():
            torch.testing.assert_close(out[key], ref[key].detach(), rtol=1e-5, atol=1e-6)
        for (name, p), p_ref in zip(net.named_parameters(), net_ref.parameters()):
            assert p.grad is not None and p.grad.shape == p.shape, name
            torch.testing.assert_close(p.grad, p_ref.grad, rtol=1e-5, atol=1e-6, msg=name)
        assert any(p.grad.abs().sum() > 0 for p in net.parameters())


def test_eager_fallback_gives_the_same_gradients(monkeypatch):
    # where TorchScript cannot compile the function, it runs eagerly: the same numbers
    from rpf_torchrl.objectives import _analytic

    K = 3
    net, net_ref, analytic, reference = _pair(K, {}, {})
    data = batch(K, 8, seed=5)
    analytic.loss_and_grad(data)
    scripted = [p.grad.clone() for p in net.parameters()]
    for p in net.parameters():
        p.grad = None
    monkeypatch.setattr(_analytic, "_scripted", _analytic.loss_and_grads)
    analytic.loss_and_grad(data)
    for p, g in zip(net.parameters(), scripted):
        torch.testing.assert_close(p.grad, g, rtol=1e-6, atol=1e-7)


def test_training_with_analytic_gradients_follows_autograd():
    # 30 full updates (Adam, a target copy every 10) from the same start and the same batches
    K = 4
    runs = []
    for analytic in (True, False):
        torch.manual_seed(0)
        net = EnsembleQNetwork(num_members=K)
        loss, updater, optim = make_loss_and_updater(net, target_update_interval=10, analytic_grad=analytic)
        for step in range(30):
            optim.zero_grad(set_to_none=True)
            data = batch(K, 16, seed=100 + step)
            if analytic:
                loss.loss_and_grad(data)
            else:
                loss(data)["loss"].backward()
            optim.step()
            updater.step()
        runs.append(net)
    for a, b in zip(runs[0].state_dict().values(), runs[1].state_dict().values()):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)


def test_gradients_accumulate_like_backward_and_frozen_weights_get_none():
    net = EnsembleQNetwork(num_members=2)
    loss_fn = EnsembleDQNLoss(net)
    data = batch(2, 5)
    loss_fn.loss_and_grad(data)
    once = [p.grad.clone() for p in net.parameters()]
    loss_fn.loss_and_grad(data)
    for p, g in zip(net.parameters(), once):
        torch.testing.assert_close(p.grad, 2 * g)
    for p in net.parameters():
        p.grad = None
    net.f.head.bias.requires_grad_(False)
    loss_fn.loss_and_grad(data)
    assert net.f.head.bias.grad is None and net.f.head.weight.grad is not None


def test_falls_back_to_autograd_where_the_analytic_path_does_not_apply():
    K = 2
    data = batch(K, 6)
    torch.manual_seed(1)
    net = EnsembleQNetwork(num_members=K)
    expected_loss = EnsembleDQNLoss(copy.deepcopy(net), analytic_grad=False)
    expected_loss(data)["loss"].backward()
    expected = [p.grad for p in expected_loss.parameters()]

    def grads_of(loss_fn):
        for p in loss_fn.parameters():
            p.grad = None
        loss_fn.loss_and_grad(data)
        return [p.grad for p in loss_fn.parameters()]

    # a forward hook on the network: the loss must run the modules (autograd), and the hook sees them
    hooked = EnsembleDQNLoss(copy.deepcopy(net))
    calls = []
    hooked.value_network.module.net.f.head.register_forward_hook(lambda m, i, o: calls.append(1))
    # a member-aligned TensorDictModule that is not the standard network
    class Aligned(torch.nn.Module):
        def __init__(self, net):
            super().__init__()
            self.net = net

        def forward(self, obs):
            return self.net(obs, member_aligned=True)

    generic = EnsembleDQNLoss(TensorDictModule(Aligned(copy.deepcopy(net)), ["observation"], ["action_value"]))
    assert generic._fast_weights() is None
    # a value estimator the analytic path does not reproduce (reward standardisation)
    averaged = EnsembleDQNLoss(copy.deepcopy(net))
    averaged._value_estimator.average_rewards = True
    assert averaged._analytic_gamma(data) is None
    for loss_fn in (hooked, generic):
        for g, e in zip(grads_of(loss_fn), expected):
            torch.testing.assert_close(g, e)
    assert calls
    grads_of(averaged)  # runs (autograd), with the standardised rewards
    assert all(p.grad is not None for p in averaged.parameters())


def test_gamma_override_and_shape_errors():
    K = 2
    net = EnsembleQNetwork(num_members=K)
    a, b = EnsembleDQNLoss(net), EnsembleDQNLoss(copy.deepcopy(net), analytic_grad=False)
    a.make_value_estimator(gamma=0.5)
    b.make_value_estimator(gamma=0.5)
    data = batch(K, 4)
    torch.testing.assert_close(a.loss_and_grad(data)["target_mean"], b(data)["target_mean"])
    with pytest.raises(ValueError, match="member-aligned batch"):
        a.loss_and_grad(data[0])
    with pytest.raises(ValueError, match="K=2"):
        a.loss_and_grad(batch(3, 4))
    with pytest.raises(ValueError, match="analytic_grad must be a bool"):
        EnsembleDQNLoss(net, analytic_grad=1)


def test_hard_update_then_analytic_target_uses_new_target():
    # the analytic path reads the target weights in place: after a HardUpdate copy, it sees them
    K = 2
    net = EnsembleQNetwork(num_members=K)
    loss_fn = EnsembleDQNLoss(net)
    updater = HardUpdate(loss_fn, value_network_update_interval=0)
    perturb_(net, scale=0.5)
    data = batch(K, 8)
    before = loss_fn.loss_and_grad(data)["target_mean"]
    updater.step()  # copies the perturbed online weights into the target
    after = loss_fn.loss_and_grad(data)["target_mean"]
    assert not torch.equal(before, after)
    ref = EnsembleDQNLoss(copy.deepcopy(net), analytic_grad=False)
    HardUpdate(ref, value_network_update_interval=0).step()
    torch.testing.assert_close(after, ref(data)["target_mean"])
