"""Simulator fidelity, second pass (issue 10 items 1, 3, 4): standstill, follow car j, give way past the stop point."""

import pytest
import torch

from rpf_torchrl.envs import FALLBACK_ACTION, IntersectionEnv

TAKE, GIVE = 0, 1


def _empty_road(batch=8, seed=0, **kw):
    env = IntersectionEnv(batch_size=[batch], seed=seed, n_vehicles_min=0, n_vehicles_max=0, **kw)
    return env, env.reset()


def _step(env, td, action):
    td["action"] = torch.full(env.batch_size, action, dtype=torch.int64)
    return env.step(td)["next"].clone()


# ---------------------------------------------------------------- item 1: acceleration at standstill
@pytest.mark.parametrize("hold", [GIVE, FALLBACK_ACTION])
@pytest.mark.parametrize("start", [50.0, 22.0])
def test_held_at_rest_has_zero_acceleration_and_pays_no_jerk(hold, start):
    env, td = _empty_road(ego_start_distance_min=start, ego_start_distance_max=start + 2.0)
    rest_decisions = 0
    for _ in range(60):
        nxt = _step(env, td, hold)
        at_rest = env.vel_BV[:, 0] == 0
        if at_rest.all():
            rest_decisions += 1
            # the observation shows a_e = 0 at v = 0, never a held braking acceleration
            assert (nxt["observation"][:, 1] == 0).all() and (nxt["observation"][:, 2] == 0).all()
            assert (env.acc_BV[:, 0] == 0).all()
            if rest_decisions > 1:  # every decision spent standing is free of jerk penalty
                assert (nxt["reward"] == 0).all(), nxt["reward"].flatten()
        td = nxt
    assert rest_decisions >= 20


def test_take_way_from_standstill_moves_at_once():
    # a late, hard stop (ego 22-24 m before the crossing at 10 m/s): IDM still asks to brake at rest
    env, td = _empty_road(ego_start_distance_min=22.0, ego_start_distance_max=24.0)
    for _ in range(40):
        td = _step(env, td, GIVE)
    assert (env.vel_BV[:, 0] == 0).all()
    nxt = _step(env, td, TAKE)
    # 6 steps of the jerk limit from a = 0: v = Σ_k 0.2 k · 0.04 ≈ 0.17 m/s (not ~1 s of ramping at rest)
    assert (env.vel_BV[:, 0] > 0.1).all()
    assert (nxt["observation"][:, 2] > 0).all()
    # its jerk penalty is that of the ramp only: 6 steps of a full jerk-limit change
    pen = -nxt["reward"].flatten()
    coef = (0.04 / 20.0)
    assert torch.allclose(pen, torch.full_like(pen, 6 * coef), rtol=1e-4)


def test_other_vehicles_at_rest_have_zero_acceleration():
    env = IntersectionEnv(
        batch_size=[16], seed=3, n_vehicles_min=4, n_vehicles_max=4, stop_probability=1.0, stop_duration=30.0
    )
    td = env.reset()
    seen = 0
    for _ in range(40):
        td = _step(env, td, GIVE)
        rest = env.vel_BV[:, 1:] == 0
        seen += int(rest.sum())
        assert (env.acc_BV[:, 1:][rest] == 0).all()
        slots = td["observation"][:, 3:].reshape(16, 4, 6)
        assert (slots[..., 5][rest & env.active_BN] == 0).all()  # a_o of a standing vehicle
    assert seen > 0


# ---------------------------------------------------------------- item 3: follow car j (documented, as the paper's text)
def _follow_env(set_state, ego_pc, car_pc, v_e=10.0, v_o=10.0, a_e=0.0):
    env = IntersectionEnv(
        seed=0, n_vehicles_min=1, n_vehicles_max=1, scenarios=["single"], scenario_weights=[1.0],
        stop_probability=0.0, other_speed_min=v_o, other_speed_max=v_o, substep_schedule=[1],
    )
    td = env.reset()
    set_state(env, pos=[ego_pc, car_pc, 50, 50, 50], vel=[v_e, v_o, 0, 0, 0], acc=[a_e, 0, 0, 0, 0])
    return env, td


