"""EnsembleDQNLoss: hand-computed Double-DQN Huber(δ=10) target, equivalence with TorchRL's DQNLoss at K=1,
member independence, frozen priors, target updates."""

from __future__ import annotations

import copy

import pytest
import torch
from tensordict import TensorDict
from torch import nn
from torchrl.modules import QValueActor
from torchrl.objectives import DQNLoss, HardUpdate

from rpf_torchrl.modules import EnsembleQNetwork
from rpf_torchrl.objectives import EnsembleDQNLoss, make_loss_and_updater, make_optimizer

GAMMA = 0.99


def batch(K: int, M: int, *, seed: int = 0, reward_scale: float = 30.0) -> TensorDict:
    g = torch.Generator().manual_seed(seed)
    next_mask = torch.rand(K, M, 6, generator=g) < 0.5
    next_mask[..., 0] = True  # at least one available action
    terminated = torch.rand(K, M, 1, generator=g) < 0.3
    truncated = ~terminated & (torch.rand(K, M, 1, generator=g) < 0.3)
    return TensorDict(
        {
            "observation": torch.rand(K, M, 27, generator=g) * 2 - 1,
            "action_mask": torch.ones(K, M, 6, dtype=torch.bool),
            "action": torch.randint(6, (K, M), generator=g),
            ("next", "observation"): torch.rand(K, M, 27, generator=g) * 2 - 1,
            ("next", "action_mask"): next_mask,
            # large rewards so that |y - Q| exceeds δ = 10 on some rows (linear branch of the Huber loss)
            ("next", "reward"): torch.randn(K, M, 1, generator=g) * reward_scale,
            ("next", "done"): terminated | truncated,
            ("next", "terminated"): terminated,
            ("next", "truncated"): truncated,
        },
        batch_size=[K, M],
    )


def perturb_(net: nn.Module, scale: float = 0.3, seed: int = 1) -> None:
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in net.parameters():
            p.add_(torch.randn(p.shape, generator=g) * scale)


def test_loss_equals_hand_computed_double_dqn_huber10():
    torch.manual_seed(0)
    K, M = 3, 16
    net = EnsembleQNetwork(num_members=K)
    loss_fn = EnsembleDQNLoss(net, gamma=GAMMA, delta=10.0)
    target_net = copy.deepcopy(net)  # the target is the net as it was when the loss was built
    perturb_(net)  # online now differs from target, so Double DQN's argmax matters
    data = batch(K, M)
    out = loss_fn(data)

    with torch.no_grad():
        q = net(data["observation"], member_aligned=True)
        q_sa = q.gather(-1, data["action"].unsqueeze(-1)).squeeze(-1)
        q_next_online = net(data["next", "observation"], member_aligned=True)
        q_next_online = q_next_online.masked_fill(~data["next", "action_mask"], -float("inf"))
        a_star = q_next_online.argmax(-1, keepdim=True)
        q_next_target = target_net(data["next", "observation"], member_aligned=True).gather(-1, a_star).squeeze(-1)
        not_term = (~data["next", "terminated"]).squeeze(-1).float()  # truncation does not cut bootstrapping
        y = data["next", "reward"].squeeze(-1) + GAMMA * not_term * q_next_target
        err = (y - q_sa).abs()
        huber = torch.where(err <= 10.0, 0.5 * err**2, 10.0 * (err - 0.5 * 10.0))
        per_member = huber.mean(1)
    assert (err > 10).any() and (err < 10).any()  # both Huber branches exercised
    # masking matters on this batch: the unmasked online argmax differs somewhere
    unmasked = net(data["next", "observation"], member_aligned=True).argmax(-1, keepdim=True)
    assert (unmasked != a_star).any()
    torch.testing.assert_close(out["loss_per_member"], per_member)
    torch.testing.assert_close(out["loss"], per_member.sum())
    torch.testing.assert_close(out["td_error"], err.mean())
    torch.testing.assert_close(out["q_mean"], q_sa.mean())
    torch.testing.assert_close(out["target_mean"], y.mean())
    assert out["loss"].requires_grad
    assert not any(out[k].requires_grad for k in ["loss_per_member", "td_error", "q_mean", "target_mean"])


