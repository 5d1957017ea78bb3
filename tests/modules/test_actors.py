"""Thompson, confidence-gated and DQN ε-greedy actors: masking, gating vs. brute force, c_v guards."""

import math

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import ExplorationType, TransformedEnv, set_exploration_type
from torchrl.modules import EGreedyModule

from rpf_torchrl.envs import SampleEnsembleMember
from rpf_torchrl.modules import (
    FALLBACK_ACTION,
    ConfidenceGatedQValueModule,
    EnsembleQNetwork,
    ThompsonQValueModule,
    make_dqn_actor,
    make_gated_actor,
    make_thompson_actor,
)

A = 6
BATCHES = [(), (7,), (3, 4)]


def _random_mask(batch, gen, p=0.5, allow_empty=False):
    mask = torch.rand(*batch, A, generator=gen) < p
    if not allow_empty:
        # at least one available action per row
        first = torch.randint(0, A, batch, generator=gen)
        mask |= torch.nn.functional.one_hot(first, A).bool()
    return mask


def _adversarial_q(batch, K, mask, gen):
    """Q-values where every masked action beats every available one (masking must matter)."""
    q = torch.randn(*batch, K, A, generator=gen)
    return torch.where(mask.unsqueeze(-2), q, q.abs() + 100.0)


def _td(batch, **kw):
    return TensorDict(kw, batch_size=batch)


# ------------------------------------------------------------------ Thompson
@pytest.mark.parametrize("batch", BATCHES)
def test_thompson_matches_brute_force_and_respects_mask(batch):
    gen = torch.Generator().manual_seed(0)
    K = 5
    for _ in range(20):
        mask = _random_mask(batch, gen)
        q = _adversarial_q(batch, K, mask, gen)
        idx = torch.randint(0, K, batch, generator=gen)
        action = ThompsonQValueModule()(_td(batch, action_value=q, ensemble_index=idx, action_mask=mask))["action"]
        assert action.shape == batch and action.dtype == torch.int64
        q_flat, m_flat, i_flat = q.reshape(-1, K, A), mask.reshape(-1, A), idx.reshape(-1)
        for n, a in enumerate(action.reshape(-1).tolist()):
            avail = [b for b in range(A) if m_flat[n, b]]
            assert a in avail
            assert a == max(avail, key=lambda b: q_flat[n, i_flat[n], b].item())


def test_thompson_uses_member_nu():
    q = torch.zeros(3, A)
    q[0, 2] = q[1, 4] = q[2, 0] = 1.0  # member k prefers a different action
    mask = torch.ones(A, dtype=torch.bool)
    picks = [ThompsonQValueModule()(_td((), action_value=q, ensemble_index=torch.tensor(k), action_mask=mask))["action"].item()
             for k in range(3)]
    assert picks == [2, 4, 0]


def test_thompson_validates_index_and_remaps_keys():
    q = torch.zeros(2, 3, A)
    mask = torch.ones(2, A, dtype=torch.bool)
    with pytest.raises(ValueError, match="ensemble_index"):
        ThompsonQValueModule()(_td((2,), action_value=q, ensemble_index=torch.tensor([0, 3]), action_mask=mask))
    mod = ThompsonQValueModule().set_keys(action_value_key="q", ensemble_index_key="nu", action_key="act")
    assert set(mod.in_keys) == {"q", "nu", "action_mask"} and mod.out_keys == ["act"]
    out = mod(_td((2,), q=q, nu=torch.tensor([0, 2]), action_mask=mask))
    assert "act" in out.keys() and "action" not in out.keys()
    with pytest.raises(ValueError, match="unknown key"):
        mod.set_keys(foo="bar")


# ------------------------------------------------------------------ confidence gate
def _gate_reference(q_KA, mask_A, cv_safe, eps=1e-8, fallback=FALLBACK_ACTION):
    K = q_KA.shape[0]
    qs = q_KA.tolist()
    means, cvs = [], []
    for a in range(A):
        col = [qs[k][a] for k in range(K)]
        m = sum(col) / K
        s = math.sqrt(sum((x - m) ** 2 for x in col) / K)
        means.append(m)
        cvs.append(s / max(abs(m), eps))
    avail = [a for a in range(A) if mask_A[a]]
    ok = [a for a in avail if cvs[a] < cv_safe]
    recommended = max(avail, key=lambda a: means[a]) if avail else None
    if not ok:
        return fallback, True, cvs, recommended
    return max(ok, key=lambda a: means[a]), False, cvs, recommended


