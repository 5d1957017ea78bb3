"""Behaviour of rpf_torchrl.envs.IntersectionEnv (dynamics, rewards, flags, specs, resets)."""

import copy

import pytest
import torch
from torchrl.envs.utils import check_env_specs

from rpf_torchrl.envs import FALLBACK_ACTION, N_ACTIONS, OBS_DIM, IntersectionConfig, IntersectionEnv

L, W, LANE = 4.5, 1.8, 3.5
R = (L + W) / 2


def ego_x(env):
    return -env._buffers["pos_BV"][:, 0]


def run(env, policy, n, td=None):
    """Step n decisions without auto-reset; return the list of 'next' tensordicts."""
    td = env.reset() if td is None else td
    outs = []
    for _ in range(n):
        td["action"] = policy(td)
        nxt = env.step(td)["next"]
        outs.append(nxt)
        td = nxt.clone()
    return outs


@pytest.mark.parametrize("batch_size", [[], [64]])
@pytest.mark.parametrize("backend", ["jit", "eager"])
def test_check_env_specs(batch_size, backend):
    env = IntersectionEnv(batch_size=batch_size, seed=0, backend=backend)
    check_env_specs(env, seed=0)
    td = env.reset()
    assert td["observation"].shape == (*batch_size, OBS_DIM)
    assert td["action_mask"].shape == (*batch_size, N_ACTIONS + 1)
    assert env.action_spec.n == N_ACTIONS + 1 and env.action_spec.mask is None
    # the fallback is always legal; random actions come from the tensordict's mask
    assert td["action_mask"][..., FALLBACK_ACTION].all()
    for _ in range(20):
        a = env.rand_action(td.clone())["action"]
        assert td["action_mask"].reshape(-1, N_ACTIONS + 1).gather(1, a.reshape(-1, 1)).all()


def test_backends_agree(random_legal, gen):
    e1 = IntersectionEnv(batch_size=[8], seed=3, backend="eager")
    e2 = IntersectionEnv(batch_size=[8], seed=3, backend="jit")
    t1, t2 = e1.reset(), e2.reset()
    for _ in range(30):
        a = random_legal(t1["action_mask"], gen)
        t1["action"], t2["action"] = a, a.clone()
        _, t1 = e1.step_and_maybe_reset(t1)
        _, t2 = e2.step_and_maybe_reset(t2)
        torch.testing.assert_close(t1["observation"], t2["observation"], atol=1e-5, rtol=1e-5)


def test_same_seed_same_rollout(random_legal):
    def rollout(seed):
        env = IntersectionEnv(batch_size=[16], seed=seed)
        g = torch.Generator().manual_seed(7)
        td = env.reset()
        obs, rew = [td["observation"]], []
        for _ in range(60):
            td["action"] = random_legal(td["action_mask"], g)
            out, td = env.step_and_maybe_reset(td)
            obs.append(td["observation"])
            rew.append(out["next", "reward"])
        return torch.stack(obs), torch.stack(rew)

    o1, r1 = rollout(5)
    o2, r2 = rollout(5)
    o3, _ = rollout(6)
    assert torch.equal(o1, o2) and torch.equal(r1, r2)
    assert not torch.equal(o1, o3)


@pytest.mark.parametrize("backend", ["jit", "eager"])
@pytest.mark.parametrize("rows, groups", [(4, 2), (2, 5), (1, 16)])
def test_a_row_group_steps_bitwise_alike_whatever_the_batch(backend, rows, groups):
    """A seed's rows inside a population's env batch (one generator per row group) follow exactly the
    trajectory they follow alone: no kernel may round differently with the batch size (torch.pow's
    vectorised and scalar kernels did, in the IDM: these cases diverged after 2, 14 and 63 decisions)."""

    def rollout(n_groups, actions):
        env = IntersectionEnv(dict(backend=backend), batch_size=[rows * n_groups], seed=list(range(n_groups)))
        g = torch.Generator().manual_seed(3)
        td, obs = env.reset(), []
        for t in range(80):
            action = torch.multinomial(td["action_mask"].float(), 1, generator=g).squeeze(-1)
            if t < len(actions):  # group 0 replays its actions alone; the others act at random
                action[:rows] = actions[t]
            else:
                actions.append(action[:rows].clone())
            td["action"] = action
            out, td = env.step_and_maybe_reset(td)
            obs.append(out["next", "observation"][:rows])
        return torch.stack(obs)

    actions = []
    alone = rollout(1, actions)
    assert torch.equal(rollout(groups, actions), alone)


