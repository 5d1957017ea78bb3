"""scripts/plot.py and rpf_torchrl.plotting on a synthetic sweep (2 agents x 2 seeds)."""

import csv
import json
import math
import os
import re
import runpy
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from matplotlib.image import imread

from rpf_torchrl import plotting
from rpf_torchrl.plotting import load_sweep, plot_all, seed_matrix

ROOT = Path(__file__).resolve().parents[2]
SCRIPT = ROOT / "scripts" / "plot.py"
COLUMNS = ["step", "eval/return", "eval/success_rate", "eval/collision_rate", "eval/timeout_rate",
           "eval/fallback_rate", "eval/length", "eval/cv_mean", "eval/cv_p1", "eval/cv_p10", "eval/cv_p90",
           "eval/cv_p99", "eval/q0_mean", "eval/return0_mean", "eval/share_q_above_1"]
ALL = {"fig5_return_success.png", "fig6_cv.png", "fig7_cv_before_collision.png", "fig8_ood.png", "calibration.png"}


def _policy(coll, fb=0.0):
    return {"return": 0.5, "success_rate": 1 - coll, "collision_rate": coll, "timeout_rate": 0.0,
            "fallback_rate": fb, "length": 40.0, "cv_mean": 0.05, "cv_p1": 0.01, "cv_p10": 0.02,
            "cv_p90": 0.1, "cv_p99": 0.15}