def _idm(v, s, dv, v0=15.0, a=2.0, b=3.0, s0=2.0, T=1.0):
    s_star = s0 + max(0.0, v * T + v * dv / (2 * (a * b) ** 0.5))
    return a * (1 - (v / v0) ** 4 - (s_star / s) ** 2)


@pytest.mark.parametrize("ahead, brakes_fully", [(1.0, True), (4.0, True), (40.0, False)])
def test_follow_car_j_ahead_is_a_leader_a_vehicle_length_ahead(set_state, ahead, brakes_fully):
    """Car j closer to its crossing than the ego by ``ahead``: the IDM gap is p^c_e - p^c_o - L, so just after
    car j draws level (ahead < L) the ego brakes as hard as follow car j allows (documented choice)."""
    expected = max(-5.0, min(5.0, _idm(10.0, max(ahead - 4.5, 1e-3), 0.0)))
    env, td = _follow_env(set_state, 40.0, 40.0 - ahead, a_e=expected)  # at its target: no jerk limit acts
    td["action"] = torch.tensor(2)
    env.step(td)
    a = float(env.acc_BV[0, 0])
    assert a == pytest.approx(expected, abs=1e-4)
    assert (a == -5.0) is brakes_fully


def test_follow_car_j_behind_uses_a_half_second_virtual_leader(set_state):
    """Car j farther from its crossing than the ego: virtual leader 0.5 s x v_e ahead at v_o (paper Sect. III-B)."""
    v_e, v_o = 8.0, 11.0
    expected = _idm(v_e, 0.5 * v_e, v_e - v_o)
    env, td = _follow_env(set_state, 30.0, 45.0, v_e=v_e, v_o=v_o, a_e=max(-5.0, expected))
    td["action"] = torch.tensor(2)
    env.step(td)
    assert float(env.acc_BV[0, 0]) == pytest.approx(max(-5.0, expected), abs=1e-4)


# ---------------------------------------------------------------- item 4: give way / fallback past the stop point
@pytest.mark.parametrize("action", [GIVE, FALLBACK_ACTION])
@pytest.mark.parametrize("rule", ["drive_on", "brake"])
def test_give_way_past_the_stop_point(set_state, action, rule):
    """Front already past the start of the intersection: 'drive_on' (default) goes through like take way,
    'brake' stops inside the intersection."""
    env = IntersectionEnv(seed=0, n_vehicles_min=0, n_vehicles_max=0, scenarios=["single"],
                          scenario_weights=[1.0], give_way_past_stop=rule)
    td = env.reset()
    sp = float(env.sp_give_B1[0, 0])
    set_state(env, pos=[sp - 0.5, 50, 50, 50, 50], vel=[6.0, 0, 0, 0, 0], acc=[0, 0, 0, 0, 0])
    for _ in range(20):
        td["action"] = torch.tensor(action)
        td = env.step(td)["next"].clone()
        if td["done"]:
            break
    if rule == "drive_on":
        assert bool(td["goal_reached"])
    else:
        assert not bool(td["done"]) and float(env.vel_BV[0, 0]) == 0.0
        assert float(env.pos_BV[0, 0]) < sp  # it stands inside the intersection


def test_give_way_past_stop_is_validated():
    with pytest.raises(ValueError, match="give_way_past_stop"):
        IntersectionEnv(give_way_past_stop="stop")


@pytest.mark.parametrize("exponent", [1.0, 2.0, 4.0, 7.0, 16.0, 2.5, 17.0])
def test_power_is_accurate_and_batch_invariant(exponent):
    from rpf_torchrl.envs.dynamics import power

    x = 0.5 + torch.rand(1000, generator=torch.Generator().manual_seed(0))  # no float32 underflow at x^17
    ref = x.double().pow(exponent)
    assert ((power(x, exponent).double() - ref).abs() <= 1e-6 * ref).all()  # a few float32 roundings
    if exponent.is_integer() and exponent <= 16:  # every element alike, alone or in any batch
        alone = torch.cat([power(x[i:i + 1], exponent) for i in range(64)])
        assert all(torch.equal(power(x[:b], exponent), alone[:b]) for b in (1, 7, 32, 40, 64))
    assert torch.equal(torch.jit.script(power)(x, exponent), power(x, exponent))