def _gate_inputs(batch, K, gen, dtype=torch.float64):
    mean = torch.rand(*batch, 1, A, generator=gen, dtype=dtype) * 4 - 2
    near_zero = torch.rand(*batch, 1, A, generator=gen) < 0.1
    mean = torch.where(near_zero, mean * 1e-9, mean)
    spread = torch.rand(*batch, 1, A, generator=gen, dtype=dtype) * 3.0 * mean.abs()
    return mean + spread * torch.randn(*batch, K, A, generator=gen, dtype=dtype)


@pytest.mark.parametrize("batch", BATCHES)
@pytest.mark.parametrize("cv_safe", [0.05, 0.2, 1.0])
def test_gate_matches_brute_force(batch, cv_safe):
    gen = torch.Generator().manual_seed(1)
    K = 10
    n_fallback = n_rows = 0
    for _ in range(30):
        q = _gate_inputs(batch, K, gen)
        mask = _random_mask(batch, gen, allow_empty=True)
        out = ConfidenceGatedQValueModule(cv_safe=cv_safe)(_td(batch, action_value=q, action_mask=mask))
        assert out["action"].shape == batch and out["fallback_used"].shape == batch
        assert out["cv"].shape == (*batch, A) and out["action_cv"].shape == batch
        assert torch.isfinite(out["cv"]).all()
        q_f, m_f = q.reshape(-1, K, A), mask.reshape(-1, A)
        for n in range(q_f.shape[0]):
            a_ref, fb_ref, cv_ref, rec = _gate_reference(q_f[n], m_f[n].tolist(), cv_safe)
            assert out["action"].reshape(-1)[n].item() == a_ref
            assert out["fallback_used"].reshape(-1)[n].item() == fb_ref
            torch.testing.assert_close(out["cv"].reshape(-1, A)[n], torch.tensor(cv_ref, dtype=q.dtype), rtol=1e-9, atol=0)
            if rec is not None:
                assert out["action_cv"].reshape(-1)[n].item() == pytest.approx(cv_ref[rec], rel=1e-9)
            n_fallback += fb_ref
            n_rows += 1
    assert 0 < n_fallback < n_rows  # both branches exercised


def test_gate_never_picks_masked_or_uncertain_action():
    gen = torch.Generator().manual_seed(2)
    q = _adversarial_q((500,), 10, mask := _random_mask((500,), gen), gen)
    out = ConfidenceGatedQValueModule(cv_safe=float("inf"))(_td((500,), action_value=q, action_mask=mask))
    assert mask.gather(-1, out["action"].unsqueeze(-1)).all()
    # a certain action with low mean beats an uncertain one with high mean
    q = torch.stack([torch.tensor([10.0, 30.0]), torch.tensor([1.0, 1.0])], dim=-1)  # [members, actions]
    q = torch.cat([q, torch.zeros(2, A - 2)], dim=-1)
    mask = torch.tensor([True, True, False, False, False, False])
    out = ConfidenceGatedQValueModule(cv_safe=0.2)(_td((), action_value=q, action_mask=mask))
    assert out["action"].item() == 1 and not out["fallback_used"]
    assert out["action_cv"].item() == pytest.approx(0.5)  # c_v of the mean-greedy action 0


def test_gate_near_zero_mean_is_finite_and_uncertain():
    q = torch.zeros(4, A)
    q[:, 0] = torch.tensor([1.0, -1.0, 1.0, -1.0])  # mean exactly 0, std 1
    q[:, 1] = torch.tensor([1e-30, -1e-30, 1e-30, -1e-30])  # tiny mean and std
    q[:, 2] = 0.0  # all zero: std 0 -> cv 0
    q[:, 3] = torch.tensor([3e38, -3e38, 3e38, -3e38])  # would overflow without the clamp
    mask = torch.tensor([True, False, False, True, False, False])
    out = ConfidenceGatedQValueModule(cv_safe=0.2)(_td((), action_value=q, action_mask=mask))
    cv = out["cv"]
    assert torch.isfinite(cv).all() and not torch.isnan(cv).any()
    assert cv[0] > 1e7 and cv[2] == 0 and cv[3] == torch.finfo(torch.float32).max
    assert out["fallback_used"] and out["action"].item() == FALLBACK_ACTION
    mask[2] = True  # the certain all-zero action now qualifies
    out = ConfidenceGatedQValueModule(cv_safe=0.2)(_td((), action_value=q, action_mask=mask))
    assert out["action"].item() == 2 and not out["fallback_used"]