def test_terminal_rows_are_not_bootstrapped_truncated_rows_are():
    K, M = 2, 8
    net = EnsembleQNetwork(num_members=K)
    data = batch(K, M, seed=3)
    loss_fn = EnsembleDQNLoss(net)
    base = loss_fn(data)["target_mean"]
    # Changing s' of terminal rows does not change the target; of truncated rows it does.
    for flag, should_change in [("terminated", False), ("truncated", True)]:
        rows = data["next", flag].squeeze(-1)
        assert rows.any()
        changed = data.clone()
        changed["next", "observation"][rows] = torch.rand(int(rows.sum()), 27) * 2 - 1
        new = loss_fn(changed)["target_mean"]
        assert (not torch.isclose(new, base)) == should_change, flag


def test_non_double_dqn_uses_masked_max_of_target():
    K, M = 2, 8
    net = EnsembleQNetwork(num_members=K)
    loss_fn = EnsembleDQNLoss(net, double_dqn=False)
    target_net = copy.deepcopy(net)
    perturb_(net)
    data = batch(K, M, seed=4)
    with torch.no_grad():
        qt = target_net(data["next", "observation"], member_aligned=True)
        qt = qt.masked_fill(~data["next", "action_mask"], -float("inf")).max(-1).values
        y = data["next", "reward"].squeeze(-1) + GAMMA * (~data["next", "terminated"]).squeeze(-1) * qt
    torch.testing.assert_close(loss_fn(data)["target_mean"], y.mean())


class _SingleMember(nn.Module):
    """K=1 EnsembleQNetwork as a plain [*B, 27] -> [*B, 6] Q-network for TorchRL's QValueActor."""

    def __init__(self, net: EnsembleQNetwork) -> None:
        super().__init__()
        self.net = net

    def forward(self, observation):
        return self.net(observation)[..., 0, :]


@pytest.mark.parametrize("double_dqn", [True, False])
def test_k1_matches_torchrl_dqnloss_with_delta_1(double_dqn):
    # TorchRL's DQNLoss (double_dqn=True): online QValueActor picks a* at s' — with action_mask_key
    # set, the argmax is over available actions, as ours — the target network evaluates it, TD(0)
    # with (1 - terminated); loss_function="smooth_l1" is F.smooth_l1_loss (beta=1) = Huber δ=1,
    # reduction "mean" over the batch = our per-member mean summed over K=1 members.
    # With double_dqn=False both use the masked max of the target network.
    torch.manual_seed(1)
    M = 32
    net = EnsembleQNetwork(num_members=1)
    ours = EnsembleDQNLoss(net, gamma=GAMMA, delta=1.0, double_dqn=double_dqn)
    actor = QValueActor(
        _SingleMember(net), in_keys=["observation"], action_space="categorical", action_mask_key="action_mask"
    )
    theirs = DQNLoss(actor, loss_function="smooth_l1", double_dqn=double_dqn, delay_value=True, action_space="categorical")
    theirs.make_value_estimator(gamma=GAMMA)
    perturb_(net, scale=0.2)  # both targets are the pre-perturbation copy
    data = batch(1, M, seed=5, reward_scale=3.0)

    out = ours(data.clone())
    ref = theirs(data[0].clone())
    torch.testing.assert_close(out["loss"], ref["loss"])
    g_ours = torch.autograd.grad(out["loss"], list(net.parameters()))
    ref = theirs(data[0].clone())
    g_ref = torch.autograd.grad(ref["loss"], list(net.parameters()))
    for a, b in zip(g_ours, g_ref):
        torch.testing.assert_close(a, b)


def test_member_gradient_depends_only_on_its_row():
    K, M, j = 4, 8, 2
    net = EnsembleQNetwork(num_members=K)
    loss_fn = EnsembleDQNLoss(net)
    perturb_(net, scale=0.1)
    data = batch(K, M, seed=6)
    g1 = torch.autograd.grad(loss_fn(data)["loss"], list(net.parameters()))
    changed = data.clone()
    changed["observation"][j] = torch.rand(M, 27) * 2 - 1
    changed["next", "observation"][j] = torch.rand(M, 27) * 2 - 1
    changed["next", "reward"][j] += 5.0
    changed["action"][j] = (changed["action"][j] + 1) % 6
    g2 = torch.autograd.grad(loss_fn(changed)["loss"], list(net.parameters()))
    for a, b in zip(g1, g2):
        assert a.shape[0] == K  # every trainable tensor is stacked over members
        others = [k for k in range(K) if k != j]
        torch.testing.assert_close(a[others], b[others], rtol=0, atol=0)
        assert not torch.equal(a[j], b[j])


