"""The reproduction stages on tiny runs: evaluate every run, then summary.json in the documented shape."""

import csv
import json
import re
import shutil
import warnings

import numpy as np
import pytest

from rpf_torchrl.config import compose
from rpf_torchrl.plotting import load_sweep
from rpf_torchrl.reproduce import claims_report, evaluate_runs, find_runs, results_tables, summarize
from rpf_torchrl.train import train

TINY = ["training=debug", "training.total_steps=300", "evaluation.interval=300", "evaluation.num_episodes=4",
        "evaluation.ood_speeds=[10,20]", "logger.progress_bar=false"]


@pytest.fixture(scope="module")
def sweep(tmp_path_factory):
    root = tmp_path_factory.mktemp("sweep")
    for agent in ("rpf", "dqn"):
        for seed in (0, 1):
            train(compose(TINY + [f"agent={agent}", f"seed={seed}"]), run_dir=root / f"{agent}_seed{seed}")
    return root


def test_summary_has_the_documented_shape(sweep, tmp_path):
    assert {a: sorted(s) for a, s in find_runs(sweep).items()} == {"rpf": [0, 1], "dqn": [0, 1]}
    assert len(evaluate_runs(sweep)) == 4
    assert evaluate_runs(sweep) == []  # already evaluated at the same step: nothing to redo
    s = summarize(sweep, tmp_path)
    assert s["scale"] == {"steps": 300, "seeds": 2, "seeds_per_agent": {"rpf": [0, 1], "dqn": [0, 1]}}
    for variant in ("rpf", "rpf_gated", "dqn"):
        for k in ("success_rate", "collision_rate", "timeout_rate", "return"):
            assert set(s["in_distribution"][variant][k]) == {"mean", "std"}
        assert set(s["ood"][variant]) == {"10", "20"}
        assert set(s["ood"][variant]["20"]) >= {"collision_rate", "fallback_rate"}
    assert s["cv_chosen"]["p99"] >= s["cv_chosen"]["mean"] > 0
    def reject(constant):
        raise ValueError(f"summary.json is not strict JSON: {constant}")

    on_disk = json.loads((tmp_path / "summary.json").read_text(), parse_constant=reject)
    beyond = on_disk["beyond_paper"]
    assert set(beyond["auc_ood_vs_in_distribution_by_speed"]) == {"10", "20"}
    for key in ("auc_collision_vs_normal", "auc_collision_vs_normal_all_sets", "auc_ood_vs_in_distribution"):
        assert beyond[key]["seeds"] in (0, 1, 2) and (beyond[key]["mean"] is None) == (beyond[key]["seeds"] == 0)
    assert on_disk["scale"] == s["scale"]
    assert (tmp_path / "agents" / "rpf.pt").exists() and (tmp_path / "agents" / "dqn.pt").exists()
    assert (tmp_path / "per_seed.csv").exists()
    assert (tmp_path / "figures" / "fig8_ood.png").exists()


def test_summarize_needs_the_evaluations(tmp_path):
    train(compose(TINY + ["seed=3"]), run_dir=tmp_path / "runs" / "rpf_seed3")
    with pytest.raises(FileNotFoundError, match="evaluate"):
        summarize(tmp_path / "runs", tmp_path / "out")


def test_min_step_leaves_unfinished_runs_out(sweep, tmp_path, capsys):
    root = tmp_path / "runs"
    shutil.copytree(sweep / "rpf_seed1", root / "rpf_seed1")
    short = TINY[:1] + ["training.total_steps=150", "evaluation.interval=150"] + TINY[3:]
    train(compose(short + ["seed=2"]), run_dir=root / "rpf_seed2")  # an "unfinished" run at step 150
    assert {a: sorted(s) for a, s in find_runs(root).items()} == {"rpf": [1, 2]}
    assert {a: sorted(s) for a, s in find_runs(root, min_step=300).items()} == {"rpf": [1]}
    assert "rpf_seed2: at step 150 < 300" in capsys.readouterr().out
    with pytest.warns(UserWarning, match="rpf_seed2: at step 150 < 300"):
        assert list(load_sweep(root, min_step=300)["rpf"]) == [1]
    evaluate_runs(root, min_step=300)
    assert not (root / "rpf_seed2" / "evaluation.json").exists()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        s = summarize(root, tmp_path / "out", min_step=300)
    assert s["scale"] == {"steps": 300, "seeds": 1, "seeds_per_agent": {"rpf": [1]}}
    with pytest.raises(ValueError, match="at step >= 10000"):
        find_runs(root, min_step=10_000)


