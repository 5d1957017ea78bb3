"""Smoke tests of the entry scripts: train (single run and joblib multirun), evaluate, bench dispatch."""

import json
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from rpf_torchrl.reproduce import claims_report, results_tables

ROOT = Path(__file__).resolve().parents[2]
TINY = ["training=debug", "training.total_steps=300", "evaluation.interval=300", "evaluation.num_episodes=4",
        "logger.progress_bar=false"]


def _run(args, **kw):
    proc = subprocess.run([sys.executable, *args], cwd=ROOT, capture_output=True, text=True, timeout=600, **kw)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    return proc


@pytest.fixture(scope="module")
def trained_run(tmp_path_factory):
    run_dir = tmp_path_factory.mktemp("run") / "rpf_seed1"
    proc = _run(["scripts/train.py", *TINY, "seed=1", f"hydra.run.dir={run_dir}"])
    assert "num_members: 10" in proc.stdout  # the script prints the resolved config
    return run_dir


def test_train_script_writes_a_run_folder(trained_run):
    assert (trained_run / "metrics.csv").exists()
    assert (trained_run / "agent.pt").exists()
    assert (trained_run / ".hydra" / "config.yaml").exists()


@pytest.mark.parametrize("override, message", [
    ("agent.p_add=0", "agent.p_add=0"),
    ("+agent.foo=1", "agent.foo is not a key of agent"),
])
def test_train_script_rejects_bad_values_before_training_and_leaves_no_folder(tmp_path, override, message):
    run = tmp_path / "run"
    proc = subprocess.run([sys.executable, "scripts/train.py", *TINY, override, f"hydra.run.dir={run}"],
                          cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert proc.returncode != 0
    assert f"error: {message}" in proc.stderr and "Traceback" not in proc.stderr
    assert not run.exists()


def test_train_script_refuses_a_misspelt_experiment(tmp_path):
    proc = subprocess.run([sys.executable, "scripts/train.py", "experiment=qiuck", "--cfg", "job"],
                          cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert proc.returncode != 0 and "experiment/qiuck" in proc.stderr + proc.stdout


def test_train_script_refusing_a_resume_keeps_the_folder(trained_run, tmp_path):
    run = tmp_path / "rpf_seed1"
    shutil.copytree(trained_run, run)
    proc = subprocess.run([sys.executable, "scripts/train.py", *TINY, "seed=2", f"hydra.run.dir={run}"],
                          cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert proc.returncode != 0 and "error: seed=2 differs from the checkpoint's 1" in proc.stderr
    assert (run / "metrics.csv").read_bytes() == (trained_run / "metrics.csv").read_bytes()


@pytest.mark.parametrize("args, message", [
    (["--speeds", "12", "-3"], "--speeds -3.0 must be a finite speed > 0"),
    (["--speeds", "nan"], "--speeds nan must be"),
    (["--gif-speed", "0", "--gif", "{tmp}/a.gif"], "--gif-speed=0.0 must be"),
    (["--gif-speed", "12"], "--gif-speed needs --gif"),
    (["--gif", "{tmp}/a.png"], "must name a .gif file"),
    (["--gif", "{tmp}/no/such/dir/a.gif"], "cannot write there"),
    (["--episode", "-1"], "--episode=-1 must be >= 0"),
    (["--episode", "4", "--gif", "{tmp}/a.gif"], "--episode=4 is outside the 4 test episodes"),
])
def test_evaluate_script_checks_its_arguments_before_evaluating(trained_run, tmp_path, args, message, monkeypatch):
    evaluate = _script("evaluate")
    monkeypatch.setattr(evaluate, "evaluate_agent", _not_called)
    out = tmp_path / "out"
    with pytest.raises(SystemExit, match=re.escape(message)):
        evaluate.main([str(trained_run), "--episodes", "4", "--out", str(out), *[a.format(tmp=tmp_path) for a in args]])


def _script(name):
    import importlib.util

    spec = importlib.util.spec_from_file_location(f"_script_{name}", ROOT / "scripts" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _not_called(*a, **k):  # pragma: no cover - reaching it is the failure
    raise AssertionError("the evaluation ran before the arguments were checked")


@pytest.mark.parametrize("make, message", [
    (lambda d: None, "agent.pt: no such agent file"),
    (lambda d: (d / "agent.pt").write_bytes(b""), "agent.pt is empty"),
    (lambda d: (d / "agent.pt").write_bytes(b"\x80\x02garbage" * 30), "agent.pt is not an agent file"),
])
def test_evaluate_script_names_a_bad_agent_file_in_one_line(tmp_path, make, message):
    make(tmp_path)
    with pytest.raises(SystemExit, match=re.escape(message)) as info:
        _script("evaluate").main([str(tmp_path)])
    assert "\n" not in str(info.value.code)


def test_evaluate_script_on_a_random_agent_file_exits_without_a_traceback(tmp_path):
    (tmp_path / "agent.pt").write_bytes(b"\x80\x02garbage" * 30)
    proc = subprocess.run([sys.executable, "scripts/evaluate.py", str(tmp_path)], cwd=ROOT, capture_output=True,
                          text=True, timeout=300)
    assert proc.returncode != 0 and "agent.pt is not an agent file" in proc.stderr and "Traceback" not in proc.stderr


def test_evaluate_script_on_a_tiny_run(trained_run, tmp_path):
    gif = tmp_path / "episode.gif"
    proc = _run(["scripts/evaluate.py", str(trained_run), "--episodes", "4", "--speeds", "12", "20",
                 "--gif", str(gif), "--episode", "1"])
    result = json.loads((trained_run / "evaluation.json").read_text())
    assert set(result["in_distribution"]) == {"greedy", "gated", "gated_suggested"}
    assert set(result["ood"]) == {"12", "20"}
    assert result["suggested_cv_safe"] > 0
    assert set(result["auc"]) == {"collision_vs_normal", "collision_vs_normal_all_sets", "ood_vs_in_distribution",
                                  "ood_vs_in_distribution_by_speed"}
    assert set(result["auc"]["ood_vs_in_distribution_by_speed"]) == {"12", "20"}
    assert (trained_run / "evaluation.csv").exists()
    assert gif.exists() and gif.stat().st_size > 1000
    assert "suggested c_v^safe" in proc.stdout


def test_evaluate_script_defaults_to_the_shipped_agent(tmp_path):
    # no checkpoint argument: the committed RPF agent, OOD at 10, 15, 20 m/s (a quick look)
    assert (ROOT / "outputs" / "paper" / "agents" / "rpf.pt").is_file(), "the shipped RPF agent is committed"
    proc = _run(["scripts/evaluate.py", "--episodes", "4", "--out", str(tmp_path)])
    result = json.loads((tmp_path / "evaluation.json").read_text())
    assert result["agent"] == "rpf"
    assert set(result["ood"]) == {"10", "15", "20"}
    assert "agent rpf (10 members)" in proc.stdout


def test_multirun_with_joblib_launcher(tmp_path):
    _run(["scripts/train.py", "-m", *TINY, "seed=1,2", "hydra/launcher=joblib", "hydra.launcher.n_jobs=2",
          f"hydra.sweep.dir={tmp_path}"])
    for seed in (1, 2):
        assert (tmp_path / f"rpf_seed{seed}" / "metrics.csv").exists()


def test_sequential_multirun_of_both_agents(tmp_path):
    _run(["scripts/train.py", "-m", *TINY, "seed=1", "agent=rpf,dqn", f"hydra.sweep.dir={tmp_path}"])
    for agent in ("rpf", "dqn"):
        assert (tmp_path / f"{agent}_seed1" / "metrics.csv").exists()


def test_multirun_of_populations_over_agents(tmp_path):
    # -m over another key with a population per job: each job's folder holds one run folder per seed
    _run(["scripts/train.py", "-m", *TINY, "training.seeds=[1,2]", "agent=rpf,dqn", f"hydra.sweep.dir={tmp_path}"])
    for agent in ("rpf", "dqn"):
        for seed in (1, 2):
            assert (tmp_path / f"{agent}_seeds1-2" / f"{agent}_seed{seed}" / "metrics.csv").exists()
    from rpf_torchrl.reproduce import find_runs

    assert {a: sorted(s) for a, s in find_runs(tmp_path).items()} == {"rpf": [1, 2], "dqn": [1, 2]}


def test_plot_script_on_a_tiny_run(trained_run, tmp_path):
    proc = _run(["scripts/plot.py", str(trained_run.parent), "--out", str(tmp_path)])
    assert (tmp_path / "fig5_return_success.png").stat().st_size > 1000
    assert (tmp_path / "fig6_cv.png").stat().st_size > 1000
    assert (tmp_path / "calibration.png").stat().st_size > 1000  # the trainer's metrics.csv has its columns
    assert "fig5_return_success.png" in proc.stdout


def test_a_killed_run_resumes_to_the_same_metrics(tmp_path):
    args = ["scripts/train.py", "training=debug", "training.total_steps=1000", "evaluation.interval=500",
            "evaluation.num_episodes=4", "logger.progress_bar=false", "seed=7"]
    _run([*args, f"hydra.run.dir={tmp_path / 'full'}"])
    killed = tmp_path / "killed"
    proc = subprocess.Popen([sys.executable, *args, f"hydra.run.dir={killed}"], cwd=ROOT,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 300
    while not (killed / "checkpoint" / "LATEST").exists() and time.time() < deadline:
        time.sleep(0.02)
    proc.send_signal(signal.SIGKILL)
    assert proc.wait() == -signal.SIGKILL  # it was killed mid-run, not finished
    assert "\n1000," not in (killed / "metrics.csv").read_text()
    _run([*args, f"hydra.run.dir={killed}"])  # the same command resumes
    assert (killed / "metrics.csv").read_text() == (tmp_path / "full" / "metrics.csv").read_text()


def test_bench_rejects_unknown_suite():
    proc = subprocess.run([sys.executable, "scripts/bench.py", "nope"], cwd=ROOT, capture_output=True, text=True)
    assert proc.returncode != 0 and "usage" in proc.stderr + proc.stdout


def test_reproduce_script_names_a_broken_agent_file_of_the_sweep(tmp_path):
    run = tmp_path / "sweep" / "rpf_seed0"
    run.mkdir(parents=True)
    (run / "agent.pt").write_bytes(b"")
    with pytest.raises(SystemExit, match=re.escape(f"{run / 'agent.pt'} is empty")):
        _script("reproduce").main(["evaluate", "--sweep-dir", str(tmp_path / "sweep"), "--min-step", "5"])


def test_reproduce_report_writes_claims_md_or_names_the_missing_file(tmp_path, capsys):
    with pytest.raises(SystemExit, match=re.escape(str(tmp_path / "summary.json"))):
        _script("reproduce").main(["report", "--out", str(tmp_path)])
    shipped = ROOT / "outputs" / "paper"
    for name in ["summary.json", "per_seed.csv", *(p.name for p in shipped.glob("metrics_*_seed*.csv"))]:
        shutil.copy(shipped / name, tmp_path / name)
    _script("reproduce").main(["report", "--out", str(tmp_path)])
    table = (tmp_path / "claims.md").read_text()
    assert table == capsys.readouterr().out
    claims = claims_report(tmp_path)
    # the five claims under a header, a blank line, then the seven rows beyond the paper under theirs (the shipped
    # summary has the situation, tail and calibration figures that older summaries lack)
    assert claims.count("\n") == 2 + 5 + 1 + 2 + 7 and table == claims + "\n" + results_tables(tmp_path)
    assert "| where the ego was at the decisions" in claims and "| value calibration:" in claims
    assert "RPF learns faster" in table and "fallback use grows" in table
    assert "\n| in distribution (" in table and "\n| out of distribution: set speed" in table  # results_tables
    # --beside LABEL=FOLDER: another summary as one more column; a spec that is not LABEL=FOLDER is refused
    _script("reproduce").main(["report", "--out", str(tmp_path), "--beside", f"again={tmp_path}"])
    assert (tmp_path / "claims.md").read_text().splitlines()[0].endswith(" again (3M steps, 5 seeds) |")
    with pytest.raises(SystemExit, match=re.escape("--beside 'again' is not LABEL=FOLDER")):
        _script("reproduce").main(["report", "--out", str(tmp_path), "--beside", "again"])
    with pytest.raises(SystemExit, match="--beside again: .*nowhere: no such folder"):
        _script("reproduce").main(["report", "--out", str(tmp_path), "--beside", f"again={tmp_path / 'nowhere'}"])


def test_reproduce_train_runs_one_population_per_agent(tmp_path):
    _run(["scripts/reproduce.py", "train", "--sweep-dir", str(tmp_path), "--steps", "300", "--seeds", "0,1",
          "--agents", "dqn", "--jobs", "1", "training.learning_starts=100", "training.replay_capacity=2000",
          "training.checkpoint_interval=100", "evaluation.interval=300", "evaluation.num_episodes=4"])
    for seed in (0, 1):
        rows = (tmp_path / "dqn_seeds0-1" / f"dqn_seed{seed}" / "metrics.csv").read_text().splitlines()
        assert [r.split(",")[0] for r in rows[1:]] == ["0", "300"]