def test_partial_reset_leaves_other_rows_untouched():
    env = IntersectionEnv(batch_size=[6], seed=0)
    td = env.reset()
    for _ in range(5):
        td["action"] = torch.ones(6, dtype=torch.int64)
        td = env.step(td)["next"].clone()
    before = {k: v.clone() for k, v in env.state_dict().items() if isinstance(v, torch.Tensor)}
    reset = torch.zeros(6, 1, dtype=torch.bool)
    reset[2] = True
    td.set("_reset", reset)
    out = env.reset(td)
    after = env.state_dict()
    for k, v in before.items():
        if v.dim() == 0 or v.shape[0] != 6:
            continue
        keep = torch.arange(6) != 2
        assert torch.equal(after[k][keep], v[keep]), k
    assert env.sim_steps_B[2] == 0 and (env.sim_steps_B[torch.arange(6) != 2] > 0).all()
    assert not torch.equal(after["pos_BV"][2], before["pos_BV"][2])
    assert torch.equal(out["observation"][0], td["observation"][0])


@pytest.mark.parametrize("seed", [0, [0, 1, 2]])  # one generator; one per seed group
def test_a_reset_of_no_row_returns_the_current_state_and_draws_nothing(seed):
    # what a trainer's resume relies on (and TorchRL's Collector.reset(tensordict=...)): nothing changes
    env = IntersectionEnv(batch_size=[6], seed=seed)
    td = env.reset()
    for _ in range(4):
        td["action"] = torch.ones(6, dtype=torch.int64)
        td = env.step(td)["next"].clone()
    before = copy.deepcopy(env.state_dict())
    td.set("_reset", torch.zeros(6, 1, dtype=torch.bool))
    out = env.reset(td)
    assert torch.equal(out["observation"], td["observation"])
    assert torch.equal(out["action_mask"], td["action_mask"])
    after = env.state_dict()
    for k, v in before.items():
        if isinstance(v, torch.Tensor):
            assert torch.equal(after[k], v), k
    def same(a, b):
        if isinstance(a, torch.Tensor):
            return torch.equal(torch.as_tensor(a), torch.as_tensor(b))
        if isinstance(a, dict):
            return a.keys() == b.keys() and all(same(a[k], b[k]) for k in a)
        if isinstance(a, (list, tuple)):
            return len(a) == len(b) and all(same(x, y) for x, y in zip(a, b))
        return a == b

    assert same(after["_extra_state"], before["_extra_state"])  # generators and phases included


def test_give_way_never_collides_nor_enters_the_crossing():
    env = IntersectionEnv(batch_size=[128], seed=11)
    for _ in range(2):
        td = env.reset()
        for _ in range(80):
            td["action"] = torch.ones(128, dtype=torch.int64)
            nxt = env.step(td)["next"]
            # the ego's front bumper never passes the start of the intersection
            assert (env._buffers["pos_BV"][:, 0:1] - env._buffers["sp_give_B1"] > 0).all()
            assert not nxt["collision"].any()
            td = nxt.clone()
        assert nxt["truncated"].all() and not nxt["terminated"].any() and not nxt["goal_reached"].any()
        assert (env.decision_index == 80).all() and (env.sim_steps_B == 500).all()


def test_fallback_stops_without_entering_and_limits():
    env = IntersectionEnv(batch_size=[64], seed=2, substep_schedule=[1])
    td = env.reset()
    acc_prev = env.acc_BV[:, 0].clone()
    jumps = []
    for k in range(500):
        td["action"] = torch.full((64,), 0 if k < 10 else FALLBACK_ACTION, dtype=torch.int64)
        nxt = env.step(td)["next"]
        a = env.acc_BV[:, 0]
        assert (a.abs() <= 10.0 + 1e-5).all()
        jumps.append((a - acc_prev).abs().max())
        acc_prev = a.clone()
        assert not nxt["collision"].any()
        td = nxt.clone()
    assert (env.pos_BV[:, 0:1] - env.sp_give_B1 > 0).all()
    # no jerk limit: the first fallback step changes the acceleration by more than j_max*dt
    assert max(jumps) > 5.0 * 0.04 + 1e-3


def test_jerk_and_acceleration_limits(random_legal, gen):
    env = IntersectionEnv(batch_size=[64], seed=4, substep_schedule=[1])
    td = env.reset()
    a_prev = env.acc_BV[:, 0].clone()
    for k in range(400):
        # change the tactical decision often, to provoke large IDM jumps
        td["action"] = random_legal(td["action_mask"], gen)
        out, td = env.step_and_maybe_reset(td)
        a = env.acc_BV[:, 0]
        fresh = env.sim_steps_B == 0
        assert (a.abs() <= 5.0 + 1e-5).all()
        # the jerk limit holds for the realised acceleration, except the jolt of coming to rest
        at_rest = env.vel_BV[:, 0] == 0
        assert (a[at_rest] == 0).all()
        da = (a - a_prev).abs()[~fresh & ~at_rest]
        assert (da <= 5.0 * 0.04 + 1e-5).all(), da.max()
        a_prev = a.clone()


