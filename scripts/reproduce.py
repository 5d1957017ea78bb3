"""Reproduce the paper's experiments: train the sweep, evaluate every final agent, summarise.

    python scripts/reproduce.py train --sweep-dir outputs/paper_runs [--steps 1000000] [--jobs 2] [overrides...]
    python scripts/reproduce.py evaluate --sweep-dir outputs/paper_runs [--min-step N]
    python scripts/reproduce.py summarize --sweep-dir outputs/paper_runs --out outputs/paper [--min-step N]
    python scripts/reproduce.py report --out outputs/paper     # the paper's claims beside the figures, and the results tables (claims.md)

`train` runs `scripts/train.py -m experiment=paper training.seeds=[0,1,2,3,4] agent=rpf,dqn` with the
joblib launcher: one population of the 5 seeds per agent, the two side by side (`--separate`: one job
per seed and agent instead); running it again resumes every unfinished run from its checkpoint. Each
seed's run folder is `<sweep-dir>/<agent>_seeds0-1-2-3-4/<agent>_seed<s>/` (`--separate`:
`<sweep-dir>/<agent>_seed<s>/`); `evaluate` and `summarize` find them at any depth.
"""

import argparse
import subprocess
import sys
from pathlib import Path

from rpf_torchrl.evaluation import AgentFileError
from rpf_torchrl.reproduce import claims_report, evaluate_runs, results_tables, summarize

ROOT = Path(__file__).resolve().parent.parent


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("stage", choices=["train", "evaluate", "summarize", "report"])
    p.add_argument("--sweep-dir", default="outputs/paper_runs", help="where the runs live")
    p.add_argument("--out", default="outputs/paper", help="summarize/report: where the committed results go")
    p.add_argument("--steps", type=int, default=None, help="train: steps per run (default: the paper's 3M)")
    p.add_argument("--seeds", default="0,1,2,3,4", help="train: comma-separated seeds")
    p.add_argument("--agents", default="rpf,dqn", help="train: comma-separated agents")
    p.add_argument("--jobs", type=int, default=2, help="train: parallel jobs (joblib launcher)")
    p.add_argument("--separate", action="store_true",
                   help="train: one job per seed and agent instead of one population of all seeds per agent")
    p.add_argument("--episodes", type=int, default=None, help="evaluate: test episodes (default: 100)")
    p.add_argument("--force", action="store_true", help="evaluate: redo runs already evaluated at their step")
    p.add_argument("--min-step", type=int, default=None,
                   help="evaluate/summarize: only runs at this step or later (leave unfinished runs out)")
    p.add_argument("overrides", nargs="*", help="train: extra Hydra overrides, e.g. training.num_envs=4")
    a = p.parse_intermixed_args(argv)
    if a.stage == "train":
        seeds = f"seed={a.seeds}" if a.separate else f"training.seeds=[{a.seeds}]"
        cmd = [sys.executable, str(ROOT / "scripts" / "train.py"), "-m", "experiment=paper",
               seeds, f"agent={a.agents}", "hydra/launcher=joblib", f"hydra.launcher.n_jobs={a.jobs}",
               f"hydra.sweep.dir={a.sweep_dir}", "logger.progress_bar=false"]
        if a.steps is not None:
            cmd.append(f"training.total_steps={a.steps}")
        cmd += a.overrides
        print(" ".join(cmd), flush=True)
        raise SystemExit(subprocess.call(cmd, cwd=ROOT))
    try:
        if a.stage == "evaluate":
            evaluate_runs(a.sweep_dir, episodes=a.episodes, min_step=a.min_step, force=a.force)
        elif a.stage == "report":
            try:
                table = claims_report(a.out) + "\n" + results_tables(a.out)
            except (FileNotFoundError, ValueError) as e:  # a missing or partial summary: one line naming it
                raise SystemExit(f"error: {e}") from None
            (Path(a.out) / "claims.md").write_text(table)
            print(table, end="")
        else:
            summary = summarize(a.sweep_dir, a.out, min_step=a.min_step)
            print(f"wrote {a.out}/summary.json (scale: {summary['scale']})")
    except AgentFileError as e:  # a broken agent.pt in the sweep: one line naming it
        raise SystemExit(f"error: {e}") from None


if __name__ == "__main__":
    main()
