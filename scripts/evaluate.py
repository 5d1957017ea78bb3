"""Evaluate a trained agent: in distribution with and without the confidence criterion, and the
out-of-distribution sweep; writes evaluation.json / evaluation.csv next to the checkpoint.

    python scripts/evaluate.py                                  # the shipped RPF agent (outputs/paper/agents/rpf.pt),
                                                                # OOD at 10, 15, 20 m/s, into outputs/shipped_rpf/
    python scripts/evaluate.py outputs/quick/rpf_seed0          # a run folder (its agent.pt)
    python scripts/evaluate.py path/to/agent.pt --cv-safe 0.15 --speeds 10 15 20 --episodes 100
    python scripts/evaluate.py --gif episode.gif --episode 3    # also render one test episode
"""

import argparse
import json
import math
import os
from pathlib import Path

from rpf_torchrl.checkpoint import RunFolderError
from rpf_torchrl.evaluation import AgentFileError, evaluate_agent, load_agent, render_episode, write_results

ROOT = Path(__file__).resolve().parent.parent
SHIPPED = ROOT / "outputs" / "paper" / "agents" / "rpf.pt"
SHIPPED_OUT = ROOT / "outputs" / "shipped_rpf"  # not next to the shipped agent: outputs/paper is committed


def _check_writable(out: Path) -> None:
    """Refuse an output folder that cannot take evaluation.json / evaluation.csv, naming it (one line)."""
    if out.exists() and not out.is_dir():
        raise SystemExit(f"error: --out {out} is a file, not a folder: evaluation.json and evaluation.csv are "
                         "written into a folder (give a folder, e.g. --out " + str(out.parent / "eval") + ")")
    for name in ("evaluation.json", "evaluation.csv"):
        if (out / name).is_dir():
            raise SystemExit(f"error: {out / name} is a folder: cannot write the results there")
    existing = next(p for p in (out, *out.parents) if p.exists())
    if not existing.is_dir() or not os.access(existing, os.W_OK | os.X_OK):
        raise SystemExit(f"error: cannot write in {existing} (read-only or not a folder): use --out with a "
                         "writable folder")


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("checkpoint", nargs="?", default=None,
                   help="agent.pt or a run folder (default: the shipped RPF agent, OOD speeds 10 15 20 unless --speeds)")
    p.add_argument("--cv-safe", type=float, default=None, help="c_v^safe of the gated policy (default: agent's)")
    p.add_argument("--episodes", type=int, default=None, help="test episodes (default: the run's config)")
    p.add_argument("--speeds", type=float, nargs="*", default=None, help="OOD set speeds in m/s")
    p.add_argument("--out", default=None,
                   help="output folder (default: next to the checkpoint; outputs/shipped_rpf for the shipped agent)")
    p.add_argument("--gif", default=None, help="also write one test episode as a GIF here")
    p.add_argument("--episode", type=int, default=0, help="which test episode the GIF shows")
    p.add_argument("--gif-speed", type=float, default=None, help="OOD speed for the GIF episode")
    args = p.parse_args(argv)
    # every argument is checked before the (long) evaluation runs
    for v in args.speeds or []:
        if not (math.isfinite(v) and v > 0):
            raise SystemExit(f"error: --speeds {v} must be a finite speed > 0 (m/s)")
    if args.gif_speed is not None and not (math.isfinite(args.gif_speed) and args.gif_speed > 0):
        raise SystemExit(f"error: --gif-speed={args.gif_speed} must be a finite speed > 0 (m/s)")
    if args.gif_speed is not None and not args.gif:
        raise SystemExit("error: --gif-speed needs --gif")
    if args.gif:
        gif = Path(args.gif)
        if gif.suffix.lower() != ".gif":
            raise SystemExit(f"error: --gif {gif} must name a .gif file")
        if gif.is_dir() or not gif.parent.resolve().is_dir() or not os.access(gif.parent.resolve(), os.W_OK):
            raise SystemExit(f"error: --gif {gif}: cannot write there (the folder {gif.parent} must exist)")
    if args.episodes is not None and args.episodes < 1:
        raise SystemExit(f"error: --episodes={args.episodes} must be >= 1")
    if args.cv_safe is not None and not args.cv_safe > 0:
        raise SystemExit(f"error: --cv-safe={args.cv_safe} must be > 0")
    if args.episode < 0:
        raise SystemExit(f"error: --episode={args.episode} must be >= 0")

    shipped = args.checkpoint is None
    path = SHIPPED if shipped else Path(args.checkpoint)
    if shipped and args.speeds is None:
        args.speeds = [10.0, 15.0, 20.0]  # a quick look; the paper's sweep is --speeds 10 11 ... 20
    if not path.exists():
        hint = (" (no agent is shipped yet: train one with `make train` and pass outputs/quick/rpf_seed0)"
                if shipped else "")
        raise SystemExit(f"no checkpoint at {path}{hint}")
    if args.out:
        out = Path(args.out)
    elif shipped:
        out = SHIPPED_OUT
    else:
        out = path.parent if path.is_file() else path
    _check_writable(out)  # before the (long) evaluation, not after it
    try:
        net, cfg = load_agent(path)
    except AgentFileError as e:
        raise SystemExit(f"error: {e}") from None
    if args.episodes is not None:
        cfg.evaluation.num_episodes = args.episodes
    if args.gif and args.episode >= cfg.evaluation.num_episodes:
        raise SystemExit(f"error: --episode={args.episode} is outside the {cfg.evaluation.num_episodes} test "
                         f"episodes [0, {cfg.evaluation.num_episodes - 1}] (see --episodes)")
    try:
        result = evaluate_agent(net, cfg, cv_safe=args.cv_safe, ood_speeds=args.speeds)
        jpath, cpath = write_results(result, out)
    except (FloatingPointError, RunFolderError) as e:  # NaN Q-values in the test set; a full or read-only disk
        raise SystemExit(f"error: {e}") from None
    ind = result["in_distribution"]
    print(f"agent {cfg.agent.name} ({cfg.agent.num_members} members), {result['num_episodes']} test episodes")
    for name, m in ind.items():
        print(f"  in-distribution {name:16s} success {m['success_rate']:.2f}  collisions {m['collision_rate']:.2f}"
              f"  fallback {m['fallback_rate']:.2f}  return {m['return']:+.3f}")
    print(f"  c_v of the chosen action: mean {ind['greedy']['cv_mean']:.3f}, p99 {ind['greedy']['cv_p99']:.3f}"
          f" -> suggested c_v^safe {result['suggested_cv_safe']}")
    for v, row in result["ood"].items():
        print(f"  ood {v:>4s} m/s  " + "  ".join(
            f"{n}: coll {m['collision_rate']:.2f} fb {m['fallback_rate']:.2f}" for n, m in row.items()))
    print(f"  ROC AUC of max c_v: {json.dumps(result['auc'])}")
    print(f"wrote {jpath} and {cpath}")
    if args.gif:
        cv = result["cv_safe"] if math.isfinite(result["cv_safe"]) else math.inf
        render_episode(net, cfg, args.gif, episode=args.episode, cv_safe=cv, ood_speed=args.gif_speed)
        print(f"wrote {args.gif}")


if __name__ == "__main__":
    main()
