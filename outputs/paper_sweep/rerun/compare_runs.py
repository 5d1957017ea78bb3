"""Run 1 of the paper sweep beside its rerun on the replacement machine, step by step (issue 14).

Both are `experiment=paper` at the same commit with the same seeds; the machines' BLAS kernels differ in the
last bits, so the rerun is a second draw of the same experiment. For each method and each step every seed
of both runs has evaluated (every 100k steps), the fixed 100 test episodes' return, success and time-out
rate, mean ± std over seeds 0–4, and the largest difference between a seed's two runs.

    OMP_NUM_THREADS=1 python outputs/paper_sweep/rerun/compare_runs.py outputs/paper_sweep/rerun/progress

reads run 1's `metrics_<agent>_seed<s>.csv` from `outputs/paper_sweep/3M/` (DQN, to 3M) and
`outputs/paper_sweep/2M/` (RPF, to 2M), the rerun's from the folder given (the same file names), and prints
a markdown table.
"""
import sys
from pathlib import Path

import numpy as np

from rpf_torchrl.plotting import read_step_csv

HERE = Path(__file__).resolve().parent
RUN1 = {"rpf": HERE.parent / "2M", "dqn": HERE.parent / "3M"}
SEEDS = range(5)
COLUMNS = (("eval/return", "return"), ("eval/success_rate", "success"), ("eval/timeout_rate", "time-outs"))


def load(folder: Path, agent: str) -> dict[int, dict[str, np.ndarray]]:
    runs = {}
    for s in SEEDS:
        f = folder / f"metrics_{agent}_seed{s}.csv"
        if f.exists():
            runs[s] = read_step_csv(f)
    return runs


def at(run: dict[str, np.ndarray], step: int, key: str) -> float:
    hit = run["step"] == step
    return float(run[key][hit][0]) if hit.any() else np.nan


def main(rerun_folder: str) -> str:
    rows = ["| method | step | " + " | ".join(f"{name}: run 1 | {name}: rerun" for _, name in COLUMNS)
            + " | largest per-seed difference in return |",
            "|---" * (3 + 2 * len(COLUMNS)) + "|"]
    for agent in ("rpf", "dqn"):
        one, two = load(RUN1[agent], agent), load(Path(rerun_folder), agent)
        if sorted(one) != list(SEEDS) or sorted(two) != list(SEEDS):
            continue
        last = min(min(r["step"].max() for r in one.values()), min(r["step"].max() for r in two.values()))
        for step in range(100_000, int(last) + 1, 100_000):
            cells = []
            for key, _ in COLUMNS:
                for runs in (one, two):
                    v = np.array([at(runs[s], step, key) for s in SEEDS])
                    cells.append(f"{v.mean():.2f} ± {v.std():.2f}")
            diff = max(abs(at(one[s], step, "eval/return") - at(two[s], step, "eval/return")) for s in SEEDS)
            rows.append(f"| {agent.upper()} | {step // 1000}k | " + " | ".join(cells) + f" | {diff:.2f} |")
    return "\n".join(rows)


if __name__ == "__main__":
    if len(sys.argv) != 2:
        raise SystemExit(__doc__)
    print(main(sys.argv[1]))
