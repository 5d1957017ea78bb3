"""EnsembleQNetwork: shapes, modes, frozen priors, member independence, dueling head, validation."""

import copy

import pytest
import torch
from tensordict import TensorDict

from rpf_torchrl.config import NetworkConfig
from rpf_torchrl.modules import EnsembleLinear, EnsembleQNetwork, make_ensemble_value_module

OBS = 27
A = 6


def _obs(*shape, seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.rand(*shape, OBS, generator=g) * 2 - 1


@pytest.fixture
def net():
    torch.manual_seed(0)
    return EnsembleQNetwork(num_members=4)


@pytest.mark.parametrize("batch", [(), (5,), (2, 3)])
def test_acting_mode_shapes(net, batch):
    assert net(_obs(*batch)).shape == (*batch, 4, A)


@pytest.mark.parametrize("batch", [(), (7,), (2, 3)])
def test_member_aligned_shapes(net, batch):
    assert net(_obs(4, *batch), member_aligned=True).shape == (4, *batch, A)


def test_member_aligned_requires_leading_K(net):
    with pytest.raises(ValueError, match="K=4"):
        net(_obs(3, 5), member_aligned=True)
    with pytest.raises(ValueError, match="K=4"):
        net(_obs(), member_aligned=True)
    with pytest.raises(ValueError, match="last dim 27"):
        net(torch.zeros(5, 26))


def test_mode_is_explicit_not_shape_guessed(net):
    # [K, M, 27] in acting mode is a batch of K*M states, every member on every state.
    x = _obs(4, 5)
    assert net(x).shape == (4, 5, 4, A)
    assert net(x, member_aligned=True).shape == (4, 5, A)


def test_member_aligned_row_k_equals_member_k_acting(net):
    x_KMO = _obs(4, 9)
    q_aligned = net(x_KMO, member_aligned=True)
    for k in range(4):
        torch.testing.assert_close(q_aligned[k], net(x_KMO[k])[:, k], rtol=0, atol=1e-6)
    # ... and not the output of another member (the check has power)
    assert not torch.allclose(q_aligned[0], net(x_KMO[0])[:, 1])


def test_members_differ_and_init_like_linear():
    torch.manual_seed(1)
    layer = EnsembleLinear(5, 80, 64)
    bound = 1 / 80**0.5
    assert layer.weight.shape == (5, 80, 64) and layer.bias.shape == (5, 1, 64)
    assert layer.weight.abs().max() <= bound and layer.bias.abs().max() <= bound
    assert layer.weight.abs().max() > 0.9 * bound  # uniform over the whole range
    assert not torch.equal(layer.weight[0], layer.weight[1])
    # matches per-member nn.Linear semantics: x @ W_k + b_k
    x = torch.randn(5, 3, 80)
    ref = torch.stack([x[k] @ layer.weight[k] + layer.bias[k] for k in range(5)])
    torch.testing.assert_close(layer(x), ref)


def test_xavier_normal_init_is_untruncated_glorot_with_dense_fans():
    torch.manual_seed(2)
    layer = EnsembleLinear(20, 80, 64, init="xavier_normal")
    assert torch.equal(layer.bias, torch.zeros_like(layer.bias))
    std = (2 / (80 + 64)) ** 0.5
    assert abs(layer.weight.std().item() - std) < 0.02 * std  # 102 400 normal draws
    assert layer.weight.abs().max() > 3 * std  # normal, untruncated, not uniform over ±1/√in
    # the first slot layer counts as a dense 6->32 here (not the authors' Conv1D fans)
    net = EnsembleQNetwork(num_members=50, init="xavier_normal")
    first = net.f.slot_layers[0].weight
    assert abs(first.std().item() - (2 / 38) ** 0.5) < 0.03 * (2 / 38) ** 0.5
    assert not torch.equal(EnsembleQNetwork(num_members=3, init="torch").f.head.bias, torch.zeros(3, 1, 7))


# Keras 2.3.1 as the authors' src/network_architecture.py builds the network: per layer (fan_in, fan_out)
# by Keras' _compute_fans, and the initializer the file sets (glorot_normal) or Keras' default
# (glorot_uniform, the output Dense layers). Conv1D(32, kernel 6, stride 6) over one channel: fan_in
# 1*6, fan_out 32*6; Conv1D(16, kernel 1) over 32 channels: 32, 16; Dense layers: in, out.
KERAS_LAYERS = {
    "slot_layers.0": ("normal", 6, 192),
    "slot_layers.1": ("normal", 32, 16),
    "ego_layer": ("normal", 3, 16),
    "joint_layer": ("normal", 16 + 4 * 16, 64),
    "head": ("uniform", 64, 7),
}


@pytest.mark.parametrize("part", ["f", "prior"])
def test_keras_init_matches_keras_2_3_1_per_layer(part):
    torch.manual_seed(3)
    net = EnsembleQNetwork(num_members=400, init="keras")  # ~10^4-10^6 draws per layer
    # the default is torch's, measured (issue 30: the authors' init fails the 1M calibration check)
    assert EnsembleQNetwork(num_members=2).init == "torch" and NetworkConfig().init == "torch"
    trunk = getattr(net, part)
    layers = dict(zip(trunk._layer_names(), trunk.layers()))
    assert set(layers) == set(KERAS_LAYERS)
    for name, (kind, fan_in, fan_out) in KERAS_LAYERS.items():
        w, b = layers[name].weight, layers[name].bias
        assert torch.equal(b, torch.zeros_like(b)), name  # zero biases
        if kind == "normal":
            # VarianceScaling(1, fan_avg, normal) in Keras 2.3.1: truncated_normal(0, stddev) with
            # stddev = sqrt(1 / fan_avg) / .87962566103423978, cut at ±2 stddev -> empirical std sqrt(2/(in+out))
            target = (2 / (fan_in + fan_out)) ** 0.5
            bound = 2 * target / 0.87962566103423978
        else:  # glorot_uniform: U(±sqrt(6/(in+out))), std limit/sqrt(3)
            bound = (6 / (fan_in + fan_out)) ** 0.5
            target = bound / 3**0.5
        assert abs(w.std().item() - target) < 0.02 * target, (name, w.std().item(), target)
        assert abs(w.mean().item()) < 0.02 * target, name
        assert w.abs().max().item() <= bound, name  # nothing beyond the truncation / the uniform limit
        assert w.abs().max().item() > 0.97 * bound, name  # ... and the draw reaches it
        if kind == "normal":  # a truncated normal, not a uniform of the same std: more mass near 0
            assert (w.abs() < 0.5 * target).float().mean().item() > 0.35, name
    # the first slot layer is the Conv1D's: 2.3x narrower than a dense 6->32's Glorot
    assert layers["slot_layers.0"].weight.std().item() < 0.5 * (2 / 38) ** 0.5


def test_keras_init_on_the_mlp_family_glorot_normal_hidden_uniform_head():
    torch.manual_seed(4)
    net = EnsembleQNetwork(num_members=300, obs_dim=4, n_actions=2, num_cells=[64, 64], dueling=False, init="keras")
    assert [l.init for l in net.f.layers()] == ["glorot_normal", "glorot_normal", "glorot_uniform"]
    head = net.prior.head.weight
    assert head.abs().max().item() <= (6 / 66) ** 0.5 and head.abs().max().item() > 0.97 * (6 / 66) ** 0.5


def test_layer_init_and_receptive_field_are_checked():
    with pytest.raises(ValueError, match="init must be one of"):
        EnsembleLinear(2, 6, 4, init="keras")  # a network-level name, not a layer's
    with pytest.raises(ValueError, match="receptive_field"):
        EnsembleLinear(2, 6, 4, init="glorot_normal", receptive_field=4)
    with pytest.raises(ValueError, match="init must be one of"):
        EnsembleQNetwork(num_members=2, init="glorot")


def test_prior_frozen_buffers_not_parameters_and_unchanged_by_training(net):
    prior_before = {n: b.clone() for n, b in net.prior.named_buffers()}
    f_before = {n: p.detach().clone() for n, p in net.f.named_parameters()}
    param_ids = {id(p) for p in net.parameters()}
    assert len(prior_before) == 10
    for b in net.prior.buffers():
        assert id(b) not in param_ids and not b.requires_grad
    assert all(n.startswith("f.") for n, _ in net.named_parameters())
    assert all(f"prior.{n}" in net.state_dict() for n in prior_before)  # checkpoints carry the prior

    opt = torch.optim.Adam(net.parameters(), lr=1e-2)
    for i in range(50):
        q_aligned = net(_obs(4, 8, seed=i), member_aligned=True)
        q_act = net(_obs(8, seed=100 + i))
        loss = (q_aligned - 1.0).pow(2).mean() + q_act.pow(2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    for n, b in net.prior.named_buffers():
        assert torch.equal(b, prior_before[n]), n
    assert all(not torch.equal(p, f_before[n]) for n, p in net.f.named_parameters())


def _member_grads(net, x_KMO, k):
    net.zero_grad()
    net(x_KMO, member_aligned=True).pow(2).sum().backward()
    return [p.grad[k].clone() for p in net.parameters()]


def test_member_gradient_depends_only_on_its_row(net):
    x = _obs(4, 6)
    grads_k = _member_grads(net, x, k=1)
    grads_j = _member_grads(net, x, k=2)
    x_perturbed = x.clone()
    x_perturbed[2] = _obs(6, seed=99)  # row j=2 changed
    for g, g_new in zip(grads_k, _member_grads(net, x_perturbed, k=1)):
        assert torch.equal(g, g_new)
    assert any(not torch.equal(g, g_new) for g, g_new in zip(grads_j, _member_grads(net, x_perturbed, k=2)))


def test_every_trainable_parameter_gets_a_gradient(net):
    net(_obs(4, 6), member_aligned=True).sum().backward()
    for n, p in net.named_parameters():
        assert p.grad is not None and p.grad.abs().sum() > 0, n


def test_acting_output_of_member_k_depends_only_on_member_k_weights(net):
    x = _obs(5)
    q_before = net(x)
    with torch.no_grad():
        for p in net.parameters():
            p[2].add_(0.5)
    q_after = net(x)
    for k in (0, 1, 3):
        assert torch.equal(q_before[:, k], q_after[:, k])
    assert not torch.allclose(q_before[:, 2], q_after[:, 2])


def test_prior_scale_zero_is_f_alone_and_prior_scales_linearly():
    torch.manual_seed(0)
    net1 = EnsembleQNetwork(num_members=3, prior_scale=1.0)
    net2 = copy.deepcopy(net1)
    net2.prior_scale = 2.0
    net0 = EnsembleQNetwork(num_members=3, prior_scale=0.0)
    assert net0.prior is None and len(list(net0.buffers())) == 0
    net0.load_state_dict({k: v for k, v in net1.state_dict().items() if k.startswith("f.")})
    x = _obs(4, 5)
    q0, q1, q2 = net0(x), net1(x), net2(x)
    torch.testing.assert_close(q0, net1.f(x.reshape(1, -1, OBS).expand(3, -1, -1)).transpose(0, 1).reshape(4, 5, 3, A))
    assert not torch.allclose(q0, q1)  # the prior contributes when beta > 0
    torch.testing.assert_close(q2 - q1, q1 - q0, rtol=0, atol=1e-5)  # Q = f + beta * p


def test_k1_beta0_is_a_plain_q_network():
    net = EnsembleQNetwork(num_members=1, prior_scale=0.0)
    assert net(_obs(3)).shape == (3, 1, A)
    assert sum(p.numel() for p in net.parameters()) == 6455  # 224 + 528 + 64 + 5184 + 455


def test_parameter_count_shared_slot_weights():
    # slot 6->32->16 (shared over 4 slots), ego 3->16, joint 80->64, dueling head 64->1+6
    per_member = (6 * 32 + 32) + (32 * 16 + 16) + (3 * 16 + 16) + (80 * 64 + 64) + (64 * 7 + 7)
    net = EnsembleQNetwork(num_members=10)
    assert sum(p.numel() for p in net.parameters()) == 10 * per_member
    assert sum(b.numel() for b in net.buffers()) == 10 * per_member


def test_slots_are_shared_and_order_preserved(net):
    x = _obs(8)
    swapped = x.clone()
    swapped[:, 3:9], swapped[:, 9:15] = x[:, 9:15], x[:, 3:9]
    # concatenation (not pooling): swapping two vehicle slots changes the Q-values
    assert not torch.allclose(net(x), net(swapped))
    # shared per-slot layers: a slot's embedding does not depend on its position
    s1 = net.f.slot_layers[0](x[:, 3:9].unsqueeze(0).expand(4, -1, -1))
    s2 = net.f.slot_layers[0](swapped[:, 9:15].unsqueeze(0).expand(4, -1, -1))
    assert torch.equal(s1, s2)


def test_dueling_mean_advantage_invariance(net):
    x = _obs(6)
    q = net(x)
    with torch.no_grad():
        net.f.head.bias[1, 0, 1:] += torch.arange(6.0)  # advantage columns of member 1: A + c_a
    q_adv = net(x)
    # Q = V + A - mean_a A: adding c_a to A shifts Q_a by c_a - mean(c)
    torch.testing.assert_close(q_adv[:, 1] - q[:, 1], (torch.arange(6.0) - 2.5).expand(6, -1))
    with torch.no_grad():
        net.f.head.bias[1, 0, 1:] += 3.0  # a constant advantage shift changes nothing
    torch.testing.assert_close(net(x), q_adv)
    with torch.no_grad():
        net.f.head.bias[1, 0, 0] += 3.0  # a V shift moves every action
    torch.testing.assert_close(net(x)[:, 1] - q_adv[:, 1], torch.full((6, 6), 3.0))


def test_dueling_mean_over_actions_equals_value():
    torch.manual_seed(0)
    net = EnsembleQNetwork(num_members=2, prior_scale=0.0)
    x = _obs(2, 4)
    captured = {}
    net.f.head.register_forward_hook(lambda m, i, o: captured.__setitem__("out", o))
    q = net(x, member_aligned=True)
    torch.testing.assert_close(q.mean(-1), captured["out"][..., 0])


def test_non_dueling_head():
    net = EnsembleQNetwork(num_members=2, dueling=False)
    assert net.f.head.out_features == A
    x = _obs(3)
    q = net(x)
    with torch.no_grad():
        net.f.head.bias[0, 0, 2] += 1.0
    delta = net(x)[:, 0] - q[:, 0]
    torch.testing.assert_close(delta, torch.nn.functional.one_hot(torch.tensor(2), A).float().expand(3, -1))


def test_prior_joint_hidden_sizes_the_prior_alone():
    # None (the default) is the one-architecture network, draw for draw; another width changes the prior's
    # joint layer and head only, f keeps the paper's, and the outputs keep their shapes
    torch.manual_seed(3)
    a = EnsembleQNetwork(num_members=3)
    torch.manual_seed(3)
    b = EnsembleQNetwork(num_members=3, prior_joint_hidden=None)
    assert all(torch.equal(x, y) for x, y in zip(a.state_dict().values(), b.state_dict().values()))
    wide = EnsembleQNetwork(num_members=3, joint_hidden=128, prior_joint_hidden=64)
    assert wide.f.joint_layer.weight.shape == (3, 80, 128) and wide.f.head.weight.shape == (3, 128, A + 1)
    assert wide.prior.joint_layer.weight.shape == (3, 80, 64) and wide.prior.head.weight.shape == (3, 64, A + 1)
    assert wide.prior.slot_layers[0].weight.shape == wide.f.slot_layers[0].weight.shape
    x = _obs(5)
    assert wide(x).shape == (5, 3, A) and wide.prior_values(x).shape == (5, 3, A)
    q_KMA = wide(_obs(3, 4), member_aligned=True)
    assert q_KMA.shape == (3, 4, A)
    q_KMA.sum().backward()
    assert all(p.grad is not None for p in wide.parameters())
    # copies, members and populations keep the prior's width
    pop = EnsembleQNetwork.stack([copy.deepcopy(wide), wide])
    assert pop.prior.joint_layer.weight.shape == (6, 80, 64) and torch.equal(pop(torch.cat([x, x]))[5:], wide(x))
    alone = pop.agent(1)
    assert alone.prior.joint_layer.weight.shape == (3, 80, 64) and torch.equal(alone(x), wide(x))
    with pytest.raises(ValueError, match="one architecture"):
        EnsembleQNetwork.stack([wide, EnsembleQNetwork(num_members=3, joint_hidden=128)])


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(num_members=0), "num_members.*0"),
        (dict(num_members=2.5), "num_members.*2.5"),
        (dict(prior_scale=-0.5), "prior_scale.*-0.5"),
        (dict(prior_scale=float("nan")), "prior_scale.*nan"),
        (dict(n_actions=0), "n_actions.*0"),
        (dict(slot_hidden=(32, 0)), r"slot_hidden\[1\].*0"),
        (dict(slot_hidden=()), "slot_hidden"),
        (dict(ego_hidden=-1), "ego_hidden.*-1"),
        (dict(joint_hidden=0), "joint_hidden.*0"),
        (dict(prior_joint_hidden=0), "prior_joint_hidden.*0"),
        (dict(prior_joint_hidden=8, obs_dim=4, num_cells=[8]), "prior_joint_hidden.*plain MLP"),
        (dict(slot_dim=0), "slot_dim.*0"),
    ],
)
def test_constructor_validation(kwargs, match):
    with pytest.raises(ValueError, match=match):
        EnsembleQNetwork(**kwargs)