def test_optimizer_has_no_priors_and_priors_never_change():
    K = 3
    net = EnsembleQNetwork(num_members=K)
    loss_fn, updater, optim = make_loss_and_updater(net, target_update_interval=2)
    prior_before = {k: v.clone() for k, v in net.prior.state_dict().items()}
    prior_ids = {id(b) for b in net.prior.buffers()}
    opt_ids = {id(p) for group in optim.param_groups for p in group["params"]}
    assert opt_ids == {id(p) for p in net.f.parameters()}
    assert not (opt_ids & prior_ids)
    assert optim.param_groups[0]["lr"] == 5e-4
    f_before = [p.clone() for p in net.f.parameters()]
    for step in range(5):
        out = loss_fn(batch(K, 8, seed=10 + step))
        optim.zero_grad()
        out["loss"].backward()
        optim.step()
        updater.step()
    for k, v in net.prior.state_dict().items():
        assert torch.equal(v, prior_before[k]), k
    assert any(not torch.equal(a, b) for a, b in zip(f_before, net.f.parameters()))
    # the target carries the (same, frozen) priors too
    target_priors = loss_fn.target_value_network_params["module", "net", "prior"]
    for key, value in target_priors.items(True, True):
        name = ".".join(key)
        assert torch.equal(value, prior_before[name]), name


def _target_equals_online(loss_fn) -> bool:
    online = loss_fn.value_network_params
    target = loss_fn.target_value_network_params
    return all(torch.equal(online.get(k), target.get(k)) for k in online.keys(True, True))


def test_hard_update_copies_online_to_target_every_interval():
    K, N = 2, 3
    net = EnsembleQNetwork(num_members=K)
    loss_fn, updater, optim = make_loss_and_updater(net, target_update_interval=N)
    assert _target_equals_online(loss_fn)
    target0 = loss_fn.target_value_network_params.clone()
    for update in range(1, 2 * N + 1):
        out = loss_fn(batch(K, 8, seed=update))
        optim.zero_grad()
        out["loss"].backward()
        optim.step()
        updater.step()
        if update % N == 0:
            assert _target_equals_online(loss_fn), update
        else:
            assert not _target_equals_online(loss_fn), update
        if update < N:
            assert (loss_fn.target_value_network_params == target0).all()


def test_torchrl_hardupdate_counter_semantics():
    # Documented TorchRL behaviour our factory compensates for: HardUpdate(interval=n) copies on the
    # (n+1)-th step() call, then every n+1 calls.
    net = EnsembleQNetwork(num_members=1)
    loss_fn = EnsembleDQNLoss(net)
    updater = HardUpdate(loss_fn, value_network_update_interval=2)
    perturb_(net)
    updater.step()
    updater.step()
    assert not _target_equals_online(loss_fn)
    updater.step()
    assert _target_equals_online(loss_fn)


def test_set_keys_remaps_inputs():
    K, M = 2, 8
    net = EnsembleQNetwork(num_members=K)
    loss_fn = EnsembleDQNLoss(net)
    data = batch(K, M, seed=7)
    expected = loss_fn(data)["loss"]
    renamed = data.clone()
    renamed.rename_key_("action", "act")
    renamed.rename_key_(("next", "reward"), ("next", "rew"))
    renamed.rename_key_(("next", "terminated"), ("next", "term"))
    renamed.rename_key_(("next", "action_mask"), ("next", "avail"))
    loss_fn.set_keys(action="act", reward="rew", terminated="term", action_mask="avail")
    assert ("next", "rew") in loss_fn.in_keys and "act" in loss_fn.in_keys
    torch.testing.assert_close(loss_fn(renamed)["loss"], expected)


def test_input_not_modified_and_shape_checks():
    K, M = 2, 4
    net = EnsembleQNetwork(num_members=K)
    loss_fn = EnsembleDQNLoss(net)
    data = batch(K, M)
    before = data.clone()
    loss_fn(data)
    assert set(data.keys(True, True)) == set(before.keys(True, True))
    assert (data == before).all()
    with pytest.raises(ValueError, match=r"member-aligned batch \[K, M\]"):
        loss_fn(data[0])
    with pytest.raises(ValueError, match="double_dqn=True requires delay_value=True"):
        EnsembleDQNLoss(net, delay_value=False)
    with pytest.raises(ValueError, match="delta"):
        EnsembleDQNLoss(net, delta=0.0)
    with pytest.raises(TypeError, match="EnsembleQNetwork"):
        EnsembleDQNLoss(nn.Linear(27, 6))


