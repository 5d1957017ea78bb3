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