def test_gate_threshold_is_strict():
    q = torch.zeros(2, A)
    q[:, 0] = torch.tensor([1.0, 3.0])  # mean 2, population std 1: c_v = 0.5 exactly
    mask = torch.nn.functional.one_hot(torch.tensor(0), A).bool()
    td = _td((), action_value=q, action_mask=mask)
    assert ConfidenceGatedQValueModule(cv_safe=0.5)(td.clone())["action"].item() == FALLBACK_ACTION
    assert ConfidenceGatedQValueModule(cv_safe=0.5000001)(td.clone())["action"].item() == 0


def test_gate_single_member_has_zero_cv():
    gen = torch.Generator().manual_seed(3)
    q = torch.randn(50, 1, A, generator=gen)
    mask = _random_mask((50,), gen)
    out = ConfidenceGatedQValueModule(cv_safe=1e-6)(_td((50,), action_value=q, action_mask=mask))
    assert (out["cv"] == 0).all() and not out["fallback_used"].any()
    expected = q.squeeze(1).masked_fill(~mask, -math.inf).argmax(-1)
    assert torch.equal(out["action"], expected)


@pytest.mark.parametrize("batch", BATCHES)
def test_gate_inf_is_masked_mean_argmax(batch):
    gen = torch.Generator().manual_seed(4)
    q = torch.randn(*batch, 10, A, generator=gen) * 5
    mask = _random_mask(batch, gen)
    out = ConfidenceGatedQValueModule(cv_safe=float("inf"))(_td(batch, action_value=q, action_mask=mask))
    expected = q.mean(-2).masked_fill(~mask, -math.inf).argmax(-1)
    assert torch.equal(out["action"], expected)
    assert not out["fallback_used"].any()


def test_gate_empty_mask_falls_back_and_validation():
    q = torch.zeros(2, 3, A)
    mask = torch.zeros(2, A, dtype=torch.bool)
    out = ConfidenceGatedQValueModule(cv_safe=float("inf"), fallback_action=9)(_td((2,), action_value=q, action_mask=mask))
    assert out["fallback_used"].all() and (out["action"] == 9).all()
    for bad in (0.0, -0.1, float("nan")):
        with pytest.raises(ValueError, match="cv_safe"):
            ConfidenceGatedQValueModule(cv_safe=bad)
    with pytest.raises(ValueError, match="eps"):
        ConfidenceGatedQValueModule(eps=0.0)
    with pytest.raises(ValueError, match="fallback_action"):
        ConfidenceGatedQValueModule(fallback_action=-1)


def test_gate_keys_remappable():
    mod = ConfidenceGatedQValueModule(cv_key=None, action_cv_key="acv").set_keys(action_mask_key="m", fallback_used_key="fb")
    assert set(mod.in_keys) == {"action_value", "m"} and set(mod.out_keys) == {"action", "fb", "acv"}
    out = mod(_td((2,), action_value=torch.rand(2, 3, A) + 1, m=torch.ones(2, A, dtype=torch.bool)))
    assert {"fb", "acv"} <= set(out.keys()) and "cv" not in out.keys()


# ------------------------------------------------------------------ actors on a network
@pytest.mark.parametrize("batch", BATCHES)
def test_thompson_and_gated_actors_on_network(batch):
    torch.manual_seed(0)
    gen = torch.Generator().manual_seed(5)
    net = EnsembleQNetwork(num_members=4)
    obs = torch.rand(*batch, 27, generator=gen) * 2 - 1
    mask = _random_mask(batch, gen)
    idx = torch.randint(0, 4, batch, generator=gen)
    td = make_thompson_actor(net)(_td(batch, observation=obs, ensemble_index=idx, action_mask=mask))
    q = net(obs)
    expected = q.gather(-2, idx[..., None, None].expand(*batch, 1, A)).squeeze(-2).masked_fill(~mask, -math.inf).argmax(-1)
    assert torch.equal(td["action"], expected) and td["action_value"].shape == (*batch, 4, A)
    td = make_gated_actor(net, cv_safe=float("inf"))(_td(batch, observation=obs, action_mask=mask))
    assert torch.equal(td["action"], q.mean(-2).masked_fill(~mask, -math.inf).argmax(-1))