def test_accepts_a_member_aligned_tensordict_module_and_gamma_override():
    from rpf_torchrl.modules import make_ensemble_value_module

    K, M = 2, 4
    net = EnsembleQNetwork(num_members=K)
    a = EnsembleDQNLoss(make_ensemble_value_module(net, member_aligned=True), gamma=0.5)
    b = EnsembleDQNLoss(net)
    b.make_value_estimator(gamma=0.5)
    data = batch(K, M, seed=8)
    torch.testing.assert_close(a(data)["loss"], b(data)["loss"])
    assert b.gamma == 0.5


def test_make_optimizer_fuses_the_tensors_whose_agent_blocks_are_whole_vectors():
    net = EnsembleQNetwork(num_members=10, population_size=5)
    optim = make_optimizer(EnsembleDQNLoss(net), lr=1e-3)
    assert isinstance(optim, torch.optim.Adam) and all(g["lr"] == 1e-3 for g in optim.param_groups)
    fused, single = optim.param_groups
    assert fused["fused"] is True and single["fused"] is False and single["foreach"] is False
    names = {id(p): n for n, p in net.named_parameters()}
    # per agent (K=10): the ego layer's weight (480), the 16-wide biases (160) and the head's bias (70)
    # are not whole multiples of 64 elements
    assert sorted(names[id(p)] for p in single["params"]) == [
        "f.ego_layer.bias", "f.ego_layer.weight", "f.head.bias", "f.slot_layers.1.bias"]
    assert sum(p.numel() for p in fused["params"]) > 0.98 * sum(p.numel() for p in net.parameters())
    # the population size comes from the loss's network: a single agent groups the same tensors
    one = make_optimizer(EnsembleDQNLoss(EnsembleQNetwork(num_members=10)))
    assert [len(g["params"]) for g in one.param_groups] == [len(fused["params"]), len(single["params"])]


@pytest.mark.parametrize("K", [10, 1])
def test_adam_step_of_an_agent_inside_a_population_is_bitwise_its_step_alone(K):
    # S*K members in one tensor: every coordinate must get what it gets in a K-member tensor. The fused
    # kernel's vectorised body and scalar tail round differently, so make_optimizer fuses only the
    # tensors whose agent blocks are whole vectors: every shape of the paper's network, RPF and DQN
    S = 3
    g = torch.Generator().manual_seed(0)
    shapes = [tuple(p.shape[1:]) for p in EnsembleQNetwork(num_members=1).parameters()]
    assert (1, 7) in shapes and (6, 32) in shapes
    pop = [torch.nn.Parameter(0.1 * torch.randn(S * K, *sh, generator=g)) for sh in shapes]
    one = [torch.nn.Parameter(p.detach()[K : 2 * K].clone()) for p in pop]
    op = make_optimizer(torch.nn.ParameterList(pop), lr=5e-4, population_size=S)
    os_ = make_optimizer(torch.nn.ParameterList(one), lr=5e-4, population_size=1)
    assert any(gr["fused"] for gr in op.param_groups)
    for _ in range(300):
        for p, q in zip(pop, one):
            p.grad = 1e-3 * torch.randn(p.shape, generator=g)
            q.grad = p.grad[K : 2 * K].clone()
        op.step()
        os_.step()
    for p, q in zip(pop, one):
        assert torch.equal(p.detach()[K : 2 * K], q.detach())


def test_loss_state_dict_round_trip_into_a_fresh_loss():
    K = 2
    net = EnsembleQNetwork(num_members=K)
    loss_fn, updater, optim = make_loss_and_updater(net, target_update_interval=1000)
    for step in range(3):
        out = loss_fn(batch(K, 8, seed=step))
        optim.zero_grad()
        out["loss"].backward()
        optim.step()
        updater.step()
    fresh = EnsembleDQNLoss(EnsembleQNetwork(num_members=K))
    fresh.load_state_dict(loss_fn.state_dict())
    data = batch(K, 8, seed=99)
    torch.testing.assert_close(fresh(data)["loss"], loss_fn(data)["loss"])
    assert not _target_equals_online(fresh)  # the target copy was restored, not re-cloned


class _AlignedWrapper(nn.Module):
    """A member-aligned value module the loss does not recognise: forces its generic path."""

    def __init__(self, net: EnsembleQNetwork) -> None:
        super().__init__()
        self.net = net

    def forward(self, observation):
        return self.net(observation, member_aligned=True)


