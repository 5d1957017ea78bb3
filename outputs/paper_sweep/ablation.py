"""Test time-outs, success and return of several training groups, side by side (the ablation of RPF's waits).

Each group is ``label=folder``: every ``<agent>_seed<s>/metrics.csv`` below the folder (one agent per
folder; its evaluations on the fixed 100 test episodes every 50k steps) and the ``train_log.csv`` beside it.
Writes ``<out>/ablation.md`` (a table at the given steps, mean ± std over the seeds the group has, and over
the seeds every group has: test time-outs, success, return, training episodes timed out, c_v of the chosen
action) and ``<out>/timeouts.png`` (the test time-out rate against the training step).

    OMP_NUM_THREADS=1 python outputs/paper_sweep/ablation.py outputs/paper_sweep/ablation \\
        "RPF=/work/runs/paper_sweep/rpf_seeds0-1-2-3-4" "DQN=/work/runs/paper_sweep/dqn_seeds0-1-2-3-4" \\
        "RPF, egreedy=/work/runs/ablation/rpf_egreedy_seeds0-1-2" "RPF, torch init=/work/runs/ablation/rpf_torch_init_seeds0-1-2"
"""
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from rpf_torchrl.plotting import load_sweep, read_step_csv, seed_matrix  # noqa: E402

STEPS = (500_000, 750_000, 1_000_000)
TRAIN_WINDOW = (800_000, 1_000_000)  # training episodes' time-out share, over steps in (lo, hi]


def pm(x, digits=2):
    x = np.asarray(x, dtype=float)
    return "—" if x.size == 0 else f"{x.mean():.{digits}f} ± {x.std():.{digits}f}"


def train_timeouts(run_dir, lo, hi):
    """Mean over the log rows with step in (lo, hi] of 1 - success - collision of the training episodes."""
    log = read_step_csv(Path(run_dir) / "train_log.csv")
    keep = (log["step"] > lo) & (log["step"] <= hi) & np.isfinite(log["train/success_rate"])
    if not keep.any() or log["step"][keep][-1] < hi:
        return np.nan
    return float(np.mean(1 - log["train/success_rate"][keep] - log["train/collision_rate"][keep]))


out = Path(sys.argv[1])
groups, agents = {}, {}
for arg in sys.argv[2:]:
    label, folder = arg.split("=", 1)
    sweep = load_sweep(folder)
    (agent, runs), = sweep.items()  # one agent per folder
    groups[label] = runs
    agents[label] = agent
common = sorted(set.intersection(*(set(runs) for runs in groups.values())))
lines = ["| group | seeds | " + " | ".join(f"test time-outs at {s // 1000}k" for s in STEPS)
         + f" | test success at {STEPS[-1] // 1000}k | test return at {STEPS[-1] // 1000}k | training episodes "
         f"timed out, {TRAIN_WINDOW[0] // 1000}k–{TRAIN_WINDOW[1] // 1000}k | c_v of the chosen action at "
         f"{STEPS[-1] // 1000}k: mean / p99 |",
         "|---" * (6 + len(STEPS)) + "|"]
for label, runs in groups.items():
    for seeds in [sorted(runs)] + ([common] if sorted(runs) != common else []):
        sub = {s: runs[s] for s in seeds}
        steps, values = seed_matrix(sub, "eval/timeout_rate")
        cells = [pm(values[:, steps == s].ravel()) if s in steps else "—" for s in STEPS]
        for column in ("eval/success_rate", "eval/return"):
            steps, values = seed_matrix(sub, column)
            cells.append(pm(values[:, steps == STEPS[-1]].ravel()) if STEPS[-1] in steps else "—")
        tt = [train_timeouts(r["path"], *TRAIN_WINDOW) for r in sub.values()]
        cells.append(pm(tt) if all(np.isfinite(tt)) else "—")
        cv = [seed_matrix(sub, c) for c in ("eval/cv_mean", "eval/cv_p99")]
        cells.append("—" if agents[label] == "dqn" or STEPS[-1] not in cv[0][0] else  # DQN: one member, no c_v
                     " / ".join(pm(v[:, st == STEPS[-1]].ravel(), d) for (st, v), d in zip(cv, (3, 2))))
        lines.append(f"| {label} | {','.join(map(str, seeds))} | " + " | ".join(cells) + " |")
out.mkdir(parents=True, exist_ok=True)
(out / "ablation.md").write_text("\n".join(lines) + "\n")
print("\n".join(lines))

fig, ax = plt.subplots(figsize=(7, 4.2))
for label, runs in groups.items():
    steps, values = seed_matrix(runs, "eval/timeout_rate")
    keep = steps <= max(STEPS) * 1.5
    mean, std = values[:, keep].mean(0), values[:, keep].std(0)
    ax.plot(steps[keep] / 1e6, mean, label=f"{label} ({values.shape[0]} seeds)")
    ax.fill_between(steps[keep] / 1e6, mean - std, mean + std, alpha=0.2)
ax.set_xlabel("training steps [million]")
ax.set_ylabel("test episodes timed out")
ax.set_ylim(0, 1)
ax.grid(alpha=0.3)
ax.legend()
fig.tight_layout()
fig.savefig(out / "timeouts.png", dpi=120)