def test_take_way_on_empty_road_reaches_goal():
    env = IntersectionEnv(batch_size=[16], seed=0, n_vehicles_min=0, n_vehicles_max=0)
    td = env.reset()
    assert not td["action_mask"][:, 2:6].any() and td["action_mask"][:, [0, 1, 6]].all()
    assert (td["observation"][:, 3:] == -1).all()
    done = torch.zeros(16, dtype=torch.bool)
    for _ in range(80):
        td["action"] = torch.zeros(16, dtype=torch.int64)
        nxt = env.step(td)["next"]
        newly = nxt["done"].squeeze(-1) & ~done
        assert (nxt["reward"][newly] > 0.9).all()
        done |= nxt["done"].squeeze(-1)
        td = nxt.clone()
    assert nxt["goal_reached"].all() and nxt["terminated"].all() and not nxt["truncated"].any()
    assert (ego_x(env) >= -env.goal_pos_B1[:, 0] - 1e-4).all()


def _one_vehicle_env(**kw):
    cfg = dict(n_vehicles_min=1, n_vehicles_max=1, scenarios=["single"], scenario_weights=[1.0], stop_probability=0.0)
    cfg.update(kw)
    env = IntersectionEnv(seed=0, **cfg)
    return env, env.reset()


@pytest.mark.parametrize(
    "dx, dy, hit",
    [
        (0.0, 0.0, True),
        (R - 0.2, R - 0.2, True),  # corners overlap
        (R + 0.2, 0.0, False),  # ego just short of the other's side
        (0.0, -(R + 0.2), False),  # other just past the ego (and driving away)
        (-(R + 0.2), 0.0, False),  # ego just past
    ],
)
def test_hand_built_overlap_is_a_collision(set_state, dx, dy, hit):
    env, td = _one_vehicle_env()
    # ego centre at dx before the crossing point (x=0), other centre dy before it; both standing
    set_state(env, pos=[dx, dy, 50, 50, 50], vel=[0, 0, 0, 0, 0], acc=[0, 0, 0, 0, 0])
    td["action"] = torch.tensor(1)  # give way keeps a standing ego standing (or it is already inside)
    nxt = env.step(td)["next"]
    assert bool(nxt["collision"]) is hit
    assert bool(nxt["terminated"]) is hit
    if hit:
        assert nxt["reward"].item() == -1.0
        assert not bool(nxt["goal_reached"])


def test_collision_when_ego_drives_into_a_crossing_car(set_state):
    env, td = _one_vehicle_env()
    # other stands in the crossing; ego takes way from 20 m
    set_state(env, pos=[20.0, 0.0, 50, 50, 50], vel=[10.0, 0.0, 0, 0, 0])
    hit = False
    for _ in range(20):
        td["action"] = torch.tensor(0)
        nxt = env.step(td)["next"]
        td = nxt.clone()
        if nxt["done"]:
            hit = bool(nxt["collision"])
            break
    # -1 plus the jerk penalty of the decision's steps before the collision
    assert hit and -1.01 < nxt["reward"].item() <= -1.0
    # the terminal state is the one of the colliding step: boxes overlap there
    assert abs(env.pos_BV[0, 0].item()) < R and abs(env.pos_BV[0, 1].item()) < R


def test_stopping_vehicle_stops_at_the_stop_line_and_goes_on():
    env, td = _one_vehicle_env(stop_probability=1.0, stop_duration=3.0, other_start_distance_min=30.0)
    assert env.stop_BN[0, 0]
    speeds, ps = [], []
    for _ in range(80):
        td["action"] = torch.tensor(1)
        td = env.step(td)["next"].clone()
        speeds.append(env.vel_BV[0, 1].item())
        ps.append(env.pos_BV[0, 1].item() - (LANE / 2 + L / 2))  # front bumper to the stop line
    speeds, ps = torch.tensor(speeds), torch.tensor(ps)
    stopped = speeds < 0.05
    assert stopped.any()
    # it stands between 0 and s0 + 0.5 m before the line, never beyond it while stopped
    assert ((ps[stopped] > 0) & (ps[stopped] < 2.5)).all()
    first_stop = int(stopped.nonzero()[0])
    assert (ps[:first_stop] > 0).all()
    # it waits ~3 s then drives on through the crossing
    n_stopped = int(stopped.sum())
    assert 10 <= n_stopped <= 16  # 3 s = 12 decisions, +- the decision granularity
    assert speeds[-1] > 1.0 and (ps[first_stop + n_stopped :] < 0).any()