def test_thompson_actor_rollout_in_env(mock_env_cls):
    torch.manual_seed(0)
    env = TransformedEnv(mock_env_cls((8,)), SampleEnsembleMember(num_members=3, seed=0))
    net = EnsembleQNetwork(num_members=3)
    td = env.rollout(12, make_thompson_actor(net), break_when_any_done=False)
    assert td["action_mask"].gather(-1, td["action"].unsqueeze(-1)).all()
    gated = env.rollout(12, make_gated_actor(net, cv_safe=1e-3), break_when_any_done=False)
    assert (gated["action"] == FALLBACK_ACTION).all() and gated["fallback_used"].all()  # env accepts a_safe


# ------------------------------------------------------------------ DQN ε-greedy
def _dqn_inputs(batch, seed):
    gen = torch.Generator().manual_seed(seed)
    mask = _random_mask(batch, gen)
    return _td(batch, observation=torch.rand(*batch, 27, generator=gen) * 2 - 1, action_mask=mask), mask


@pytest.mark.parametrize("batch", [(), (2000,), (40, 50)])
def test_dqn_eps1_random_actions_respect_mask(batch):
    torch.manual_seed(0)
    net = EnsembleQNetwork(num_members=1, prior_scale=0.0)
    actor = make_dqn_actor(net)
    assert isinstance(actor[-1], EGreedyModule) and actor[-1].eps.item() == 1.0
    td, mask = _dqn_inputs(batch, 6)
    greedy = make_gated_actor(net, cv_safe=float("inf"))(td.clone())["action"]
    actions = torch.stack([actor(td.clone())["action"] for _ in range(5 if batch else 200)])
    assert mask.expand(actions.shape + (A,)).gather(-1, actions.unsqueeze(-1)).all()
    assert (actions != greedy).float().mean() > 0.2  # actually random


def test_dqn_eps1_uniform_over_available_actions():
    torch.manual_seed(0)
    actor = make_dqn_actor(EnsembleQNetwork(num_members=1, prior_scale=0.0))
    mask = torch.ones(6000, A, dtype=torch.bool)
    mask[3000:] = torch.tensor([True, False, True, False, False, True])
    td = _td((6000,), observation=torch.zeros(6000, 27), action_mask=mask)
    actions = actor(td)["action"]
    for rows, allowed in ((slice(0, 3000), range(A)), (slice(3000, None), (0, 2, 5))):
        counts = torch.bincount(actions[rows], minlength=A).double()
        assert counts[[a for a in range(A) if a not in allowed]].sum() == 0
        expected = 3000 / len(allowed)
        chi2 = ((counts[list(allowed)] - expected) ** 2 / expected).sum().item()
        assert chi2 < 25.0, counts  # chi-square with <= 5 dof, p < 2e-4


@pytest.mark.parametrize("batch", [(), (64,), (4, 8)])
def test_dqn_eps0_and_deterministic_are_greedy(batch):
    torch.manual_seed(0)
    net = EnsembleQNetwork(num_members=1, prior_scale=0.0)
    td, mask = _dqn_inputs(batch, 7)
    greedy = make_gated_actor(net, cv_safe=float("inf"))(td.clone())["action"]
    eps0 = make_dqn_actor(net, eps_init=0.0, eps_end=0.0)
    assert torch.equal(eps0(td.clone())["action"], greedy)
    eps1 = make_dqn_actor(net)
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        assert torch.equal(eps1(td.clone())["action"], greedy)


def test_dqn_annealing_and_reproducible():
    net = EnsembleQNetwork(num_members=1, prior_scale=0.0)
    actor = make_dqn_actor(net, annealing_num_steps=100)
    actor[-1].step(50)
    assert actor[-1].eps.item() == pytest.approx(0.525, abs=1e-5)
    actor[-1].step(100)
    assert actor[-1].eps.item() == pytest.approx(0.05)
    fresh = make_dqn_actor(net, annealing_num_steps=100)
    fresh.load_state_dict(actor.state_dict())  # checkpoint/resume restores epsilon
    assert fresh[-1].eps.item() == pytest.approx(0.05)
    actor = make_dqn_actor(net, eps_init=0.5, eps_end=0.5)
    td, _ = _dqn_inputs((500,), 8)
    torch.manual_seed(11)
    a1 = actor(td.clone())["action"]
    torch.manual_seed(11)
    a2 = actor(td.clone())["action"]
    assert torch.equal(a1, a2)


