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

from rpf_torchrl.plotting import read_step_csv, seed_matrix

HERE = Path(__file__).resolve().parent
RUN1 = {"rpf": HERE.parent / "2M", "dqn": HERE.parent / "3M"}
SEEDS = range(5)
COLUMNS = (("eval/return", "return"), ("eval/success_rate", "success"), ("eval/timeout_rate", "time-outs"))


def load(folder: Path, agent: str) -> dict[int, dict]:
    """``{seed: {"metrics": columns}}`` (the shape :func:`seed_matrix` reads) of the seeds with a file."""
    files = {s: folder / f"metrics_{agent}_seed{s}.csv" for s in SEEDS}
    return {s: {"metrics": read_step_csv(f)} for s, f in files.items() if f.exists()}


def main(rerun_folder: str) -> str:
    rows = ["| method | step | " + " | ".join(f"{name}: run 1 | {name}: rerun" for _, name in COLUMNS)
            + " | largest per-seed difference in return |",
            "|---" * (3 + 2 * len(COLUMNS)) + "|"]
    for agent in ("rpf", "dqn"):
        one, two = load(RUN1[agent], agent), load(Path(rerun_folder), agent)
        if sorted(one) != list(SEEDS) or sorted(two) != list(SEEDS):
            continue
        # {key: ([S, steps] run 1, [S, steps] rerun)} on the 100k steps every seed of both runs has
        tables = {key: (seed_matrix(one, key), seed_matrix(two, key)) for key, _ in COLUMNS}
        (s1, _), (s2, _) = tables["eval/return"]
        steps = [s for s in np.intersect1d(s1, s2) if s > 0 and s % 100_000 == 0]
        for step in steps:
            cells = []
            for key, _ in COLUMNS:
                for run_steps, values in tables[key]:
                    v = values[:, run_steps == step].ravel()
                    cells.append(f"{v.mean():.2f} ± {v.std():.2f}")
            (a_steps, a), (b_steps, b) = tables["eval/return"]
            diff = np.abs(a[:, a_steps == step] - b[:, b_steps == step]).max()
            rows.append(f"| {agent.upper()} | {int(step) // 1000}k | " + " | ".join(cells) + f" | {diff:.2f} |")
    return "\n".join(rows)


if __name__ == "__main__":
    if len(sys.argv) != 2:
        raise SystemExit(__doc__)
    print(main(sys.argv[1]))