def test_through_vehicle_does_not_stop_and_reenters():
    env, td = _one_vehicle_env(other_speed_min=12.0, other_speed_max=12.0)
    pcs = []
    for _ in range(80):
        td["action"] = torch.tensor(1)
        td = env.step(td)["next"].clone()
        pcs.append(env.pos_BV[0, 1].item())
    pcs = torch.tensor(pcs)
    assert (env.vel_BV[0, 1] > 11.0).all()
    jumps = (pcs[1:] - pcs[:-1]) > 50
    assert jumps.any(), "the vehicle never re-entered"
    i = int(jumps.nonzero()[0])
    assert pcs[i] < -35.0 and pcs[i + 1] > 55.0
    assert (pcs >= -40.0 - 3.5).all() and (pcs <= 60.0).all()
    assert env.active_BN[0, 0] and td["action_mask"][2]


def test_car_following_keeps_gaps():
    env = IntersectionEnv(batch_size=[64], seed=9, scenarios=["single"], scenario_weights=[1.0], n_vehicles_min=4)
    td = env.reset()
    ring = 100.0
    for _ in range(80):
        td["action"] = torch.ones(64, dtype=torch.int64)
        td = env.step(td)["next"].clone()
        p = env.pos_BV[:, 1:]
        d = torch.remainder(p.unsqueeze(2) - p.unsqueeze(1), ring)
        d = d + torch.eye(4) * 1e3
        assert (d.min(-1).values > L).all(), "two vehicles on one lane overlap"


def test_masked_and_out_of_range_actions_raise():
    env = IntersectionEnv(batch_size=[3], seed=0, n_vehicles_min=1, n_vehicles_max=1)
    td = env.reset()
    pos = env.pos_BV.clone()
    td["action"] = torch.tensor([0, 3, 1])  # follow car 2, but only car 1 exists
    with pytest.raises(ValueError, match=r"row \(1,\): action 3 \(follow car 2\) is masked"):
        env.step(td)
    for bad in (7, -1):
        td["action"] = torch.tensor([0, 1, bad])
        with pytest.raises(ValueError, match=rf"row \(2,\): action {bad} is out of range 0..6"):
            env.step(td)
    td["action"] = torch.tensor([0.0, 1.0, 2.0])
    with pytest.raises(ValueError, match="integer"):
        env.step(td)
    assert torch.equal(env.pos_BV, pos), "a rejected step must not change the state"
    td["action"] = torch.tensor([2, FALLBACK_ACTION, 0])  # follow car 1 and the fallback are legal
    env.step(td)


def test_stepping_a_done_row_is_harmless():
    env = IntersectionEnv(batch_size=[2], seed=0, n_vehicles_min=0, n_vehicles_max=0)
    td = env.reset()
    for _ in range(80):
        td["action"] = torch.tensor([0, 1])
        td = env.step(td)["next"].clone()
        if td["done"][0]:
            break
    assert td["goal_reached"][0] and not td["done"][1]
    pos0 = env.pos_BV[0].clone()
    td["action"] = torch.tensor([5, 1])  # even a masked action on the done row is ignored
    nxt = env.step(td)["next"]
    assert torch.equal(env.pos_BV[0], pos0) and nxt["reward"][0].item() == 0.0 and nxt["done"][0]


def test_jerk_penalty_of_timeout_episode_is_in_minus_one_zero():
    # bang-bang between take way and give way, far from the intersection, for the whole 20 s
    env = IntersectionEnv(
        batch_size=[8], seed=0, n_vehicles_min=0, n_vehicles_max=0,
        ego_start_distance_min=400.0, ego_start_distance_max=400.0,
    )
    td = env.reset()
    total = torch.zeros(8, 1)
    for k in range(80):
        td["action"] = torch.full((8,), k % 2, dtype=torch.int64)
        nxt = env.step(td)["next"]
        total += nxt["reward"]
        td = nxt.clone()
    assert nxt["truncated"].all() and not nxt["terminated"].any()
    assert (total <= 0).all() and (total >= -1).all()
    assert (total < -0.05).all(), "the bang-bang policy should be penalised"


