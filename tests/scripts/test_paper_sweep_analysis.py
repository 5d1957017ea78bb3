"""The paper sweep's claim-3 analyses (outputs/paper_sweep/gated_spread.py, threshold_sweep.py) agree with the
evaluations they summarise, and reject bad input."""

import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
PAPER = ROOT / "outputs" / "paper"


def _run(args):
    return subprocess.run([sys.executable, *args], cwd=ROOT, capture_output=True, text=True, timeout=300,
                          env={**os.environ, "OMP_NUM_THREADS": "1"})


def test_gated_spread_counts_the_summary_collisions():
    proc = _run(["outputs/paper_sweep/gated_spread.py", str(PAPER / "evaluations")])
    assert proc.returncode == 0, proc.stderr
    ind = json.loads((PAPER / "summary.json").read_text())["beyond_paper"]["gated_collisions"]["gated"]
    runs = [json.loads(f.read_text()) for f in (PAPER / "evaluations").glob("rpf_seed*.json")]
    n_plain = sum(round(d["in_distribution"]["greedy"]["collision_rate"] * d["num_episodes"]) for d in runs)
    assert f"none {n_plain} " in proc.stdout and f"0.2 {ind['collisions']} " in proc.stdout
    assert f"'0.2': {ind['collisions']}" in proc.stdout.splitlines()[-1]


def test_gated_spread_names_a_folder_without_evaluations(tmp_path):
    proc = _run(["outputs/paper_sweep/gated_spread.py", str(tmp_path)])
    assert proc.returncode != 0 and f"no rpf_seed<s>.json in {tmp_path}" in proc.stderr


def test_threshold_sweep_at_the_default_threshold_matches_the_evaluation(tmp_path):
    out = tmp_path / "sweep.json"
    proc = _run(["outputs/paper_sweep/threshold_sweep.py", str(out), str(PAPER / "agents" / "rpf.pt"),
                 "--cv-safe", "0.2", "0.1"])
    assert proc.returncode == 0, proc.stderr
    (row,) = json.loads(out.read_text())
    ev = json.loads((PAPER / "evaluations" / "rpf_seed0.json").read_text())  # the shipped agent is seed 0's
    assert row["step"] == ev["step"] == 3_000_000
    n = ev["num_episodes"]
    assert row["none"]["collisions"] == round(ev["in_distribution"]["greedy"]["collision_rate"] * n)
    assert row["0.2"]["collisions"] == round(ev["in_distribution"]["gated"]["collision_rate"] * n)
    assert row["0.2"]["fallback_episodes"] == round(ev["in_distribution"]["gated"]["fallback_rate"] * n)
    assert sum(row["0.2"]["plain_outcome"].values()) == row["0.2"]["collisions"]


def test_threshold_sweep_rejects_a_non_positive_threshold(tmp_path):
    proc = _run(["outputs/paper_sweep/threshold_sweep.py", str(tmp_path / "x.json"), str(PAPER / "agents"),
                 "--cv-safe", "0"])
    assert proc.returncode == 2 and "--cv-safe must be > 0, got [0.0]" in proc.stderr
