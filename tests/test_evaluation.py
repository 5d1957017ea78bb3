"""Per-decision records of a test set and the c_v split by the ego's motion."""

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from rpf_torchrl.config import EvaluationConfig
from rpf_torchrl.envs import OBS_FEATURES, IntersectionConfig, IntersectionEnv
from rpf_torchrl.evaluation import AgentFileError, Episodes, TestSet, load_agent, read_agent_file
from rpf_torchrl.modules import EnsembleQNetwork
from rpf_torchrl.reproduce import agent_step


def _episodes(cv_TN, speed_TN):
    cv_TN, speed_TN = np.asarray(cv_TN, float), np.asarray(speed_TN, float)
    n = cv_TN.shape[1]
    zeros = np.zeros(n, bool)
    return Episodes(returns=np.zeros(n), goal=zeros, collision=zeros, timeout=zeros, fallback_any=zeros,
                    length=(~np.isnan(cv_TN)).sum(0), cv_TN=cv_TN, fallback_TN=np.zeros(cv_TN.shape, bool),
                    action_TN=np.zeros(cv_TN.shape, int), ego_speed_TN=speed_TN)


def test_cv_by_ego_motion_splits_the_decisions_by_speed():
    nan = math.nan
    # two episodes; the second ends after 2 decisions; the ego stands (0.5 m/s) at two decisions
    eps = _episodes([[0.1, 0.2], [0.3, 0.9], [0.05, nan]], [[10.0, 9.0], [0.5, 0.0], [12.0, nan]])
    m = eps.cv_by_ego_motion(stopped_below=1.0, top=20)
    assert m["stopped"]["share"] == pytest.approx(2 / 5)
    assert m["stopped"]["cv_mean"] == pytest.approx(0.6)
    assert m["moving"]["cv_mean"] == pytest.approx((0.1 + 0.2 + 0.05) / 3)
    assert m["moving"]["cv_p99"] == pytest.approx(np.percentile([0.1, 0.2, 0.05], 99))
    assert m["top20pct_share_stopped"] == 1.0  # the highest c_v (0.9) was decided standing
    moving = eps.cv_by_ego_motion(stopped_below=0.1, top=20)  # only the 0.0 m/s decision counts as standing
    assert moving["stopped"]["share"] == pytest.approx(1 / 5) and moving["top20pct_share_stopped"] == 1.0


def test_cv_by_ego_motion_of_a_group_without_decisions_is_nan():
    m = _episodes([[0.1, 0.2]], [[5.0, 6.0]]).cv_by_ego_motion()
    assert m["stopped"]["share"] == 0.0 and math.isnan(m["stopped"]["cv_mean"])
    assert m["top1pct_share_stopped"] == 0.0


def test_test_set_records_the_ego_speed_of_every_decision():
    env_cfg, eval_cfg = IntersectionConfig(), EvaluationConfig(num_episodes=6)
    torch.manual_seed(0)
    eps = TestSet(env_cfg, eval_cfg).run(EnsembleQNetwork(num_members=3))
    assert eps.ego_speed_TN.shape == eps.cv_TN.shape
    assert np.array_equal(np.isnan(eps.ego_speed_TN), np.isnan(eps.cv_TN))  # NaN exactly after the end
    first = IntersectionEnv(env_cfg, batch_size=[6], seed=eval_cfg.seed).reset()["observation"]
    expected = first[:, OBS_FEATURES.index("v_e")].numpy() * env_cfg.obs_speed_scale
    np.testing.assert_allclose(eps.ego_speed_TN[0], expected, rtol=1e-6)
    speeds = eps.ego_speed_TN[~np.isnan(eps.ego_speed_TN)]
    assert (speeds >= 0).all() and speeds.max() <= env_cfg.obs_speed_scale
    assert len(np.unique(np.round(speeds, 3))) > 3  # the speed changes within the episodes