def test_value_modules_share_parameters_and_keys(net):
    act = make_ensemble_value_module(net, member_aligned=False)
    train = make_ensemble_value_module(net, member_aligned=True, observation_key="obs", action_value_key="q")
    assert act.in_keys == ["observation"] and act.out_keys == ["action_value"]
    assert train.in_keys == ["obs"] and train.out_keys == ["q"]
    assert [id(p) for p in act.parameters()] == [id(p) for p in train.parameters()] == [id(p) for p in net.parameters()]
    x = _obs(4, 3)
    out_act = act(TensorDict(observation=x[1], batch_size=[3]))
    out_train = train(TensorDict(obs=x, batch_size=[4, 3]))
    assert out_act["action_value"].shape == (3, 4, A) and out_train["q"].shape == (4, 3, A)
    torch.testing.assert_close(out_train["q"][1], out_act["action_value"][:, 1], rtol=0, atol=1e-6)
    with torch.no_grad():
        next(net.parameters()).add_(1.0)  # a change to net is seen by both
    assert not torch.allclose(act(TensorDict(observation=x[1], batch_size=[3]))["action_value"], out_act["action_value"])


def test_deepcopy_target_keeps_identical_prior(net):
    target = copy.deepcopy(net)
    for (n, b), (_, bt) in zip(net.named_buffers(), target.named_buffers()):
        assert torch.equal(b, bt), n
    torch.testing.assert_close(target(_obs(3)), net(_obs(3)))