# ------------------------------------------------------------------ EnsembleActor is a TensorDictSequential
@pytest.mark.parametrize("factory", ["thompson", "gated", "dqn"])
def test_actor_direct_call_equals_tensordict_sequential(factory):
    from tensordict.nn import TensorDictSequential, set_skip_existing

    from rpf_torchrl.modules.actors import EnsembleActor

    torch.manual_seed(0)
    K = 1 if factory == "dqn" else 4
    net = EnsembleQNetwork(num_members=K, prior_scale=0.0 if factory == "dqn" else 1.0)
    actor = {"thompson": make_thompson_actor, "gated": make_gated_actor, "dqn": make_dqn_actor}[factory](net)
    assert isinstance(actor, EnsembleActor)
    if factory == "dqn":
        actor[-1].eps.fill_(0.0)  # greedy: deterministic, so both calls agree
    plain = TensorDictSequential(*actor.module)
    gen = torch.Generator().manual_seed(1)
    batch = (5,)
    inputs = _td(batch, observation=torch.rand(*batch, 27, generator=gen) * 2 - 1,
                 ensemble_index=torch.randint(0, K, batch, generator=gen), action_mask=_random_mask(batch, gen))
    expected = plain(inputs.clone())
    td = inputs.clone()
    out = actor(td)
    assert out is td  # in place, as TensorDictSequential
    assert set(out.keys(True, True)) == set(expected.keys(True, True))
    assert (out == expected).all()
    # keyword call, tensordict_out, set_skip_existing: TensorDictSequential's own path, same values
    assert torch.equal(actor(inputs.clone(), tensordict_out=inputs.empty())["action"], expected["action"])
    with set_skip_existing(True):
        done = expected.clone()
        done["action"] = torch.full_like(done["action"], 5)
        assert (actor(done)["action"] == 5).all()  # outputs present: skipped, as TensorDictSequential
    # a hook on the value module is honoured
    calls = []
    handle = actor[0].register_forward_hook(lambda *a: calls.append(1))
    actor(inputs.clone())
    assert calls
    handle.remove()


def test_actors_read_the_learned_columns_of_a_wider_env_mask():
    """The env's mask is [*B, 7] with the fallback (column 6) always True: actors use columns 0..5;
    the DQN's random actions are among the 6 learned actions, never the fallback."""
    torch.manual_seed(0)
    net = EnsembleQNetwork(num_members=1, prior_scale=0.0)
    mask7 = torch.zeros(500, 7, dtype=torch.bool)
    mask7[:, [1, 4, 6]] = True
    obs = torch.rand(500, 27) * 2 - 1
    actor = make_dqn_actor(net, eps_init=1.0, eps_end=1.0)
    with set_exploration_type(ExplorationType.RANDOM):
        a = actor(TensorDict(observation=obs, action_mask=mask7, batch_size=[500]))["action"]
    assert set(a.tolist()) == {1, 4}
    gated = make_gated_actor(net, cv_safe=float("inf"))(TensorDict(observation=obs, action_mask=mask7, batch_size=[500]))
    assert set(gated["action"].tolist()) <= {1, 4}
    idx = torch.zeros(500, dtype=torch.int64)
    th = make_thompson_actor(net)(TensorDict(observation=obs, action_mask=mask7, ensemble_index=idx, batch_size=[500]))
    assert set(th["action"].tolist()) <= {1, 4}


def test_a_missing_mask_is_a_clear_error_and_no_mask_key_means_every_action():
    from tensordict import TensorDict

    from rpf_torchrl.modules import EnsembleQNetwork, make_thompson_actor

    net = EnsembleQNetwork(num_members=2)
    td = TensorDict(observation=torch.zeros(3, 27), ensemble_index=torch.zeros(3, dtype=torch.long), batch_size=[3])
    with pytest.raises(KeyError, match="action_mask_key=None"):
        make_thompson_actor(net)(td.clone())
    out = make_thompson_actor(net, action_mask_key=None)(td.clone())
    assert out["action"].shape == (3,) and bool(((out["action"] >= 0) & (out["action"] < 6)).all())