def test_test_set_records_the_ego_gap_to_the_crossing():
    env_cfg, eval_cfg = IntersectionConfig(), EvaluationConfig(num_episodes=6)
    torch.manual_seed(0)
    eps = TestSet(env_cfg, eval_cfg).run(EnsembleQNetwork(num_members=3))
    assert eps.ego_gap_TN.shape == eps.cv_TN.shape
    assert np.isnan(eps.ego_gap_TN[np.isnan(eps.cv_TN)]).all()  # nothing after the end
    obs = IntersectionEnv(env_cfg, batch_size=[6], seed=eval_cfg.seed).reset()["observation"]
    edges = obs[:, [i for i, f in enumerate(OBS_FEATURES) if f.startswith("ps_e_")]] * env_cfg.obs_distance_scale
    active = obs[:, [i for i, f in enumerate(OBS_FEATURES) if f.startswith("v_o_")]] >= 0  # empty slots: -1
    expected = torch.where(active, edges, torch.inf).amin(1).numpy()  # at the start every crossing is ahead
    np.testing.assert_allclose(eps.ego_gap_TN[0], expected, rtol=1e-6)
    assert (eps.ego_gap_TN[0] > 30).all()  # the ego starts 50-60 m before its crossing
    gaps = eps.ego_gap_TN[~np.isnan(eps.ego_gap_TN)]
    assert gaps.min() >= -(env_cfg.lane_width + env_cfg.vehicle_length)  # cleared crossings are left out


def _test_set_and_first_decision(num_members):
    """An untrained ensemble's 6 test episodes and its actor's output at their first decision."""
    from rpf_torchrl.modules import make_gated_actor

    env_cfg, eval_cfg = IntersectionConfig(), EvaluationConfig(num_episodes=6)
    torch.manual_seed(0)
    net = EnsembleQNetwork(num_members=num_members)
    eps = TestSet(env_cfg, eval_cfg).run(net)
    with torch.no_grad():
        td = make_gated_actor(net, cv_safe=math.inf)(IntersectionEnv(env_cfg, batch_size=[6], seed=eval_cfg.seed).reset())
    return eps, td


def test_test_set_records_the_recommended_actions_mean_q_and_the_tail_splits_cv():
    eps, td = _test_set_and_first_decision(3)
    q_KA = td["action_value"]  # [6, K, A]
    mean = q_KA.mean(1).gather(1, td["action"].unsqueeze(1)).squeeze(1)  # no fallback: the action is the recommended
    np.testing.assert_allclose(eps.q_mean_TN[0], mean.numpy(), rtol=1e-6)
    std = q_KA.std(1, correction=0).gather(1, td["action"].unsqueeze(1)).squeeze(1)
    np.testing.assert_allclose(eps.cv_TN[0] * np.abs(eps.q_mean_TN[0]), std.numpy(), rtol=1e-5)
    assert np.array_equal(np.isnan(eps.q_mean_TN), np.isnan(eps.cv_TN))
    np.testing.assert_allclose(np.nansum(eps.reward_TN, 0), eps.returns, rtol=1e-5, atol=1e-6)  # rewards recorded
    assert np.array_equal(np.isnan(eps.reward_TN), np.isnan(eps.cv_TN))
    # the tail: two decisions with c_v 2 (a small mean, 0.05) and 0.1 (mean 1): the top holds the first
    two = _episodes([[2.0, 0.1]], [[5.0, 5.0]])
    two.q_mean_TN = np.array([[-0.05, 1.0]])
    t = two.cv_tail(top=50)
    assert t["top"] == {"decisions": 1, "abs_mean_median": pytest.approx(0.05), "std_median": pytest.approx(0.1)}
    assert t["rest"] == {"decisions": 1, "abs_mean_median": pytest.approx(1.0), "std_median": pytest.approx(0.1)}