def test_plain_mlp_architecture_for_any_observation_and_action_count():
    # a generic ensemble MLP (e.g. CartPole: 4 observations, 2 actions); the prior has the same architecture
    from tensordict import TensorDict

    from rpf_torchrl.objectives import EnsembleDQNLoss

    torch.manual_seed(0)
    net = EnsembleQNetwork(num_members=3, n_actions=2, obs_dim=4, num_cells=[16, 16], dueling=False)
    assert net(torch.zeros(5, 4)).shape == (5, 3, 2)
    assert net(torch.zeros(3, 7, 4), member_aligned=True).shape == (3, 7, 2)
    assert [tuple(l.weight.shape) for l in net.prior.layers()] == [(3, 4, 16), (3, 16, 16), (3, 16, 2)]
    assert sum(p.numel() for p in net.parameters()) == sum(b.numel() for b in net.prior.buffers())
    with pytest.raises(ValueError, match="obs_dim"):
        EnsembleQNetwork(num_members=2, num_cells=[8])
    with pytest.raises(ValueError, match="num_cells"):
        EnsembleQNetwork(num_members=2, obs_dim=54)
    # the loss (no action masks here) trains it, and a population of MLPs is per agent what each is alone
    K, M = 3, 8
    data = TensorDict({
        "observation": torch.randn(K, M, 4), "action": torch.randint(2, (K, M)),
        ("next", "observation"): torch.randn(K, M, 4), ("next", "reward"): torch.ones(K, M, 1),
        ("next", "done"): torch.zeros(K, M, 1, dtype=torch.bool),
        ("next", "terminated"): torch.zeros(K, M, 1, dtype=torch.bool)}, [K, M])
    out = EnsembleDQNLoss(net, use_action_mask=False)(data)
    out["loss"].backward()
    assert all(p.grad is not None and torch.isfinite(p.grad).all() for p in net.parameters())
    other = EnsembleQNetwork(num_members=3, n_actions=2, obs_dim=4, num_cells=[16, 16], dueling=False)
    pop = EnsembleQNetwork.stack([net, other])
    x = torch.randn(6, 4)
    assert torch.equal(pop(torch.cat([x, x]))[6:], other(x)) and pop.agent(1).obs_dim == 4