def _generic_loss(net: EnsembleQNetwork, **kwargs) -> EnsembleDQNLoss:
    from tensordict.nn import TensorDictModule

    module = TensorDictModule(_AlignedWrapper(net), in_keys=["observation"], out_keys=["action_value"])
    return EnsembleDQNLoss(module, **kwargs)


@pytest.mark.parametrize(
    "K, beta, kwargs",
    [
        (3, 1.0, {}),
        (1, 0.0, {}),
        (3, 2.0, dict(double_dqn=False)),
        (3, 1.0, dict(double_dqn=False, delay_value=False)),
        (2, 0.0, dict(double_dqn=False, delay_value=False)),
    ],
)
def test_direct_path_equals_generic_module_path(K, beta, kwargs):
    # The loss evaluates an EnsembleQNetwork straight from its parameter containers and computes the
    # frozen prior once for the online and target values; a generic value module runs the whole online
    # and target networks. Same losses and gradients, also after a target update.
    torch.manual_seed(2)
    net = EnsembleQNetwork(num_members=K, prior_scale=beta)
    net_g = copy.deepcopy(net)
    fast, generic = EnsembleDQNLoss(net, **kwargs), _generic_loss(net_g, **kwargs)
    assert fast._fast_weights() is not None and generic._fast_weights() is None
    updaters = []
    if kwargs.get("delay_value", True):
        updaters = [HardUpdate(fast, value_network_update_interval=1), HardUpdate(generic, value_network_update_interval=1)]
    for step in range(3):
        perturb_(net, scale=0.2, seed=step)
        perturb_(net_g, scale=0.2, seed=step)
        data = batch(K, 16, seed=20 + step)
        out_f, out_g = fast(data), generic(data)
        for key in out_g.keys():
            torch.testing.assert_close(out_f[key], out_g[key])
        g_f = torch.autograd.grad(out_f["loss"], list(net.parameters()))
        g_g = torch.autograd.grad(out_g["loss"], list(net_g.parameters()))
        for a, b in zip(g_f, g_g):
            torch.testing.assert_close(a, b)
        for u in updaters:
            u.step()


def test_direct_path_honours_hooks_and_device_moves():
    net = EnsembleQNetwork(num_members=2)
    loss_fn = EnsembleDQNLoss(net)
    assert loss_fn._fast_weights() is not None
    calls = []
    handle = net.f.head.register_forward_hook(lambda m, i, o: calls.append(o.shape))
    loss_fn(batch(2, 4))
    assert calls  # a hook on the network: the loss calls the modules
    handle.remove()
    assert loss_fn._fast_weights() is not None
    loss_fn.to(torch.float64)  # .to() erases the cached weight lists
    assert "_cache_fast_weights" not in loss_fn.__dict__
    out = loss_fn(batch(2, 4).apply(lambda t: t.double() if t.is_floating_point() else t))
    assert out["loss"].dtype == torch.float64


def test_env_mask_with_a_fallback_column_is_cut_to_the_learned_actions():
    """The env's action_mask is [*B, 7] (column 6 the fallback, always True); the loss reads its first 6."""
    torch.manual_seed(0)
    net = EnsembleQNetwork(num_members=3)
    perturb_(net, scale=0.2)
    narrow = batch(3, 16)
    wide = narrow.clone()
    ones = torch.ones(3, 16, 1, dtype=torch.bool)
    wide["action_mask"] = torch.cat([narrow["action_mask"], ones], -1)
    wide["next", "action_mask"] = torch.cat([narrow["next", "action_mask"], ones], -1)
    loss = EnsembleDQNLoss(net)
    for key in ("loss", "td_error", "target_mean"):
        assert torch.equal(loss(wide)[key].detach(), loss(narrow)[key].detach()), key


def test_masking_on_and_a_batch_without_a_mask_is_a_clear_error():
    net = EnsembleQNetwork(num_members=2)
    data = batch(2, 4).exclude(("next", "action_mask"))
    with pytest.raises(KeyError, match="use_action_mask=True"):
        EnsembleDQNLoss(net)(data)
    assert torch.isfinite(EnsembleDQNLoss(net, use_action_mask=False)(data)["loss"])


