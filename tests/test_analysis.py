"""The claims' analyses (rpf_torchrl.analysis, scripts/reproduce.py <stage>) on a tiny sweep the test builds:
their counts agree with the evaluations the sweep's evaluate stage wrote, and bad input gets one line."""

import csv
import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest

from rpf_torchrl import analysis as an
from rpf_torchrl.config import compose
from rpf_torchrl.reproduce import evaluate_runs, summarize
from rpf_torchrl.train import train

ROOT = Path(__file__).resolve().parents[1]
TINY = ["training=debug", "training.total_steps=300", "evaluation.interval=150", "evaluation.num_episodes=6",
        "evaluation.ood_speeds=[20]", "logger.progress_bar=false", "training.snapshot_steps=[150]"]


@pytest.fixture(scope="module")
def sweep(tmp_path_factory):
    root = tmp_path_factory.mktemp("analysis")
    train(compose(TINY + ["training.seeds=[0,1]"]), run_dir=root / "rpf" / "rpf_seeds0-1")
    train(compose(TINY + ["agent=dqn"]), run_dir=root / "dqn" / "dqn_seed0")
    evaluate_runs(root)
    return root


def _evaluation(path: Path) -> dict:
    return json.loads((Path(path).parent / "evaluation.json").read_text())


def _count(ev: dict, policy: str, key: str = "collision_rate") -> int:
    return round(ev["in_distribution"][policy][key] * ev["num_episodes"])


