"""Reproduce the paper's experiments: train the sweep, evaluate every final agent, summarise.

    python scripts/reproduce.py train --sweep-dir outputs/paper_runs [--steps 1000000] [--jobs 2] [overrides...]
    python scripts/reproduce.py evaluate --sweep-dir outputs/paper_runs [--min-step N]
    python scripts/reproduce.py summarize --sweep-dir outputs/paper_runs --out outputs/paper [--min-step N]
    python scripts/reproduce.py report --out outputs/paper     # the paper's claims beside the figures, and the results tables (claims.md)
    python scripts/reproduce.py report --out outputs/paper --beside "xavier_normal=<an earlier summary>"   # one more column

    # the analyses the claims rest on (rpf_torchrl.analysis), on any sweep folder, agent file or evaluations folder:
    python scripts/reproduce.py calibration  <sweep or agent files...> [--milestone STEP] [--json out.json]
    python scripts/reproduce.py waits        <sweep or agent files...> [--milestone STEP]
    python scripts/reproduce.py replay       <sweep...>                    # from each run's latest checkpoint
    python scripts/reproduce.py thresholds   <sweep or agent files...> [--cv-safe 0.1 0.15 0.2 0.25 0.3]
    python scripts/reproduce.py fallback     <folders of evaluations...> [--milestone STEP]
    python scripts/reproduce.py stop-rule    <sweep or agent files...>
    python scripts/reproduce.py prior-spread [--inits keras xavier_normal torch] [--num-states 10000]
    python scripts/reproduce.py ablation     --group "RPF=<folder>" --group "DQN=<folder>" [--at-steps ...] [--figure t.png]

Milestones: runs trained with `training.snapshot_steps=[...]` keep `<run>/snapshots/<step>/agent.pt`;
`evaluate` evaluates them too (`evaluation.json` beside each) and `summarize` writes one summary per
milestone into `<out>/milestones/<step>/`; `--milestone STEP` does only that one, `--final-only` none
(the final agents only).

`train` runs `scripts/train.py -m experiment=paper training.seeds=[0,1,2,3,4] agent=rpf,dqn` with the
joblib launcher: one population of the 5 seeds per agent, the two side by side (`--separate`: one job
per seed and agent instead); running it again resumes every unfinished run from its checkpoint. Each
seed's run folder is `<sweep-dir>/<agent>_seeds0-1-2-3-4/<agent>_seed<s>/` (`--separate`:
`<sweep-dir>/<agent>_seed<s>/`); `evaluate` and `summarize` find them at any depth.
"""

import argparse
import json
import subprocess
import sys
from pathlib import Path

from rpf_torchrl.checkpoint import RunFolderError, write_replacing
from rpf_torchrl.evaluation import AgentFileError
from rpf_torchrl.analysis import STAGES as ANALYSES
from rpf_torchrl.analysis import parse_groups, run_stage
from rpf_torchrl.reproduce import _finite_or_null, claims_report, evaluate_runs, results_tables, summarize, summarize_milestones

ROOT = Path(__file__).resolve().parent.parent


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("stage", choices=["train", "evaluate", "summarize", "report", *ANALYSES],
                   help="; ".join(f"{k}: {v}" for k, v in ANALYSES.items()))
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
    p.add_argument("--milestone", type=int, default=None,
                   help="evaluate/summarize/analyses: only the snapshots of this step (<run>/snapshots/STEP/)")
    p.add_argument("--final-only", action="store_true",
                   help="evaluate/summarize: the runs' final agents only, not the snapshots kept on the way (milestones)")
    p.add_argument("--agent", default=None, help="analyses: only agents of this kind (rpf, dqn)")
    p.add_argument("--cv-safe", type=float, nargs="+", default=[0.1, 0.15, 0.2, 0.25, 0.3], help="thresholds: c_v^safe values")
    p.add_argument("--inits", nargs="+", default=["keras", "xavier_normal", "torch"], help="prior-spread: network inits")
    p.add_argument("--num-states", type=int, default=10_000, help="prior-spread: simulator states (a multiple of 10)")
    p.add_argument("--group", action="append", default=[], help="ablation: LABEL=FOLDER (one agent's runs), repeated")
    p.add_argument("--beside", action="append", default=[],
                   help="report: LABEL=FOLDER of another summarised sweep, one more column of the claims, repeated")
    p.add_argument("--at-steps", type=int, nargs="+", default=[500_000, 750_000, 1_000_000], help="ablation: steps")
    p.add_argument("--figure", default=None, help="ablation: write the time-out curves here (png)")
    p.add_argument("--json", default=None, help="analyses: also write the full result as JSON here")
    p.add_argument("overrides", nargs="*",
                   help="train: extra Hydra overrides, e.g. training.num_envs=4; analyses: the folders or agent files "
                        "to analyse (default: --sweep-dir)")
    a = p.parse_intermixed_args(argv)
    if a.final_only and a.milestone is not None:
        p.error("--final-only (the final agents) and --milestone (one step's snapshots) exclude each other")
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
    if a.stage in ANALYSES:
        try:
            data, text = run_stage(a.stage, a.overrides or [a.sweep_dir], agent=a.agent, milestone=a.milestone,
                                   episodes=a.episodes, cv_safe=a.cv_safe, inits=a.inits, groups=a.group,
                                   steps=a.at_steps, num_states=a.num_states, figure=a.figure)
        except (FileNotFoundError, ValueError) as e:  # bad input (AgentFileError included): one line naming it
            raise SystemExit(f"error: {e}") from None
        print(text, end="")
        if a.json:
            write_replacing(a.json, json.dumps(_finite_or_null(data), indent=1, allow_nan=False) + "\n")
        return
    try:
        if a.stage == "evaluate":
            evaluate_runs(a.sweep_dir, episodes=a.episodes, min_step=a.min_step, force=a.force, milestone=a.milestone,
                          milestones=not a.final_only)
        elif a.stage == "report":
            try:
                beside = parse_groups(a.beside, what="--beside") if a.beside else None
                table = claims_report(a.out, beside=beside) + "\n" + results_tables(a.out)
            except (FileNotFoundError, ValueError) as e:  # a missing or partial summary: one line naming it
                raise SystemExit(f"error: {e}") from None
            write_replacing(Path(a.out) / "claims.md", table)
            print(table, end="")
        else:
            if a.milestone is None:
                summary = summarize(a.sweep_dir, a.out, min_step=a.min_step)
                print(f"wrote {a.out}/summary.json (scale: {summary['scale']})")
            try:
                milestones = {} if a.final_only else summarize_milestones(a.sweep_dir, a.out, milestone=a.milestone)
                for step, summary in milestones.items():
                    print(f"wrote {a.out}/milestones/{step}/summary.json (scale: {summary['scale']})")
            except (FileNotFoundError, ValueError) as e:  # an asked-for milestone missing or not evaluated
                raise SystemExit(f"error: {e}") from None
    except (AgentFileError, RunFolderError, FloatingPointError) as e:  # a broken agent.pt in the sweep, a full disk
        raise SystemExit(f"error: {e}") from None
    except (FileNotFoundError, ValueError) as e:  # an empty, unevaluated or broken sweep: the stage to run
        if a.stage in ("evaluate", "summarize"):
            raise SystemExit(f"error: {e}") from None
        raise


if __name__ == "__main__":
    main()