# ---------------------------------------------------------------- target_action="ensemble"
def _ensemble_target_by_hand(net, target_net, data, groups: int) -> torch.Tensor:
    """y with a* = argmax of the mean over a row's ensemble (``groups`` consecutive blocks of members) of
    every member's online Q at s', evaluated by the row's own target member."""
    SK, M = data.batch_size
    K = SK // groups
    with torch.no_grad():
        nxt = data["next", "observation"]
        agents = [net.agent(g) if groups > 1 else net for g in range(groups)]
        q_all = torch.stack([agents[g](nxt[g * K:(g + 1) * K].reshape(K * M, 27))
                             for g in range(groups)])  # [G, K M, K, A] (acting mode: every member)
        mean = q_all.mean(2).view(SK, M, 6)
        a_star = mean.masked_fill(~data["next", "action_mask"], -float("inf")).argmax(-1, keepdim=True)
        q_t = target_net(nxt, member_aligned=True).gather(-1, a_star).squeeze(-1)
        not_term = (~data["next", "terminated"]).squeeze(-1).float()
        return data["next", "reward"].squeeze(-1) + GAMMA * not_term * q_t


@pytest.mark.parametrize("population", [1, 2])
def test_ensemble_target_action_is_the_argmax_of_the_ensemble_mean(population):
    torch.manual_seed(3)
    K, M = 4, 12
    nets = [EnsembleQNetwork(num_members=K) for _ in range(population)]
    net = EnsembleQNetwork.stack(nets) if population > 1 else nets[0]
    loss_fn = EnsembleDQNLoss(net, target_action="ensemble", num_members=K)
    target_net = copy.deepcopy(net)
    perturb_(net.f)  # the online f differs from the target's; the priors stay shared and frozen
    data = batch(population * K, M, seed=5)
    out = loss_fn(data)
    y = _ensemble_target_by_hand(net, target_net, data, population)
    torch.testing.assert_close(out["target_mean"], y.mean())
    # with the stored mean prior (what the trainer gives it) the same target, without running the prior
    with torch.no_grad():
        p = torch.stack([(net.agent(g) if population > 1 else net).prior_values(
            data["next", "observation"][g * K:(g + 1) * K].reshape(-1, 27)) for g in range(population)])  # [G, K M, K, A]
        data.set(("next", "ensemble_prior_value"), p.mean(2).view(population * K, M, 6))
    torch.testing.assert_close(loss_fn(data)["target_mean"], y.mean())
    # and it is not the paper's target on this batch: some member's own best action differs
    member = EnsembleDQNLoss(net)
    member.target_value_network_params.update_(loss_fn.target_value_network_params)
    assert not torch.allclose(member(data)["target_mean"], out["target_mean"])


def test_ensemble_target_equals_member_target_for_one_member_and_generic_path():
    torch.manual_seed(4)
    net = EnsembleQNetwork(num_members=1, prior_scale=0.0)
    data = batch(1, 16, seed=7)
    ens, mem = EnsembleDQNLoss(net, target_action="ensemble"), EnsembleDQNLoss(net)
    perturb_(net)
    torch.testing.assert_close(ens(data)["loss"], mem(data)["loss"])
    # the generic (module) path computes the same ensemble target as the direct one, gradients too
    K = 3
    net = EnsembleQNetwork(num_members=K)
    net_g = copy.deepcopy(net)
    fast, generic = EnsembleDQNLoss(net, target_action="ensemble"), _generic_loss(net_g, target_action="ensemble")
    perturb_(net, seed=2)
    perturb_(net_g, seed=2)
    data = batch(K, 16, seed=8)
    out_f, out_g = fast(data), generic(data)
    for key in out_g.keys():
        torch.testing.assert_close(out_f[key], out_g[key])
    for a, b in zip(torch.autograd.grad(out_f["loss"], list(net.parameters())),
                    torch.autograd.grad(out_g["loss"], list(net_g.parameters()))):
        torch.testing.assert_close(a, b)


def test_target_action_arguments_are_checked():
    net = EnsembleQNetwork(num_members=3)
    with pytest.raises(ValueError, match="target_action must be one of"):
        EnsembleDQNLoss(net, target_action="mean")
    with pytest.raises(ValueError, match="needs double_dqn=True"):
        EnsembleDQNLoss(net, target_action="ensemble", double_dqn=False)
    with pytest.raises(ValueError, match="num_members must be None or an int >= 1"):
        EnsembleDQNLoss(net, target_action="ensemble", num_members=0)
    with pytest.raises(ValueError, match="not whole ensembles of 2"):
        EnsembleDQNLoss(net, target_action="ensemble", num_members=2)(batch(3, 4))