def test_value_calibration_compares_q_at_the_start_with_the_discounted_return():
    nan = math.nan
    # episode 0: goal (1) at its 3rd decision, Q0 = 1.2; episode 1: collision (-1) at its 2nd, Q0 = 0.4
    eps = _episodes([[0.1, 0.1], [0.1, 0.1], [0.1, nan]], [[5.0] * 2] * 3)
    eps.q_mean_TN = np.array([[1.2, 0.4], [0.9, 0.2], [1.1, nan]])
    eps.reward_TN = np.array([[0.0, -0.01], [-0.02, -1.0], [1.0, nan]])
    c = eps.value_calibration(0.5)
    assert c["q0_mean"] == pytest.approx(0.8)
    assert c["return0_mean"] == pytest.approx(((-0.02 * 0.5 + 0.25) + (-0.01 - 0.5)) / 2)
    assert c["share_q_above_1"] == pytest.approx(2 / 5) and c["gamma"] == 0.5


def test_values_before_goal_read_q_k_decisions_before_each_goal():
    nan = math.nan
    # three episodes: goal after 3 decisions, goal after 2, a collision after 3 (left out)
    eps = _episodes([[0.1, 0.1, 0.1], [0.1, 0.1, 0.1], [0.1, nan, 0.1]], [[5.0] * 3] * 3)
    eps.goal = np.array([True, True, False])
    eps.q_mean_TN = np.array([[0.7, 0.95, 9.0], [0.8, 1.1, 9.0], [1.0, nan, 9.0]])
    v = eps.values_before_goal(0.9, ks=(0, 1, 2, 5))
    assert v[0] == {"q_mean": pytest.approx((1.0 + 1.1) / 2), "gamma_k": 1.0, "n": 2}  # the goal decisions
    assert v[1]["q_mean"] == pytest.approx((0.8 + 0.95) / 2) and v[1]["gamma_k"] == pytest.approx(0.9)
    assert v[2] == {"q_mean": pytest.approx(0.7), "gamma_k": pytest.approx(0.81), "n": 1}  # episode 1 too short
    assert v[5]["n"] == 0 and math.isnan(v[5]["q_mean"])