def test_summary_splits_cv_by_ego_motion(sweep, tmp_path):
    evaluate_runs(sweep)
    s = summarize(sweep, tmp_path)
    motion = s["beyond_paper"]["cv_chosen_by_ego_motion"]
    assert motion["stopped_below_mps"] == 1.0
    shares = motion["stopped"]["share"]["mean"] + motion["moving"]["share"]["mean"]
    assert abs(shares - 1.0) < 1e-9
    assert 0.0 <= motion["top1pct_share_stopped"]["mean"] <= 1.0
    where = s["beyond_paper"]["cv_chosen_by_situation"]
    groups = ("standing", "approaching", "crossing", "cleared")
    assert abs(sum(where[g]["share"]["mean"] for g in groups) - 1.0) < 1e-9
    assert where["standing"]["share"] == motion["stopped"]["share"]  # the same split of the standing decisions
    calibration = s["beyond_paper"]["value_calibration"]
    assert set(calibration) == {"rpf", "dqn"} and 0 <= calibration["dqn"]["share_q_above_1"]["mean"] <= 1
    tail = s["beyond_paper"]["cv_chosen_tail"]
    assert tail["top"]["abs_mean_median"]["mean"] > 0 and tail["rest"]["std_median"]["mean"] >= 0


def test_claims_report_tabulates_the_five_claims_from_the_summary(sweep, tmp_path):
    evaluate_runs(sweep)
    summarize(sweep, tmp_path)
    table = claims_report(tmp_path)
    lines = table.splitlines()
    assert lines[0].startswith("| # | the paper") and "(0.3k steps, 2 seeds)" in lines[0]
    assert [line.split(" | ")[0] for line in lines[2:7]] == ["| 1", "| 2", "| 3", "| 4", "| 5"]
    assert lines[7] == "" and lines[8].startswith("| beyond the paper") and len(lines) == 17
    assert lines[16].startswith("| value calibration") and "RPF " in lines[16] and "DQN " in lines[16]
    assert lines[14].startswith("| where the ego was at the decisions") and "approaching" in lines[14]
    assert lines[15].startswith("| c_v's top 1% against the rest") and "; rest " in lines[15]
    assert "in 8 /" in lines[12]  # the suggested c_v^safe's in-distribution collisions, counted
    per_seed = {(r["variant"], r["seed"]): r for r in csv.DictReader(open(tmp_path / "per_seed.csv"))}
    n = sum(round(float(per_seed["dqn", s]["collision_rate"]) * 4) for s in ("0", "1"))
    assert f"DQN {n} in 8" in lines[4]  # 2 seeds x 4 test episodes, counted from per_seed.csv
    assert "10 m/s" in lines[6] and "20 m/s" in lines[6]
    timeouts = [float(per_seed["rpf", s]["timeout_rate"]) for s in ("0", "1")]
    assert f"time-outs {np.mean(timeouts):.2f} ± {np.std(timeouts):.2f} vs" in lines[2]  # from per_seed.csv
    (tmp_path / "metrics_dqn_seed1.csv").unlink()
    with pytest.raises(FileNotFoundError, match="metrics_dqn_seed1.csv"):
        claims_report(tmp_path)
    s = json.loads((tmp_path / "summary.json").read_text())
    del s["scale"]["seeds_per_agent"]["dqn"]
    (tmp_path / "summary.json").write_text(json.dumps(s))
    with pytest.raises(ValueError, match="need rpf and dqn"):
        claims_report(tmp_path)