def _write_run(d: Path, agent: str, seed: int, rows: int, evaluation=True, collisions=True, calibration=True):
    d.mkdir(parents=True)
    with open(d / "metrics.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(COLUMNS if calibration else COLUMNS[:-3])
        for i in range(rows):
            # known values: the mean over seeds 0, 1 is 0.1 i + 0.5 (+10 for dqn)
            ret = 0.1 * i + seed + (10 if agent == "dqn" else 0)
            cv = 0.3 / (i + 1)
            row = [50_000 * i, ret, min(1.0, 0.2 * i), 0.1, 0.0, 0.0, 40 + i, cv, cv * 0.2, cv * 0.5, cv * 1.5, cv * 2.0]
            w.writerow(row + [0.5 + 0.1 * i, 0.45, 0.02 * i] if calibration else row)
    (d / "train_log.csv").write_text("step,loss\n0,1.0\n")
    if not evaluation:
        return
    ens = agent == "rpf"
    speeds = ["10", "12.5", "15", "20"]
    ev = {
        "agent": agent,
        "cv_safe": 0.2 if ens else math.inf,
        "suggested_cv_safe": 0.17 if ens else math.inf,
        "in_distribution": {"greedy": _policy(0.02)} | ({"gated": _policy(0.0, 0.05)} if ens else {}),
        "ood": {v: {"greedy": _policy(0.01 * k + 0.01 * seed)}
                | ({"gated": _policy(0.002 * k, 0.1 * k), "gated_suggested": _policy(0.001 * k, 0.12 * k)}
                   if ens else {})
                for k, v in enumerate(speeds)},
        "cv_before_collision": [[0.02 + 0.01 * t for t in range(20)], [0.05, 0.1, 0.3]] if collisions else [],
        "cv_before_collision_ood": {"20": [[0.1, 0.5, 9.0]] if collisions else [], "10": []},  # 9 > 20·0.2: log axis
        "auc": {"collision_vs_normal": 0.9, "ood_vs_in_distribution": 0.8},
    }
    (d / "evaluation.json").write_text(json.dumps(ev, indent=2))  # writes Infinity like evaluate.py


@pytest.fixture
def sweep_dir(tmp_path):
    root = tmp_path / "sweep"
    for agent in ("rpf", "dqn"):
        for seed in (0, 1):
            # nested one level, and seed 1 of rpf has one more evaluation (still running)
            _write_run(root / "multirun" / f"{agent}_seed{seed}", agent, seed,
                       rows=5 + (agent == "rpf" and seed == 1))
    return root


def _assert_png(path: Path):
    assert path.is_file() and path.stat().st_size > 1000, path
    img = imread(path)
    assert img.ndim == 3 and img.shape[0] > 200 and img.shape[1] > 300
    assert img.std() > 0  # not a blank canvas


def test_load_sweep_reads_numbers(sweep_dir):
    sweep = load_sweep(sweep_dir)
    assert sorted(sweep) == ["dqn", "rpf"] and sorted(sweep["rpf"]) == [0, 1]
    m = sweep["rpf"][1]["metrics"]
    assert isinstance(m["step"], np.ndarray) and m["step"].size == 6
    assert sweep["dqn"][0]["evaluation"]["cv_safe"] == math.inf
    steps, ret = seed_matrix(sweep["rpf"], "eval/return")
    np.testing.assert_array_equal(steps, 50_000 * np.arange(5))  # aligned on the common steps
    assert ret.shape == (2, 5)
    np.testing.assert_allclose(ret.mean(axis=0), 0.1 * np.arange(5) + 0.5)
    _, ret_dqn = seed_matrix(sweep["dqn"], "eval/return")
    np.testing.assert_allclose(ret_dqn.mean(axis=0), 0.1 * np.arange(5) + 10.5)
    speeds, coll = plotting._ood_curve(plotting._with_evaluation(sweep["dqn"]), "greedy", "collision_rate")
    np.testing.assert_allclose(speeds, [10, 12.5, 15, 20])
    np.testing.assert_allclose(coll.mean(axis=0), 0.01 * np.arange(4) + 0.005)


def test_plot_all_makes_every_figure(sweep_dir, tmp_path, capsys):
    out = tmp_path / "figs"
    paths = plot_all(sweep_dir, out)
    assert {p.name for p in paths} == ALL and all(p.parent == out for p in paths)
    for p in paths:
        _assert_png(p)
    assert "skipped" not in capsys.readouterr().out


def test_script_with_out(sweep_dir, tmp_path, monkeypatch, capsys):
    out = tmp_path / "script_figs"
    monkeypatch.setattr(sys, "argv", [str(SCRIPT), str(sweep_dir), "--out", str(out)])
    runpy.run_path(str(SCRIPT), run_name="__main__")
    printed = capsys.readouterr().out
    for name in ALL:
        assert str(out / name) in printed
        _assert_png(out / name)


def test_script_default_out(sweep_dir):
    ns = runpy.run_path(str(SCRIPT))
    paths = ns["main"]([str(sweep_dir)])
    assert {p.name for p in paths} == ALL
    assert all(p.parent == sweep_dir / "figures" for p in paths)


def test_missing_evaluation_skips_only_those_figures(tmp_path, capsys):
    root = tmp_path / "sweep"
    for agent in ("rpf", "dqn"):
        for seed in (0, 1):
            _write_run(root / f"{agent}_seed{seed}", agent, seed, rows=4, evaluation=False)
    paths = plot_all(root, tmp_path / "figs")
    assert {p.name for p in paths} == {"fig5_return_success.png", "fig6_cv.png", "calibration.png"}
    for p in paths:
        _assert_png(p)
    printed = capsys.readouterr().out
    assert "skipped fig7_cv_before_collision.png" in printed and "skipped fig8_ood.png" in printed
    assert "evaluation.json" in printed


def test_fig7_of_an_evaluation_without_ood_traces(tmp_path):
    # evaluation.json written before the OOD traces were recorded: the in-distribution panel only
    root = tmp_path / "sweep"
    _write_run(root / "rpf_seed0", "rpf", 0, rows=3)
    epath = root / "rpf_seed0" / "evaluation.json"
    ev = json.loads(epath.read_text())
    del ev["cv_before_collision_ood"]
    epath.write_text(json.dumps(ev))
    _assert_png(plotting.plot_cv_before_collision(load_sweep(root), tmp_path / "fig7.png"))
    assert imread(tmp_path / "fig7.png").shape[0] < imread(_two_panel_fig7(tmp_path)).shape[0]
    # evaluated without OOD speeds: an empty mapping, also one panel
    ev["cv_before_collision_ood"] = {}
    epath.write_text(json.dumps(ev))
    one = plotting.plot_cv_before_collision(load_sweep(root), tmp_path / "fig7_empty.png")
    assert imread(one).shape[0] == imread(tmp_path / "fig7.png").shape[0]


def _two_panel_fig7(tmp_path) -> Path:
    root = tmp_path / "sweep2"
    _write_run(root / "rpf_seed0", "rpf", 0, rows=3)
    return plotting.plot_cv_before_collision(load_sweep(root), tmp_path / "fig7_two.png")


def test_no_collisions_and_dqn_only(tmp_path, capsys):
    root = tmp_path / "sweep"
    _write_run(root / "rpf_seed0", "rpf", 0, rows=3, collisions=False)
    p = plotting.plot_cv_before_collision(load_sweep(root), tmp_path / "fig7.png")
    _assert_png(p)
    root2 = tmp_path / "dqn_only"
    _write_run(root2 / "dqn_seed4", "dqn", 4, rows=3)
    paths = plot_all(root2, tmp_path / "figs2")
    assert {q.name for q in paths} == {"fig5_return_success.png", "fig8_ood.png", "calibration.png"}
    assert "skipped fig6_cv.png: no rpf runs" in capsys.readouterr().out


def test_metrics_without_the_calibration_columns_skip_only_that_figure(tmp_path, capsys):
    root = tmp_path / "sweep"
    for agent in ("rpf", "dqn"):
        _write_run(root / f"{agent}_seed0", agent, 0, rows=4, calibration=False)
    paths = plot_all(root, tmp_path / "figs")
    assert {p.name for p in paths} == ALL - {"calibration.png"}
    assert "skipped calibration.png: no metrics.csv has the calibration columns" in capsys.readouterr().out
    steps, q0 = seed_matrix(load_sweep(root)["rpf"], "eval/q0_mean")
    assert not steps.size and q0.shape == (0, 0)


def test_empty_folder_is_a_clear_error(tmp_path):
    empty = tmp_path / "empty"
    (empty / "not_a_run").mkdir(parents=True)
    with pytest.raises(ValueError, match="no runs in"):
        plot_all(empty, tmp_path / "figs")
    with pytest.raises(FileNotFoundError, match="does not exist"):
        load_sweep(tmp_path / "missing")
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    r = subprocess.run([sys.executable, str(SCRIPT), str(empty)], capture_output=True, text=True, env=env,
                       timeout=60)
    assert r.returncode != 0 and "no runs in" in r.stderr


@pytest.mark.parametrize("content, reason", [
    (b"\xff\xfe\x00garbage\x81" * 50, "not a readable CSV"),
    (b"loss,x\n1,2\n", "no 'step' column"),
    (b"step,eval/return\nabc,1\n", "line 2: the step is not a number"),
    (b"step,eval/return\n0,1,2,3\n", "more fields than its header"),
])
def test_a_broken_metrics_csv_is_named_with_the_reason(tmp_path, content, reason):
    run = tmp_path / "sweep" / "rpf_seed0"
    run.mkdir(parents=True)
    (run / "metrics.csv").write_bytes(content)
    with pytest.warns(UserWarning, match="broken"), pytest.raises(ValueError, match=re.escape(reason)):
        load_sweep(tmp_path / "sweep")
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    r = subprocess.run([sys.executable, str(SCRIPT), str(tmp_path / "sweep")], capture_output=True, text=True,
                       env=env, timeout=60)
    assert r.returncode != 0 and "metrics.csv: broken" in r.stderr and "no runs in" not in r.stderr


def test_a_min_step_above_every_run_says_so(sweep_dir):
    with pytest.warns(UserWarning), pytest.raises(ValueError, match=r"no usable runs .* at step 200000 < 999999"):
        load_sweep(sweep_dir, min_step=999_999)


def test_read_step_csv_reads_a_train_log_keeping_the_last_row_of_each_step(tmp_path):
    path = tmp_path / "train_log.csv"
    path.write_text("step,train/success_rate,time/steps_per_second\n"
                    "2000,0.5,100\n1000,,90\n2000,0.75,110\n")  # a resumed run re-logged step 2000
    log = plotting.read_step_csv(path)
    np.testing.assert_array_equal(log["step"], [1000, 2000])
    assert math.isnan(log["train/success_rate"][0]) and log["train/success_rate"][1] == 0.75
    np.testing.assert_array_equal(log["time/steps_per_second"], [90, 110])