def test_action_specs_one_hot_and_an_explicit_fallback():
    # a generic env (2 actions, one-hot like TorchRL's default GymEnv): actions written one-hot; the
    # fallback must be one of the env's actions
    from tensordict import TensorDict
    from torchrl.data import Categorical, OneHot

    from rpf_torchrl.modules import EnsembleQNetwork, make_gated_actor, make_thompson_actor

    net = EnsembleQNetwork(num_members=3, n_actions=2, obs_dim=4, num_cells=[8])
    td = TensorDict(observation=torch.randn(5, 4), ensemble_index=torch.zeros(5, dtype=torch.long), batch_size=[5])
    out = make_thompson_actor(net, action_mask_key=None, action_spec=OneHot(2))(td.clone())
    assert out["action"].shape == (5, 2) and bool((out["action"].sum(-1) == 1).all())
    plain = make_thompson_actor(net, action_mask_key=None, action_spec=Categorical(2))(td.clone())["action"]
    assert torch.equal(out["action"].long().argmax(-1), plain)
    with pytest.raises(ValueError, match="fallback_action=6 is not an action of the action spec"):
        make_gated_actor(net, action_mask_key=None, action_spec=Categorical(2))
    gated = make_gated_actor(net, cv_safe=1e-9, fallback_action=0, action_mask_key=None, action_spec=OneHot(2))
    out = gated(td.clone())
    assert bool(out["fallback_used"].all()) and bool((out["action"][:, 0] == 1).all())
    with pytest.raises(ValueError, match="network has n_actions=2 but action_spec has 1 actions"):
        make_thompson_actor(net, action_mask_key=None, action_spec=Categorical(1))  # refused when built
    with pytest.raises(ValueError, match="network has 2 actions but the action spec only 1"):
        ThompsonQValueModule(action_mask_key=None, action_spec=Categorical(1))(make_thompson_actor(
            net, action_mask_key=None, action_spec=Categorical(2))(td.clone()))  # a module alone: when called
    with pytest.raises(TypeError, match="Categorical or OneHot"):
        make_thompson_actor(net, action_spec="categorical")


def test_dqn_actor_on_a_generic_env_one_hot_and_categorical():
    from tensordict import TensorDict
    from torchrl.data import Categorical, OneHot
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    from rpf_torchrl.modules import EnsembleQNetwork, make_dqn_actor

    net = EnsembleQNetwork(num_members=1, prior_scale=0.0, n_actions=2, obs_dim=4, num_cells=[8])
    td = TensorDict(observation=torch.randn(400, 4), batch_size=[400])
    with pytest.raises(ValueError, match="fallback_action=6 is not an action of the action spec"):
        make_dqn_actor(net, action_mask_key=None, action_spec=Categorical(2))
    torch.manual_seed(0)
    for spec in (OneHot(2), Categorical(2)):
        actor = make_dqn_actor(net, action_mask_key=None, action_spec=spec, fallback_action=0, eps_init=1.0)
        with set_exploration_type(ExplorationType.RANDOM):  # eps = 1: every action random
            action = actor(td.clone())["action"]
        with set_exploration_type(ExplorationType.DETERMINISTIC):
            greedy = actor(td.clone())["action"]
        if isinstance(spec, OneHot):
            assert action.shape == (400, 2) and bool((action.sum(-1) == 1).all())
            assert greedy.shape == (400, 2) and bool((greedy.sum(-1) == 1).all())
            action = action.long().argmax(-1)
        # random actions cover both actions (not always action 0, as an integer action read one-hot would)
        assert set(action.tolist()) == {0, 1}
        assert (action == 1).float().mean().item() == pytest.approx(0.5, abs=0.1)


def test_actor_set_keys_updates_in_keys_and_refuses_unknown_names():
    from tensordict import TensorDict

    from rpf_torchrl.modules import EnsembleQNetwork, make_thompson_actor

    actor = make_thompson_actor(EnsembleQNetwork(num_members=2))
    assert actor.set_keys(action_mask_key="mask") is actor
    assert actor.in_keys == ["observation", "ensemble_index", "mask"] and actor.out_keys == ["action_value", "action"]
    td = TensorDict(observation=torch.zeros(3, 27), ensemble_index=torch.zeros(3, dtype=torch.long),
                    mask=torch.zeros(3, 7, dtype=torch.bool).index_fill_(1, torch.tensor([4]), True), batch_size=[3])
    assert actor(td)["action"].tolist() == [4, 4, 4]
    with pytest.raises(ValueError, match="unknown key name"):
        actor.set_keys(action_mask="mask")


# ------------------------------------------------------------------ issue 34: the pieces on any TorchRL env
def _cartpole(**kw):
    from torchrl.envs import GymEnv

    return GymEnv("CartPole-v1", **kw)


def _cartpole_net(K=5, n_actions=2):
    torch.manual_seed(0)
    return EnsembleQNetwork(num_members=K, obs_dim=4, n_actions=n_actions, num_cells=[16])