def test_member_gaps_record_each_members_own_best_against_the_recommended_action():
    env_cfg, eval_cfg = IntersectionConfig(), EvaluationConfig(num_episodes=6)
    eps, td = _test_set_and_first_decision(4)
    q_NKA, mask = td["action_value"], td["action_mask"][..., :6]
    own = q_NKA.masked_fill(~mask.unsqueeze(1), -math.inf).max(-1)
    played = q_NKA.gather(-1, td["action"].view(6, 1, 1).expand(6, 4, 1)).squeeze(-1)  # no fallback: recommended
    np.testing.assert_allclose(eps.member_gap_TN[0], (own.values - played).mean(1).numpy(), rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(eps.member_disagree_TN[0], (own.indices != td["action"][:, None]).float().mean(1).numpy())
    assert np.array_equal(np.isnan(eps.member_gap_TN), np.isnan(eps.cv_TN))
    alive = ~np.isnan(eps.cv_TN)
    assert (eps.member_gap_TN[alive] >= 0).all() and eps.member_disagree_TN[alive].max() > 0  # an untrained ensemble
    g = eps.member_gaps()
    assert g["gap_mean"] == pytest.approx(eps.member_gap_TN[alive].mean()) and g["gap_mean"] > 0
    assert g["gap_where_disagree"] == pytest.approx(g["gap_mean"] / g["disagree_share"])
    # a single network plays its own best action: no gap, no disagreement
    one = TestSet(env_cfg, eval_cfg).run(EnsembleQNetwork(num_members=1, prior_scale=0.0))
    assert one.member_gaps() == {"gap_mean": 0.0, "disagree_share": 0.0, "gap_where_disagree": 0.0}
    # the aggregation, on two decisions of one episode; records made without the arrays give NaN
    two = _episodes([[0.1], [0.2]], [[5.0], [5.0]])
    assert all(math.isnan(v) for v in two.member_gaps().values())
    two.member_gap_TN, two.member_disagree_TN = np.array([[0.02], [0.0]]), np.array([[0.5], [0.0]])
    assert two.member_gaps() == {"gap_mean": pytest.approx(0.01), "disagree_share": pytest.approx(0.25),
                                 "gap_where_disagree": pytest.approx(0.04)}


def test_value_excess_measures_how_far_values_exceed_1_standing_and_moving():
    nan = math.nan
    # 5 decisions: Q 1.1 standing, 0.9 standing, 1.01 moving, 0.5 moving, 1.3 moving; then the episode ended
    eps = _episodes([[0.1, 0.1], [0.1, 0.1], [0.1, nan]], [[0.5, 10.0], [0.0, 10.0], [12.0, nan]])
    eps.q_mean_TN = np.array([[1.1, 1.01], [0.9, 0.5], [1.3, nan]])
    x = eps.value_excess(stopped_below=1.0)
    assert x["above"] == {"1": pytest.approx(3 / 5), "1.02": pytest.approx(2 / 5), "1.05": pytest.approx(2 / 5)}
    assert x["mean_above_1"] == pytest.approx((1.1 + 1.01 + 1.3) / 3) and x["max"] == pytest.approx(1.3)
    assert x["standing_share"] == pytest.approx(2 / 5) and x["standing_above_1"] == pytest.approx(1 / 2)
    assert x["moving_above_1"] == pytest.approx(2 / 3)
    assert x["above_1_where"] == {"goal_last": 0.0, "goal_before_last": 0.0, "other": pytest.approx(3 / 5)}
    assert math.isnan(x["goal_last_above_1"])  # no episode reached the goal


def test_value_excess_says_where_the_values_above_1_are():
    nan = math.nan
    # goal after 3 decisions (Q 1.2, 1.01, 1.02), goal after 1 (Q 0.98: its goal decision has no decision before
    # it), a collision after 3 (Q 1.1, 0.5, 1.3: its last decision is no goal decision)
    eps = _episodes([[0.1, 0.1, 0.1], [0.1, nan, 0.1], [0.1, nan, 0.1]], [[5.0] * 3, [5.0, nan, 5.0], [5.0, nan, 5.0]])
    eps.goal = np.array([True, True, False])
    eps.q_mean_TN = np.array([[1.2, 0.98, 1.1], [1.01, nan, 0.5], [1.02, nan, 1.3]])
    x = eps.value_excess()
    assert x["above"]["1"] == pytest.approx(5 / 7)
    w = x["above_1_where"]
    assert w == {"goal_last": pytest.approx(1 / 7), "goal_before_last": pytest.approx(1 / 7),
                 "other": pytest.approx(3 / 7)}
    assert sum(w.values()) == pytest.approx(x["above"]["1"])
    assert x["goal_last_above_1"] == pytest.approx(1 / 2)  # 1.02 above, 0.98 not


def test_cv_by_situation_splits_the_decisions_by_where_the_ego_was():
    nan = math.nan
    # 5 decisions: standing (0.5 m/s), approaching (gap 20 m), crossing (gap -2 m), cleared (no gap) twice
    eps = _episodes([[0.1, 0.9], [0.2, 0.3], [0.05, nan]], [[0.5, 10.0], [10.0, 10.0], [10.0, nan]])
    eps.ego_gap_TN = np.array([[30.0, 20.0], [-2.0, nan], [nan, nan]])
    m = eps.cv_by_situation(top=20)
    assert m["standing"]["share"] == pytest.approx(1 / 5) and m["standing"]["cv_mean"] == pytest.approx(0.1)
    assert m["approaching"]["cv_mean"] == pytest.approx(0.9) and m["approaching"]["top_share"] == 1.0
    assert m["crossing"]["cv_mean"] == pytest.approx(0.2) and m["crossing"]["top_share"] == 0.0
    assert m["cleared"]["share"] == pytest.approx(2 / 5) and m["cleared"]["cv_mean"] == pytest.approx(0.175)
    assert sum(m[g]["share"] for g in ("standing", "approaching", "crossing", "cleared")) == pytest.approx(1.0)


def test_collision_account_tells_each_gated_collision_beside_the_plain_policy():
    nan = math.nan
    # three episodes: 0 collides at decision 3; its fallback acted at 0, then from 2 on (10 m/s, 3 m before
    # the crossing: a stop at 10 m/s² needs 5 m); 1 collides with no fallback; 2 reaches the goal
    cv = [[0.5, 0.1, 0.1], [0.1, 0.1, 0.1], [0.3, nan, 0.1], [0.4, nan, 0.1]]
    gated = _episodes(cv, [[12.0, 8.0, 9.0], [11.0, 9.0, 9.0], [10.0, nan, 9.0], [4.0, nan, 9.0]])
    gated.collision = np.array([True, True, False])
    gated.length = np.array([4, 2, 4])
    gated.fallback_TN = np.array([[True, False, False], [False, False, False], [True, False, True], [True, False, True]])
    gated.ego_gap_TN = np.array([[9.0, 20.0, 30.0], [6.0, 15.0, 25.0], [3.0, nan, 20.0], [-1.0, nan, 10.0]])
    plain = _episodes(cv, [[0.0] * 3] * 4)
    plain.goal, plain.collision = np.array([True, False, True]), np.array([False, True, False])
    first, second = gated.collision_account(plain, fallback_decel=10.0)
    assert first["episode"] == 0 and first["plain_outcome"] == "goal"
    assert first["decisions"] == 4 and first["fallback_decisions"] == 3
    assert first["last_decision"] == {"ego_speed": 4.0, "ego_gap": -1.0}
    f = first["last_fallback"]  # the stretch nearest the collision, not the first fallback decision
    assert f["onset"] == 2 and f["decisions_to_collision"] == 1 and f["cv"] == pytest.approx(0.3)
    assert f["ego_speed"] == 10.0 and f["ego_gap"] == 3.0 and f["stopping_distance"] == pytest.approx(5.0)
    assert f["could_stop"] is False and f["active_at_last_decision"] is True
    assert second == {"episode": 1, "decisions": 2, "fallback_decisions": 0, "plain_outcome": "collision",
                      "last_decision": {"ego_speed": 9.0, "ego_gap": 15.0}}
    assert gated.collision_account(plain, fallback_decel=20.0)[0]["last_fallback"]["could_stop"] is True
    assert "plain_outcome" not in gated.collision_account(fallback_decel=10.0)[0]


SHIPPED = Path(__file__).resolve().parent.parent / "outputs" / "paper" / "agents" / "rpf.pt"


class _RunsCode:
    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (Path.touch, (Path(self.marker),))


def test_the_shipped_agents_load_with_weights_only():
    for name in ("rpf", "dqn"):
        net, cfg = load_agent(SHIPPED.with_name(f"{name}.pt"))
        assert cfg.agent.name == name
    assert read_agent_file(SHIPPED)["step"] > 0


def test_an_agent_file_without_the_init_key_reports_torchs_init(tmp_path):
    # agent files from before agent.network.init existed were trained with torch's init (the only one then)
    blob = torch.load(SHIPPED, weights_only=True)
    agent = blob["config"]["agent"]
    for init, expected in ((None, "torch"), ("xavier_normal", "xavier_normal"), ("torch", "torch")):
        network = {k: v for k, v in agent["network"].items() if k != "init"}
        if init is not None:
            network["init"] = init
        torch.save({**blob, "config": {**blob["config"], "agent": {**agent, "network": network}}}, tmp_path / "a.pt")
        net, cfg = load_agent(tmp_path / "a.pt")
        assert cfg.agent.network.init == expected
        assert all(torch.equal(v, net.state_dict()[k]) for k, v in blob["net"].items())


def _bad_agent_files(tmp_path):
    blob = torch.load(SHIPPED, weights_only=True)
    (tmp_path / "empty.pt").write_bytes(b"")
    (tmp_path / "random.pt").write_bytes(np.random.default_rng(0).bytes(4096))
    torch.save({"a": torch.ones(2)}, tmp_path / "foreign.pt")
    torch.save(torch.ones(3), tmp_path / "tensor.pt")
    torch.save({**blob, "config": {**blob["config"], "agent": {**blob["config"]["agent"], "width": 3}}},
               tmp_path / "other_version.pt")
    net = dict(blob["net"])
    net.pop(next(iter(net)))
    torch.save({**blob, "net": net}, tmp_path / "missing_weight.pt")
    (tmp_path / "run_without_agent").mkdir()
    return {"empty.pt": "is empty", "random.pt": "is not an agent file", "foreign.pt": "not net/config/step",
            "tensor.pt": "not net/config/step", "other_version.pt": "does not hold a loadable agent",
            "missing_weight.pt": "does not hold a loadable agent", "nothing.pt": "no such agent file",
            "run_without_agent": r"run_without_agent/agent\.pt: no such agent file"}


def test_bad_agent_files_give_one_line_errors_naming_the_file(tmp_path):
    for name, message in _bad_agent_files(tmp_path).items():
        with pytest.raises(AgentFileError, match=message) as info:
            load_agent(tmp_path / name)
        assert str(tmp_path / name.split("/")[0]) in str(info.value) and "\n" not in str(info.value)


def test_an_agent_file_cannot_run_code(tmp_path):
    marker = tmp_path / "ran"
    blob = torch.load(SHIPPED, weights_only=True)
    torch.save({**blob, "step": _RunsCode(marker)}, tmp_path / "agent.pt")
    with pytest.raises(AgentFileError, match="is not an agent file"):
        load_agent(tmp_path)
    with pytest.raises(AgentFileError):
        agent_step(tmp_path)
    assert not marker.exists()


def test_an_action_hook_replaces_the_played_actions_and_an_identity_hook_changes_nothing():
    ts = TestSet(IntersectionConfig(), EvaluationConfig(num_episodes=6))
    torch.manual_seed(0)
    net = EnsembleQNetwork(num_members=3)
    plain = ts.run(net)
    same = ts.run(net, action_hook=lambda td: td["action"])
    for name in ("returns", "length", "action_TN", "cv_TN", "ego_speed_TN"):
        np.testing.assert_array_equal(getattr(same, name), getattr(plain, name))
    seen = []

    def take_way(td):
        seen.append(td["action"].clone())
        return torch.zeros_like(td["action"])

    forced = ts.run(net, action_hook=take_way)
    played = forced.action_TN[forced.action_TN >= 0]
    assert (played == 0).all() and played.size > 0
    assert len(seen) == forced.length.max()
    assert (plain.action_TN[plain.action_TN >= 0] != 0).any()  # so the hook did change the play


def test_an_action_hook_playing_a_masked_action_raises():
    ts = TestSet(IntersectionConfig(), EvaluationConfig(num_episodes=6))

    def masked(td):  # the first forbidden action (a car that is not there to follow) where there is one
        forbidden = ~td["action_mask"][..., :-1]
        return torch.where(forbidden.any(-1), forbidden.float().argmax(-1), td["action"])

    with pytest.raises(ValueError, match="mask|action"):
        ts.run(EnsembleQNetwork(num_members=3), action_hook=masked)


def test_write_results_interrupted_leaves_the_previous_files_whole(tmp_path, monkeypatch):
    import rpf_torchrl.evaluation as ev

    first = {"in_distribution": {"greedy": {"collision_rate": 0.1}}, "ood": {"10": {"greedy": {"collision_rate": 0.2}}}}
    jpath, cpath = ev.write_results(first, tmp_path)
    assert json.loads(jpath.read_text()) == first
    assert cpath.read_text().splitlines() == ["distribution,speed,policy,collision_rate", "in,,greedy,0.1",
                                              "ood,10,greedy,0.2"]
    csv_before = cpath.read_text()

    def dump_then_die(obj, f, **kw):  # a kill in the middle of the JSON: half of it written
        f.write(json.dumps(obj, **kw)[:10])
        raise KeyboardInterrupt

    monkeypatch.setattr(ev.json, "dump", dump_then_die)
    second = {**first, "in_distribution": {"greedy": {"collision_rate": 0.3}}}
    with pytest.raises(KeyboardInterrupt):
        ev.write_results(second, tmp_path)
    assert json.loads(jpath.read_text()) == first  # the old JSON, whole
    assert cpath.read_text() != csv_before  # the CSV (written first) is the new one
    assert sorted(p.name for p in tmp_path.iterdir()) == ["evaluation.csv", "evaluation.json"]  # no temporary left