@pytest.mark.parametrize("arch", [dict(num_members=10), dict(num_members=1, prior_scale=0.0),
                                  dict(num_members=3, n_actions=5, obs_dim=5, num_cells=[7, 3])])
@pytest.mark.parametrize("rows", [1, 2, 3, 32])
def test_each_agent_of_a_population_is_bitwise_the_agent_alone(arch, rows, one_thread):
    # every output and weight gradient of agent s in a population equals the agent's alone, bit for bit,
    # for any rows per agent: one state per agent (acting, `rows=1`) put agent s's members off the 16-byte
    # boundaries of their outputs alone, and baddbmm's last bit depends on that on an AVX2 CPU here.
    # At one torch thread, as training runs (with two, a kernel may split a small batch's sums differently)
    torch.manual_seed(1)
    agents = [EnsembleQNetwork(**arch) for _ in range(3)]
    pop = EnsembleQNetwork.stack(agents)
    K, O, A_ = pop.num_members, pop.obs_dim, pop.n_actions
    g = torch.Generator().manual_seed(2)
    x = torch.randn(3 * rows, O, generator=g)
    obs_KMO = torch.randn(3 * K, rows, O, generator=g)
    up = torch.randn(3 * K, rows, A_, generator=g)  # an upstream gradient
    q = pop(x)
    q_KMA = pop(obs_KMO, member_aligned=True)
    grads = torch.autograd.grad(q_KMA, list(pop.f.parameters()), up)
    prior = pop.prior_values(x)
    for s, agent in enumerate(agents):
        # the agent alone gets its inputs in fresh tensors, as in a single run (a view at the population's
        # offset would not be what a single run sees)
        rs, ms = slice(s * rows, (s + 1) * rows), slice(s * K, (s + 1) * K)
        assert torch.equal(q[rs], agent(x[rs].clone()))
        alone = agent(obs_KMO[ms].clone(), member_aligned=True)
        assert torch.equal(q_KMA[ms], alone)
        for gp, ga in zip(grads, torch.autograd.grad(alone, list(agent.f.parameters()), up[ms].clone())):
            assert torch.equal(gp[ms], ga)
        if prior is not None:
            assert torch.equal(prior[rs], agent.prior_values(x[rs].clone()))