def _reproduce_main():
    spec = importlib.util.spec_from_file_location("reproduce_script", ROOT / "scripts" / "reproduce.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod.main


# ------------------------------------------------------------------------------------------ inputs
def test_agent_files_finds_final_agents_or_one_milestone(sweep):
    finals = an.agent_files([sweep])
    assert sorted(an.run_label(f) for f in finals) == ["dqn_seed0", "rpf_seed0", "rpf_seed1"]
    assert [an.run_label(f) for f in an.agent_files([sweep], agent="rpf", milestone=150)] == \
        ["rpf_seed0@150", "rpf_seed1@150"]


@pytest.mark.parametrize("make, kwargs, error, match", [
    (lambda t, s: t / "nowhere", {}, FileNotFoundError, "nowhere: no such file or folder"),
    (lambda t, s: t, {}, ValueError, "no agent.pt under"),
    (lambda t, s: s, {"milestone": 999}, ValueError, "no agent.pt in snapshots/999/ under"),
    (lambda t, s: s / "dqn" / "dqn_seed0" / "agent.pt", {"agent": "rpf"}, ValueError, "holds a dqn agent, not rpf"),
])
def test_agent_files_rejects_bad_input(sweep, tmp_path, make, kwargs, error, match):
    with pytest.raises(error, match=match):
        an.agent_files([make(tmp_path, sweep)], **kwargs)


# --------------------------------------------------------------------------------------- the stages
def test_calibration_agrees_with_the_evaluations(sweep):
    rows = an.value_calibration(an.agent_files([sweep]))
    assert len(rows) == 3
    for row in rows:
        ev = _evaluation(Path(row["path"]))
        assert row["step"] == ev["step"] == 300
        assert row["q0_mean"] == pytest.approx(ev["value_calibration"]["q0_mean"])
        assert row["return0_mean"] == pytest.approx(ev["value_calibration"]["return0_mean"])
        assert row["timeout_rate"] == ev["in_distribution"]["greedy"]["timeout_rate"]
        assert set(row["before_goal"]) == {0, 1, 5, 10, 20} and row["before_goal"][1]["gamma_k"] == pytest.approx(0.99)
        assert row["excess"]["above"]["1"] == pytest.approx(row["share_q_above_1"])  # the same decisions
    text = an.format_calibration(rows)
    assert "rpf_seed1 at 300" in text and "mean over 3" in text and "k decisions before the goal" in text and "standing" in text
    assert "the goal's own" in text


def test_waits_account_for_every_time_out_and_decision(sweep):
    result = an.waits(an.agent_files([sweep], agent="rpf"))
    assert [a["agent"] for a in result["agents"]] == ["rpf_seed0", "rpf_seed1"]
    for a in result["agents"]:
        ev = _evaluation(Path(a["path"]))
        n = ev["num_episodes"]
        assert a["timeouts"] == _count(ev, "greedy", "timeout_rate") == sum(a["timeout_ends"].values())
        decisions = sum(g["decisions"] for g in a["decisions"].values())
        assert decisions == round(ev["in_distribution"]["greedy"]["length"] * n)
        assert set(a["probes"]) == {"random_0.05", "take_way_after_10"}
        for probe in a["probes"].values():
            assert probe["success_rate"] + probe["timeout_rate"] + probe["collision_rate"] == pytest.approx(1.0)
    assert result["timeouts"] == sum(a["timeouts"] for a in result["agents"])
    assert "all: " in an.format_waits(result)


def test_threshold_sweep_at_the_agents_cv_safe_matches_the_evaluation(sweep):
    files = an.agent_files([sweep], agent="rpf")
    result = an.threshold_sweep(files, [0.2, 1e9])
    for row in result["rows"]:
        ev = _evaluation(Path(row["path"]))
        assert ev["cv_safe"] == 0.2
        assert row["none"]["collisions"] == _count(ev, "greedy")
        assert row["0.2"]["collisions"] == _count(ev, "gated")
        assert row["0.2"]["fallback_episodes"] == _count(ev, "gated", "fallback_rate")
        assert sum(row["0.2"]["plain_outcome"].values()) == row["0.2"]["collisions"]
        assert row["1e+09"]["collisions"] == row["none"]["collisions"]  # a threshold no c_v reaches: no fallback
        assert row["1e+09"]["fallback_episodes"] == 0
    assert result["total"]["0.2"]["collisions"] == sum(r["0.2"]["collisions"] for r in result["rows"])


def test_threshold_sweep_rejects_bad_thresholds_and_single_member_agents(sweep):
    with pytest.raises(ValueError, match=r"cv_safe must be positive numbers, got \[0.0\]"):
        an.threshold_sweep(an.agent_files([sweep], agent="rpf"), [0.0])
    with pytest.raises(ValueError, match="one member has no c_v"):
        an.threshold_sweep(an.agent_files([sweep], agent="dqn"), [0.2])


def test_fallback_timing_agrees_with_the_evaluations_and_the_summary(sweep, tmp_path):
    files = an.evaluation_files([sweep])
    assert len(files) == 4  # two final evaluations, two milestone ones; DQN's are passed over
    result = an.fallback_timing(files)
    assert [r["step"] for r in result["steps"]] == [150, 300]
    evals = [json.loads(f.read_text()) for f in files]
    for row in result["steps"]:
        mine = [e for e in evals if e["step"] == row["step"]]
        assert row["collisions"]["greedy"]["total"] == sum(_count(e, "greedy") for e in mine)
        assert row["collisions"]["gated"]["total"] == sum(_count(e, "gated") for e in mine)
        assert len(row["warning_s"]) == sum(len(e["cv_before_collision"]) for e in mine)
        g = row["gated"]
        assert g["never_flagged"] + g["at_speed_too_late"] + g["at_speed_could_stop"] + g["creeping"] == g["collisions"]
    tally = summarize(sweep, tmp_path)["beyond_paper"]["gated_collisions"]["gated"]
    final = result["steps"][-1]["gated"]
    assert final["collisions"] == tally["collisions"] and final["plain_outcome"] == {
        k: v for k, v in tally["plain_outcome"].items() if v}
    assert final["fallback_could_not_stop"] == tally["fallback_could_not_stop"]


def test_fallback_timing_counts_a_copied_evaluation_once(sweep, tmp_path):
    ev = sweep / "rpf" / "rpf_seeds0-1" / "rpf_seed0" / "evaluation.json"
    (tmp_path / "evaluations").mkdir()
    (tmp_path / "evaluations" / "rpf_seed0.json").write_bytes(ev.read_bytes())
    (tmp_path / "summary.json").write_text("{}")  # another JSON file: passed over
    once = an.fallback_timing(an.evaluation_files([ev]))
    twice = an.fallback_timing(an.evaluation_files([ev, tmp_path]))
    assert once["steps"] == twice["steps"] and once["steps"][0]["seeds"] == [0]
    with pytest.raises(ValueError, match="no rpf evaluation"):
        an.evaluation_files([tmp_path / "summary.json"])


def test_warning_time_is_the_trailing_run_above_the_threshold():
    assert an.warning_time([0.3, 0.1, 0.3, 0.25], 0.2, 0.25) == 0.5
    assert an.warning_time([0.3, 0.3], 0.2, 0.25) == 0.5  # above for the whole trace
    assert an.warning_time([0.3, 0.2], 0.2, 0.25) == 0.0  # not above at the last decision


def test_replay_counts_only_the_written_rows(sweep):
    rows = an.replay_composition([sweep])
    assert sorted(r["run"] for r in rows) == ["dqn_seed0", "rpf_seed0", "rpf_seed1"]
    for r in rows:
        ckpt = Path(r["path"]) / "checkpoint"
        meta = ckpt / "step_000000000300" / "replay" / "storage" / "storage_metadata.json"  # the latest
        assert r["step"] == 300
        assert 0 < r["transitions"] == json.loads(meta.read_text())["len"] <= 300 < 2000  # memory not full
        assert 0 <= r["standing_to_standing"] <= r["transitions"] and r["share"] == r["standing_to_standing"] / r["transitions"]
        if r["standing_to_standing"]:
            assert sum(r["actions_there"].values()) == pytest.approx(1.0)


def test_replay_names_a_folder_without_checkpoints(tmp_path):
    with pytest.raises(ValueError, match="no checkpoint/LATEST under"):
        an.replay_composition([tmp_path])


def test_stop_rule_drive_on_is_the_evaluations_rule(sweep):
    files = an.agent_files([sweep], agent="rpf")
    rows = an.stop_rule(files)
    for f, row in zip(files, rows.values()):
        ev = _evaluation(f)
        assert row["suggested_cv_safe"] == ev["suggested_cv_safe"]
        for policy in ("greedy", "gated", "gated_suggested"):
            assert row[f"drive_on/{policy}"]["collisions"] == _count(ev, policy)  # drive_on: the env's default
        assert set(row) >= {"brake/gated", "brake/gated_suggested"}


def test_prior_spread_depends_on_the_init():
    a = an.prior_spread(["keras", "torch"], seeds=[0, 1], num_envs=20, decisions=2)
    assert a["states"] == 40
    assert all(v > 0 for vals in a["spread"].values() for v in vals)
    assert a == an.prior_spread(["keras", "torch"], seeds=[0, 1], num_envs=20, decisions=2)  # deterministic
    assert np.mean(a["spread"]["keras"]) != pytest.approx(np.mean(a["spread"]["torch"]), rel=0.1)
    with pytest.raises(ValueError, match="agent.network.init='he'"):
        an.prior_spread(["he"], num_envs=2, decisions=1)


def test_ablation_table_reads_each_groups_curves(sweep, tmp_path):
    groups = an.parse_groups([f"RPF={sweep / 'rpf'}", f"DQN={sweep / 'dqn'}"])
    result = an.ablation_table(groups, steps=[150, 300])
    rpf = next(r for r in result["rows"] if r["group"] == "RPF")
    with open(sweep / "rpf" / "rpf_seeds0-1" / "rpf_seed1" / "metrics.csv") as f:
        last = [float(r["eval/timeout_rate"]) for r in csv.DictReader(f)][-1]
    with open(sweep / "rpf" / "rpf_seeds0-1" / "rpf_seed0" / "metrics.csv") as f:
        first = [float(r["eval/timeout_rate"]) for r in csv.DictReader(f)][-1]
    assert rpf["seeds"] == [0, 1] and rpf["timeout_rate"][300]["mean"] == pytest.approx((first + last) / 2)
    assert [r["seeds"] for r in result["rows"] if r["group"] == "RPF"] == [[0, 1], [0]]  # and the seeds all share
    assert "cv_mean" not in next(r for r in result["rows"] if r["group"] == "DQN")
    assert "| RPF | 0,1 |" in an.format_ablation(result)
    data, text = an.run_stage("ablation", [], groups=[f"RPF={sweep / 'rpf'}"], steps=[150, 300],
                              figure=tmp_path / "timeouts.png")
    assert (tmp_path / "timeouts.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and "| RPF | 0,1 |" in text


def test_ablation_rejects_bad_groups(sweep, tmp_path):
    with pytest.raises(ValueError, match="group 'RPF' is not LABEL=FOLDER"):
        an.parse_groups(["RPF"])
    with pytest.raises(FileNotFoundError, match="group X: .*nowhere: no such folder"):
        an.parse_groups([f"X={tmp_path / 'nowhere'}"])
    with pytest.raises(ValueError, match="not of one agent"):
        an.ablation_table(an.parse_groups([f"ALL={sweep}"]), steps=[300])


# ------------------------------------------------------------------------------------------- the CLI
def test_the_cli_runs_a_stage_and_writes_strict_json(sweep, tmp_path, capsys):
    out = tmp_path / "calibration.json"
    _reproduce_main()(["calibration", str(sweep), "--milestone", "150", "--json", str(out)])
    assert "rpf_seed0@150 at 150" in capsys.readouterr().out
    rows = json.loads(out.read_text(), parse_constant=lambda c: pytest.fail(f"not strict JSON: {c}"))
    assert [r["step"] for r in rows] == [150, 150, 150]


@pytest.mark.parametrize("argv, message", [
    (["thresholds", "{sweep}", "--cv-safe", "0"], "error: --cv-safe must be positive numbers, got [0.0]"),
    (["waits", "{tmp}/nowhere"], "error: {tmp}/nowhere: no such file or folder"),
    (["fallback", "{tmp}"], "error: no rpf evaluation (evaluation.json) under {tmp}: run the 'evaluate' stage first"),
    (["prior-spread", "--inits", "he"], "error: agent.network.init='he' is outside ('keras', 'torch', 'xavier_normal')"),
    (["prior-spread", "--num-states", "15"], "error: --num-states=15 must be a positive multiple of 10"),
])
def test_the_cli_names_bad_input_in_one_line(sweep, tmp_path, argv, message):
    argv = [a.format(sweep=sweep, tmp=tmp_path) for a in argv]
    with pytest.raises(SystemExit) as e:
        _reproduce_main()(argv)
    assert str(e.value).startswith(message.format(tmp=tmp_path)) and "\n" not in str(e.value)


def test_fallback_on_the_committed_results_agrees_with_their_summary():
    """The shipped 3M evaluations (outputs/paper/evaluations): the stage's tally is summary.json's."""
    paper = ROOT / "outputs" / "paper"
    result = an.fallback_timing(an.evaluation_files([paper / "evaluations"]))
    (row,) = result["steps"]
    assert row["step"] == 3_000_000 and row["seeds"] == [0, 1, 2, 3, 4]
    summary = json.loads((paper / "summary.json").read_text())
    tally = summary["beyond_paper"]["gated_collisions"]["gated"]
    assert row["gated"]["collisions"] == tally["collisions"]
    assert row["gated"]["plain_outcome"] == {k: v for k, v in tally["plain_outcome"].items() if v}
    assert row["gated"]["fallback_could_not_stop"] == tally["fallback_could_not_stop"]
    rates = summary["in_distribution"]["rpf_gated"]["collision_rate"]["mean"]
    assert row["collisions"]["gated"]["total"] == round(rates * row["episodes"])