def test_schedule_is_deterministic_25_steps_per_second():
    env = IntersectionEnv(n_vehicles_min=0, n_vehicles_max=0, ego_start_distance_min=300.0, ego_start_distance_max=300.0)
    td = env.reset()
    subs = []
    for _ in range(8):
        subs.append(env.n_substeps())
        td["action"] = torch.tensor(1)
        td = env.step(td)["next"].clone()
    assert subs == [6, 6, 6, 7, 6, 6, 6, 7]
    assert int(env.sim_steps_B) == 50


def test_ood_speed_changes_only_the_speeds():
    e1 = IntersectionEnv(batch_size=[32], seed=21)
    e2 = IntersectionEnv(batch_size=[32], seed=21, ood_speed=17.0)
    e1.reset(), e2.reset()
    for k in ("scenario_B", "n_vehicles_B", "xl_BN", "active_BN", "from_top_BN", "stop_BN", "sp_give_B1", "goal_pos_B1"):
        assert torch.equal(getattr(e1, k), getattr(e2, k)), k
    assert torch.equal(e1.pos_BV, e2.pos_BV)
    act = e2.active_BN
    assert (e2.desired_BN == 17.0).all() and (e2.vel_BV[:, 1:][act] == 17.0).all()
    assert not (e1.desired_BN == 17.0).any()
    assert ((e1.desired_BN >= 8.0) & (e1.desired_BN <= 12.0)).all()
    # and the next episodes too (same number of draws per reset)
    e1.reset(), e2.reset()
    assert torch.equal(e1.pos_BV, e2.pos_BV) and torch.equal(e1.stop_BN, e2.stop_BN)


def test_initial_distribution_matches_table_one():
    env = IntersectionEnv(batch_size=[2048], seed=0)
    env.reset()
    n = env.n_vehicles_B
    assert set(n.tolist()) == {1, 2, 3, 4}
    assert abs((n == 1).float().mean().item() - 0.25) < 0.05
    x_first = torch.where(env.scenario_B == 1, -LANE / 2, 0.0)
    d_ego = -ego_x(env) + x_first
    assert (d_ego >= 50).all() and (d_ego <= 60).all()
    assert (env.vel_BV[:, 0] == 10.0).all()
    act = env.active_BN
    p = env.pos_BV[:, 1:][act]
    assert (p >= 10 - 1e-4).all() and (p <= 55 + 1e-4).all()
    stop_rate = env.stop_BN[act].float().mean().item()
    assert abs(stop_rate - 0.25) < 0.03
    assert abs((env.scenario_B == 1).float().mean().item() - 0.5) < 0.05
    # goal 10 m past the last crossing point
    x_last = torch.where(env.scenario_B == 1, LANE / 2, 0.0)
    assert torch.allclose(-env.goal_pos_B1[:, 0], x_last + 10.0)


def test_state_dict_round_trip_resumes_identically(random_legal):
    env = IntersectionEnv(batch_size=[8], seed=3)
    g = torch.Generator().manual_seed(0)
    td = env.reset()
    for _ in range(15):
        td["action"] = random_legal(td["action_mask"], g)
        _, td = env.step_and_maybe_reset(td)
    sd = copy.deepcopy(env.state_dict())
    td_saved = td.clone()
    g_state = g.get_state()

    def cont(e, td):
        g.set_state(g_state)
        outs = []
        for _ in range(60):  # long enough to auto-reset some rows (uses the env generator)
            td["action"] = random_legal(td["action_mask"], g)
            out, td = e.step_and_maybe_reset(td)
            outs.append(torch.cat([out["next", "observation"], out["next", "reward"], td["observation"]], -1))
        return torch.stack(outs)

    ref = cont(env, td)
    other = IntersectionEnv(batch_size=[8], seed=99)
    other.reset()
    other.load_state_dict(sd)
    assert torch.equal(cont(other, td_saved.clone()), ref)
    assert "_extra_state" in sd and "pos_BV" in sd


def test_observation_layout_and_normalisation():
    env, td = _one_vehicle_env()
    obs = td["observation"]
    c = IntersectionConfig()
    pe, pc_o = env.pos_BV[0, 0].item(), env.pos_BV[0, 1].item()
    goal_x = -env.goal_pos_B1[0, 0].item()
    expected = [
        (goal_x + pe) / 80, 10.0 / 20, 0.0,
        (pe - LANE / 2 - L / 2) / 80, pe / 80, (pc_o - LANE / 2 - L / 2) / 80, pc_o / 80,
        env.vel_BV[0, 1].item() / 20, 0.0,
    ]
    torch.testing.assert_close(obs[:9], torch.tensor(expected), atol=1e-5, rtol=0)
    assert (obs[9:] == -1).all()
    assert c.obs_distance_scale == 80.0