def test_issue34_2_an_actor_without_action_spec_never_drives_a_one_hot_env_with_indices():
    """The issue's repro: on GymEnv's one-hot CartPole, an actor without action_spec used to write
    integer indices, all read as action 0 (always left). It is refused when built, naming the argument."""
    env = TransformedEnv(_cartpole(), SampleEnsembleMember(num_members=5))
    with pytest.raises(ValueError, match=r"pass action_spec=env\.action_spec .*one-hot"):
        env.rollout(30, make_thompson_actor(_cartpole_net(), action_mask_key=None))
    for factory in (make_gated_actor, make_dqn_actor):
        with pytest.raises(ValueError, match=r"pass action_spec=env\.action_spec"):
            factory(_cartpole_net(K=1), action_mask_key=None, fallback_action=0)
    # with the env's spec: one-hot actions, the member's greedy action
    actor = make_thompson_actor(_cartpole_net(), action_mask_key=None, action_spec=env.action_spec)
    td = env.rollout(30, actor)
    assert td["action"].shape[-1] == 2 and bool((td["action"].sum(-1) == 1).all())
    greedy = td["action_value"].gather(-2, td["ensemble_index"][..., None, None].expand(-1, 1, 2)).squeeze(-2)
    assert torch.equal(td["action"].long().argmax(-1), greedy.argmax(-1))


def test_issue34_2_sample_ensemble_member_refuses_an_index_for_a_one_hot_env():
    """A hand-built actor (the modules alone, no spec) on a one-hot env: the transform sees the action
    before the env does and refuses it, instead of letting the env read it as action 0."""
    from rpf_torchrl.modules import make_ensemble_value_module
    from rpf_torchrl.modules.actors import EnsembleActor

    net = _cartpole_net()
    actor = EnsembleActor(make_ensemble_value_module(net, member_aligned=False), ThompsonQValueModule(action_mask_key=None))
    env = TransformedEnv(_cartpole(), SampleEnsembleMember(num_members=5))
    with pytest.raises(ValueError, match=r"'action' of shape \[\] .* OneHot\(n=2\) of shape \[2\]: build the actor "
                                         r"with action_spec=env\.action_spec"):
        env.rollout(5, actor)
    # the integer encoding env takes the same actor
    env = TransformedEnv(_cartpole(categorical_action_encoding=True), SampleEnsembleMember(num_members=5))
    r = env.rollout(5, actor)
    assert r["action"].dtype == torch.int64 and r["action"].shape == r.shape


def test_issue34_3_a_missing_ensemble_index_names_its_key_and_transform():
    from rpf_torchrl.envs import IntersectionEnv

    with pytest.raises(KeyError, match=r"no 'ensemble_index' in the input .*SampleEnsembleMember\(num_members=5\)"):
        IntersectionEnv(batch_size=[4]).rollout(3, make_thompson_actor(EnsembleQNetwork(num_members=5)))
    env = TransformedEnv(IntersectionEnv(batch_size=[4], seed=0), SampleEnsembleMember(num_members=5, seed=0))
    with pytest.raises(KeyError, match=r"no 'nu' in the input .*SampleEnsembleMember.*set_keys\(ensemble_index_key"):
        env.rollout(3, make_thompson_actor(EnsembleQNetwork(num_members=5), ensemble_index_key="nu"))
    with pytest.raises(ValueError, match="'ensemble_index' must be an integer tensor"):
        ThompsonQValueModule(action_mask_key=None)(_td((2,), action_value=torch.zeros(2, 3, 6),
                                                       ensemble_index=torch.tensor([0.0, 1.7])))


def test_issue34_3_a_member_count_mismatch_with_the_transform_is_refused():
    from rpf_torchrl.envs import IntersectionEnv

    # fewer members drawn than the network has: members 3, 4 would never act
    env = TransformedEnv(IntersectionEnv(batch_size=[4], seed=0), SampleEnsembleMember(num_members=3, seed=0))
    with pytest.raises(ValueError, match=r"SampleEnsembleMember\(num_members=3\) .* has 5 members .*set num_members=5"):
        env.rollout(3, make_thompson_actor(EnsembleQNetwork(num_members=5)))
    # more: an index the network does not have
    env = TransformedEnv(IntersectionEnv(batch_size=[64], seed=0), SampleEnsembleMember(num_members=9, seed=0))
    with pytest.raises(ValueError, match=r"must be in \[0, 4\] \(the network has K=5 members\)"):
        env.rollout(3, make_thompson_actor(EnsembleQNetwork(num_members=5)))
    # matching: fine
    env = TransformedEnv(IntersectionEnv(batch_size=[4], seed=0), SampleEnsembleMember(num_members=5, seed=0))
    assert env.rollout(3, make_thompson_actor(EnsembleQNetwork(num_members=5)), break_when_any_done=False).shape == (4, 3)


