"""Fault injection: a real training process SIGKILLed at chosen file-system operations (inside checkpoint
writes, pointer replacement, clean-up of old versions, log restoration, metrics writes), resumed by the same
command each time, ends with the same metrics and logs, byte for byte, as a run that was never killed."""

import os
import signal
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
KILLER = Path(__file__).resolve().parent / "kill_at.py"
ARGS = ["training=debug", "training.total_steps=400", "training.checkpoint_interval=100", "evaluation.interval=100",
        "evaluation.num_episodes=4", "logger.log_interval=50", "logger.progress_bar=false", "seed=7"]

#: (substring of the event, n): each process of the chain dies just before its n-th matching event
CHAIN = [
    ("prefetch.pkl", 2),                      # inside the build of the 2nd version (no manifest yet)
    ("logs/scalars", 4),                      # while the resumed run rewrites the logger's CSV files
    ("checkpoint/LATEST", 1),                 # a version renamed into place, the pointer not yet replaced
    (".trash-", 5),                           # half-way through deleting a replaced version
    ("metrics.csv", 3),                       # while writing metrics.csv
    (".trash-step_000000000200", 8),          # deep inside the deletion of an old version
]


def _run(run_dir: Path, kill: tuple[str, int] | None):
    substring, n = kill or ("", 0)
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    return subprocess.run([sys.executable, str(KILLER), substring, str(n), "--", *ARGS, f"hydra.run.dir={run_dir}"],
                          cwd=ROOT, capture_output=True, text=True, timeout=300, env=env)


def _logs(run_dir: Path) -> dict[str, str]:
    root = run_dir / "logs" / "scalars"
    return {p.relative_to(root).as_posix(): p.read_text() for p in sorted(root.rglob("*.csv"))}


def test_sigkill_at_many_points_then_resume_is_byte_identical(tmp_path):
    ref = _run(tmp_path / "ref", None)
    assert ref.returncode == 0, ref.stderr[-3000:]
    run = tmp_path / "killed"
    for kill in CHAIN:
        proc = _run(run, kill)
        assert proc.returncode == -signal.SIGKILL, f"not killed at {kill}: rc={proc.returncode} {proc.stderr[-2000:]}"
    last = _run(run, None)
    assert last.returncode == 0, last.stderr[-3000:]
    assert (run / "metrics.csv").read_bytes() == (tmp_path / "ref" / "metrics.csv").read_bytes()
    ref_logs, logs = _logs(tmp_path / "ref"), _logs(run)
    assert set(logs) == set(ref_logs)
    for name, text in ref_logs.items():
        if name.startswith("eval/") or name.startswith("train/"):
            assert logs[name] == text, name  # the same rows, none duplicated
        else:  # time/: wall-clock values, the same steps
            assert [r.split(",")[0] for r in logs[name].splitlines()] == [r.split(",")[0] for r in text.splitlines()]
    steps = [line.split(",")[0] for line in (run / "train_log.csv").read_text().splitlines()]
    assert steps == [line.split(",")[0] for line in (tmp_path / "ref" / "train_log.csv").read_text().splitlines()]
    leftovers = [p.name for p in (run / "checkpoint").iterdir() if p.name.startswith((".tmp-", ".trash-"))]
    assert len(leftovers) <= 1 and len([p for p in (run / "checkpoint").iterdir() if p.name.startswith("step_")]) <= 2


POPULATION = ["training=debug", "training.total_steps=400", "training.checkpoint_interval=200",
              "evaluation.interval=200", "evaluation.num_episodes=4", "logger.log_interval=100",
              "logger.progress_bar=false", "training.seeds=[0,1]"]


def _run_population(run_dir: Path, kill: tuple[str, int] | None):
    substring, n = kill or ("", 0)
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    return subprocess.run([sys.executable, str(KILLER), substring, str(n), "--", *POPULATION,
                           f"hydra.run.dir={run_dir}"], cwd=ROOT, capture_output=True, text=True, timeout=300, env=env)


def test_a_population_killed_during_its_first_checkpoints_starts_again_from_step_0(tmp_path):
    # issue 33: seed 0's first checkpoint published, seed 1's not yet (killed while building it, then just
    # before publishing it): every relaunch used to refuse ("no checkpoint in .../rpf_seed1 while the
    # population's other seeds have one"); it now restarts every seed from step 0, says so in train.log,
    # and ends byte for byte as the run that was never killed
    ref = _run_population(tmp_path / "ref", None)
    assert ref.returncode == 0, ref.stderr[-3000:]
    run = tmp_path / "killed"
    for kill in (("rpf_seed1/checkpoint/.tmp-step_000000000200", 1), ("rpf_seed1/checkpoint/step_000000000200", 1)):
        proc = _run_population(run, kill)
        assert proc.returncode == -signal.SIGKILL, f"not killed at {kill}: rc={proc.returncode} {proc.stderr[-2000:]}"
        assert (run / "rpf_seed0" / "checkpoint" / "LATEST").exists()
        assert not list((run / "rpf_seed1" / "checkpoint").glob("step_*"))
    last = _run_population(run, None)
    assert last.returncode == 0, last.stderr[-3000:]
    log = (run / "train.log").read_text()
    assert "starts again from step 0" in log and "rpf_seed1" in log
    for seed in ("rpf_seed0", "rpf_seed1"):
        assert (run / seed / "metrics.csv").read_bytes() == (tmp_path / "ref" / seed / "metrics.csv").read_bytes()
        ref_logs, logs = _logs(tmp_path / "ref" / seed), _logs(run / seed)
        assert {k: v for k, v in logs.items() if not k.startswith("time/")} == \
            {k: v for k, v in ref_logs.items() if not k.startswith("time/")}
