"""The paper sweep's three runs side by side, step by step (issue 14), and how far run 3 repeats run 1 bit for bit.

All three are `experiment=paper` at the same commit (f579f4d; run 1 started at eb30fd5, the same numbers) with
the same seeds and command (`ops/sweep.sh`), each on another machine: run 1 (lost at RPF's 2.85M) and run 3
on Intel CPUs with AVX-512, run 2 (lost at RPF's 750k, DQN's 1.2M) on an AMD EPYC with AVX2, whose BLAS
kernels differ in the last bits. Prints two markdown tables:

- for each method and each 100k step every seed of run 3 has evaluated, the fixed 100 test episodes' return,
  success and time-out rate, mean ± std over seeds 0–4, as "run 1 / run 2 / run 3" ("–" where a run has no
  evaluation of every seed there);
- for each method and seed, how many of run 3's evaluations (every 50k steps, from step 0) are byte-identical
  rows of run 1's `metrics.csv`, and the first step where they differ, if any.

    OMP_NUM_THREADS=1 python outputs/paper_sweep/compare_runs.py outputs/paper_sweep/run3/progress

reads run 1's `metrics_<agent>_seed<s>.csv` from `outputs/paper_sweep/2M/` (RPF, to 2M) and
`outputs/paper_sweep/3M/` (DQN, to 3M), run 2's from `outputs/paper_sweep/run2/progress/`, run 3's from the
folder given (the same file names).
"""
import sys
from pathlib import Path

import numpy as np

from rpf_torchrl.plotting import read_step_csv, seed_matrix

HERE = Path(__file__).resolve().parent
RUN1 = {"rpf": HERE / "2M", "dqn": HERE / "3M"}
RUN2 = HERE / "run2" / "progress"
SEEDS = range(5)
COLUMNS = (("eval/return", "return"), ("eval/success_rate", "success"), ("eval/timeout_rate", "time-outs"))


def load(folder: Path, agent: str) -> dict[int, dict]:
    """``{seed: {"metrics": columns}}`` (the shape :func:`seed_matrix` reads) of the seeds with a file."""
    files = {s: folder / f"metrics_{agent}_seed{s}.csv" for s in SEEDS}
    return {s: {"metrics": read_step_csv(f)} for s, f in files.items() if f.exists()}


def cell(run: dict[int, dict], key: str, step: int) -> str:
    """Mean ± std over the seeds of ``key`` at ``step``; "–" unless every seed has evaluated there."""
    if sorted(run) != list(SEEDS):
        return "–"
    steps, values = seed_matrix(run, key)
    if step not in steps:
        return "–"
    v = values[:, steps == step].ravel()
    return f"{v.mean():.2f} ± {v.std():.2f}"


def progress_table(run3_folder: Path) -> str:
    rows = ["| method | step | " + " | ".join(f"{name}: run 1 / run 2 / run 3" for _, name in COLUMNS) + " |",
            "|---" * (2 + len(COLUMNS)) + "|"]
    for agent in ("rpf", "dqn"):
        runs = load(RUN1[agent], agent), load(RUN2, agent), load(run3_folder, agent)
        if sorted(runs[2]) != list(SEEDS):
            continue
        steps, _ = seed_matrix(runs[2], "eval/return")
        for step in (int(s) for s in steps if s > 0 and s % 100_000 == 0):
            cells = [" / ".join(cell(run, key, step) for run in runs) for key, _ in COLUMNS]
            rows.append(f"| {agent.upper()} | {step // 1000}k | " + " | ".join(cells) + " |")
    return "\n".join(rows)


def rows_by_step(path: Path) -> dict[str, str]:
    """The CSV's data lines, as text, by their first field (the step)."""
    lines = path.read_text().splitlines()[1:]
    return {line.split(",", 1)[0]: line for line in lines}


def identity_table(run3_folder: Path) -> str:
    rows = ["| method | seed | run 3's evaluations | byte-identical to run 1's | first step that differs |",
            "|---|---|---|---|---|"]
    for agent in ("rpf", "dqn"):
        for s in SEEDS:
            f1, f3 = RUN1[agent] / f"metrics_{agent}_seed{s}.csv", run3_folder / f"metrics_{agent}_seed{s}.csv"
            if not (f1.exists() and f3.exists()):
                continue
            one, three = rows_by_step(f1), rows_by_step(f3)
            common = [step for step in three if step in one]
            same = [step for step in common if one[step] == three[step]]
            differ = [step for step in common if one[step] != three[step]]
            first = f"{int(differ[0]):,}" if differ else "none"
            rows.append(f"| {agent.upper()} | {s} | {len(three)} (to {int(list(three)[-1]):,}) | "
                        f"{len(same)} of the {len(common)} run 1 has | {first} |")
    return "\n".join(rows)


def main(run3_folder: str) -> str:
    folder = Path(run3_folder)
    return progress_table(folder) + "\n\n" + identity_table(folder)


if __name__ == "__main__":
    if len(sys.argv) != 2:
        raise SystemExit(__doc__)
    print(main(sys.argv[1]))