def test_issue34_4_fallback_and_action_count_are_checked_against_the_env_when_built():
    env = _cartpole()
    # the issue's repro: the default fallback 6 on CartPole, no spec: refused when built (it crashed when the gate fired)
    with pytest.raises(ValueError, match=r"pass action_spec=env\.action_spec"):
        make_gated_actor(_cartpole_net(), cv_safe=1e-9, action_mask_key=None)
    for factory in (make_gated_actor, make_dqn_actor):
        with pytest.raises(ValueError, match=r"fallback_action=6 is not an action of the action spec \(0\.\.1\): "
                                             r"pass .*fallback_action=<0\.\.1>"):
            factory(_cartpole_net(K=1), action_mask_key=None, action_spec=env.action_spec)
        with pytest.raises(ValueError, match=r"n_actions=3 but action_spec has 2 actions: build the EnsembleQNetwork "
                                             r"with n_actions=2"):
            factory(_cartpole_net(K=1, n_actions=3), action_mask_key=None, action_spec=env.action_spec, fallback_action=0)
    with pytest.raises(ValueError, match=r"n_actions=3 but action_spec has 2 actions"):
        make_thompson_actor(_cartpole_net(n_actions=3), action_mask_key=None, action_spec=env.action_spec)
    # the intersection's layout without a spec: a fallback it does not have
    with pytest.raises(ValueError, match=r"fallback_action=7 is not an action of the intersection \(0\.\.6\)"):
        make_gated_actor(EnsembleQNetwork(num_members=2), fallback_action=7)
    # set right, the gate fires and takes the env's own fallback
    gated = make_gated_actor(_cartpole_net(), cv_safe=1e-9, fallback_action=0, action_mask_key=None,
                             action_spec=env.action_spec)
    td = env.rollout(5, gated)
    assert bool(td["fallback_used"].all()) and bool((td["action"].long().argmax(-1) == 0).all())


def test_issue34_7_actor_misuse_gives_one_line_errors():
    from torchrl.data import Composite, OneHot

    net = EnsembleQNetwork(num_members=2)
    td = _td((3,), observation=torch.zeros(3, 27), ensemble_index=torch.zeros(3, dtype=torch.long),
             action_mask=torch.ones(3, 7, dtype=torch.bool))
    cases = [
        (lambda: make_thompson_actor(torch.nn.Linear(27, 6)), TypeError, "net must be an rpf_torchrl.modules.EnsembleQNetwork"),
        (lambda: make_gated_actor(net, action_spec="categorical"), TypeError, "action_spec must be a torchrl Categorical"),
        (lambda: make_gated_actor(net, action_spec=Composite(act=OneHot(7))), KeyError, "has no 'action' entry"),
        (lambda: ThompsonQValueModule()(_td((3,), ensemble_index=torch.zeros(3, dtype=torch.long))), KeyError,
         "no 'action_value' in the input"),
        (lambda: ConfidenceGatedQValueModule()(_td((3,), action_value=torch.zeros(3, 6))), ValueError,
         r"must be a float tensor \[\*B, K, A\]"),
        (lambda: ConfidenceGatedQValueModule()(_td((3,), action_value=torch.zeros(3, 2, 6),
                                                   action_mask=torch.ones(3, 4, dtype=torch.bool))), ValueError,
         r"'action_mask' has shape \[3, 4\], expected \[3, 6\]"),
        (lambda: ConfidenceGatedQValueModule()(_td((3,), action_value=torch.zeros(3, 2, 6),
                                                   action_mask=torch.full((3, 6), 3))), ValueError, "must be a bool mask"),
        (lambda: make_dqn_actor(EnsembleQNetwork(num_members=1), eps_init=2.0), ValueError, r"eps_init must be a float in \[0, 1\]"),
        (lambda: make_dqn_actor(EnsembleQNetwork(num_members=1), annealing_num_steps=0), ValueError,
         "annealing_num_steps must be an int >= 1"),
        (lambda: make_thompson_actor(net)(td.exclude("observation")), KeyError, "observation"),
    ]
    for call, err, match in cases:
        with pytest.raises(err, match=match) as info:
            call()
        assert "\n" not in str(info.value).strip("'\""), str(info.value)
    # a 0/1 integer mask is read as the bool it means
    out = ConfidenceGatedQValueModule()(_td((3,), action_value=torch.zeros(3, 2, 6), action_mask=torch.eye(3, 6, dtype=torch.int8)))
    assert out["action"].tolist() == [0, 1, 2]