def test_summary_tallies_the_gated_collisions_and_the_report_tells_them(sweep, tmp_path):
    evaluate_runs(sweep)
    s = summarize(sweep, tmp_path)
    per_seed = {(r["variant"], r["seed"]): r for r in csv.DictReader(open(tmp_path / "per_seed.csv"))}
    for policy, variant in (("gated", "rpf_gated"), ("gated_suggested", "rpf_gated_suggested")):
        t = s["beyond_paper"]["gated_collisions"][policy]
        n = sum(round(float(per_seed[variant, seed]["collision_rate"]) * 4) for seed in ("0", "1"))
        assert t["collisions"] == len(t["records"]) == n  # one record per collision of the gated policy
        assert sum(t["plain_outcome"].values()) == n and t["fallback_acted"] <= n
        assert t["fallback_could_not_stop"] <= t["fallback_acted"] and t["inside_crossing_at_last_decision"] <= n
        assert all(r["seed"] in (0, 1) and 0 <= r["episode"] < 4 for r in t["records"])
    on_disk = json.loads((tmp_path / "summary.json").read_text())
    on_disk["beyond_paper"]["gated_collisions"]["gated"] = {
        "collisions": 2, "plain_outcome": {"goal": 1, "collision": 1, "timeout": 0}, "fallback_acted": 1,
        "fallback_could_not_stop": 1, "fallback_active_at_last_decision": 1, "inside_crossing_at_last_decision": 2,
        "records": []}
    (tmp_path / "summary.json").write_text(json.dumps(on_disk))
    claim3 = claims_report(tmp_path).splitlines()[4]
    assert ("[2: without the criterion 1 collided too, 1 reached the goal, 0 timed out; the fallback acted in 1 "
            "(its last stretch began too late to stop before the crossing in 1, still acting at the last decision "
            "in 1); the ego was inside the crossing at its last decision in 2]") in claim3


def test_results_tables_give_each_variant_in_and_out_of_distribution(sweep, tmp_path):
    evaluate_runs(sweep)
    s = summarize(sweep, tmp_path)
    lines = results_tables(tmp_path).splitlines()
    assert lines[0].startswith("| in distribution (0.3k steps, 2 seeds;") and len(lines) == 6 + 1 + 2 + 6
    assert [line.split(" | ")[0] for line in lines[2:6]] == [
        "| RPF, no criterion", "| RPF, c_v^safe = 0.2", "| RPF, suggested c_v^safe", "| DQN"]
    per_seed = {(r["variant"], r["seed"]): r for r in csv.DictReader(open(tmp_path / "per_seed.csv"))}
    dqn = [float(per_seed["dqn", seed]["collision_rate"]) for seed in ("0", "1")]
    assert f"| {np.mean(dqn):.3f} ± {np.std(dqn):.3f} ({round(sum(dqn) * 4)} in 8) |" in lines[5]
    timeouts = [float(per_seed["rpf", seed]["timeout_rate"]) for seed in ("0", "1")]
    assert lines[2].split(" | ")[3] == f"{np.mean(timeouts):.2f} ± {np.std(timeouts):.2f}"
    assert lines[7].endswith("| 10 | 20 | sum |") and lines[9].startswith("| collisions, RPF, no criterion |")
    rpf = [s["ood"]["rpf"][v]["collision_rate"] for v in ("10", "20")]
    assert lines[9] == "| collisions, RPF, no criterion | " + " | ".join(f"{x:.2f}" for x in rpf) + f" | {sum(rpf):.2f} |"
    assert lines[13].startswith("| episodes with a_safe, RPF, c_v^safe = 0.2 |") and lines[13].endswith("|  |")
    (tmp_path / "per_seed.csv").unlink()
    with pytest.raises(FileNotFoundError, match="per_seed.csv"):
        results_tables(tmp_path)


def test_claims_report_sets_other_summaries_beside_as_columns(sweep, tmp_path):
    evaluate_runs(sweep)
    summarize(sweep, tmp_path / "now")
    shutil.copytree(tmp_path / "now", tmp_path / "before")
    alone = claims_report(tmp_path / "now").splitlines()
    both = claims_report(tmp_path / "now", beside={"before": tmp_path / "before"}).splitlines()
    assert len(both) == len(alone)
    assert both[0] == alone[0] + " before (0.3k steps, 2 seeds) |" and both[1] == "|---|---|---|---|"
    for a, b in zip(alone[2:7], both[2:7]):  # the same sweep: each claim's figures twice
        assert b == a + " " + a.split(" | ", 2)[2]
    assert both[8] == "| beyond the paper | measured here | before |" and both[9] == "|---|---|---|"
    # a figure beyond the paper that the other summary lacks reads n/a
    s = json.loads((tmp_path / "before" / "summary.json").read_text())
    del s["beyond_paper"]["value_calibration"]
    (tmp_path / "before" / "summary.json").write_text(json.dumps(s))
    last = claims_report(tmp_path / "now", beside={"before": tmp_path / "before"}).splitlines()[-1]
    assert last.startswith("| value calibration") and last.endswith(" n/a |")
    (tmp_path / "before" / "summary.json").unlink()
    with pytest.raises(FileNotFoundError, match=re.escape(str(tmp_path / "before" / "summary.json"))):
        claims_report(tmp_path / "now", beside={"before": tmp_path / "before"})
