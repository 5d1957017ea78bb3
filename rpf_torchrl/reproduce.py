"""Reproduce the paper's experiments (Sect. IV): sweep, evaluate every final agent, summarise.

``scripts/reproduce.py`` drives the three stages:

* ``train``: the sweep ``seed=0..4 x agent=rpf,dqn`` at ``experiment=paper`` (optionally fewer steps),
  two jobs at a time with the joblib launcher; re-running the same command resumes every run from
  its checkpoint;
* ``evaluate``: :func:`~rpf_torchrl.evaluation.evaluate_agent` on each run's ``agent.pt`` (in
  distribution with and without the criterion, c_v^safe = 0.2 and the suggested value; the OOD sweep
  10..20 m/s), written as ``evaluation.json`` next to it;
* ``summarize``: ``summary.json`` (the shape below), ``per_seed.csv``, the figures and one small
  RPF and one DQN agent under ``outputs/paper/``.

``summary.json``::

    {"scale": {"steps": N, "seeds": S},
     "in_distribution": {"rpf"|"rpf_gated"|"dqn": {"success_rate"|"collision_rate"|"return": {"mean", "std"}}},
     "cv_chosen": {"mean": x, "p99": x},
     "ood": {"rpf"|"rpf_gated"|"dqn": {"10": {"collision_rate": x, "fallback_rate": x}, ..., "20": {...}}},
     "beyond_paper": {...}}
"""

from __future__ import annotations

import csv
import json
import math
import shutil
from pathlib import Path
from typing import Any

import numpy as np

from rpf_torchrl.evaluation import evaluate_agent, load_agent, read_agent_file, write_results

#: summary variant -> (agent, policy in evaluation.json)
VARIANTS = {
    "rpf": ("rpf", "greedy"),
    "rpf_gated": ("rpf", "gated"),
    "rpf_gated_suggested": ("rpf", "gated_suggested"),
    "dqn": ("dqn", "greedy"),
}


def agent_step(run: str | Path) -> int:
    """The training step of a run's ``agent.pt`` (the latest networks it wrote)."""
    return int(read_agent_file(Path(run) / "agent.pt")["step"])


def find_runs(folder: str | Path, *, min_step: int | None = None) -> dict[str, dict[int, Path]]:
    """``{agent: {seed: run_folder}}`` for every ``<agent>_seed<seed>`` folder holding an ``agent.pt``.

    With ``min_step``, runs whose ``agent.pt`` is from an earlier step (unfinished) are left out and
    named on stdout.
    """
    runs: dict[str, dict[int, Path]] = {}
    for agent_pt in sorted(Path(folder).rglob("agent.pt")):
        name = agent_pt.parent.name
        if "_seed" not in name:
            continue
        agent, seed = name.rsplit("_seed", 1)
        if not seed.isdigit():
            continue
        if min_step is not None and (step := agent_step(agent_pt.parent)) < min_step:
            print(f"skipping {agent_pt.parent}: at step {step} < {min_step}", flush=True)
            continue
        runs.setdefault(agent, {})[int(seed)] = agent_pt.parent
    if not runs:
        at = "" if min_step is None else f" at step >= {min_step}"
        raise ValueError(f"no runs (<agent>_seed<seed>/agent.pt){at} under {folder}")
    return runs


def evaluate_runs(
    folder: str | Path, *, episodes: int | None = None, force: bool = False, min_step: int | None = None
) -> list[Path]:
    """Evaluate every run's final agent (skipping those already evaluated at the same step, and with
    ``min_step`` those not yet at that step)."""
    written = []
    for agent, seeds in find_runs(folder, min_step=min_step).items():
        for seed, run in sorted(seeds.items()):
            net, cfg = load_agent(run)
            step = agent_step(run)
            out = run / "evaluation.json"
            if out.exists() and not force and json.loads(out.read_text()).get("step") == step:
                continue
            if episodes is not None:
                cfg.evaluation.num_episodes = episodes
            result = evaluate_agent(net, cfg)
            result["step"] = step
            write_results(result, run)
            written.append(out)
            print(f"evaluated {run} at step {step}", flush=True)
    return written


def _mean_std(values: list[float]) -> dict[str, float]:
    arr = np.asarray(values, float)
    return {"mean": float(arr.mean()), "std": float(arr.std())}


def _mean_std_defined(values: list[float | None]) -> dict[str, Any]:
    """Mean/std over the seeds where a value is defined (e.g. a seed without any collision has no
    collision AUC), and how many those are."""
    defined = [v for v in values if v is not None and not math.isnan(v)]
    if not defined:
        return {"mean": None, "std": None, "seeds": 0}
    return {**_mean_std(defined), "seeds": len(defined)}


def _finite_or_null(obj: Any) -> Any:
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: _finite_or_null(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_finite_or_null(v) for v in obj]
    return obj


def summarize(folder: str | Path, out_dir: str | Path, *, min_step: int | None = None) -> dict[str, Any]:
    """Write ``summary.json``, ``per_seed.csv``, the figures and the two shipped agents to ``out_dir``
    (with ``min_step``: from the runs at that step or later only)."""
    from rpf_torchrl.plotting import plot_all

    folder, out_dir = Path(folder), Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    runs = find_runs(folder, min_step=min_step)
    evals: dict[str, dict[int, dict]] = {}
    steps = []
    for agent, seeds in runs.items():
        for seed, run in seeds.items():
            path = run / "evaluation.json"
            if not path.exists():
                raise FileNotFoundError(f"{path} is missing: run the 'evaluate' stage first")
            evals.setdefault(agent, {})[seed] = json.loads(path.read_text())
            steps.append(evals[agent][seed]["step"])
    summary: dict[str, Any] = {
        "scale": {
            "steps": int(min(steps)),
            "seeds": int(min(len(s) for s in evals.values())),
            "seeds_per_agent": {agent: sorted(seeds) for agent, seeds in evals.items()},
        },
        "in_distribution": {},
        "cv_chosen": {},
        "ood": {},
        "beyond_paper": {},
    }
    per_seed_rows = []
    for variant, (agent, policy) in VARIANTS.items():
        if agent not in evals:
            continue
        seeds = evals[agent]
        ind = [e["in_distribution"][policy] for e in seeds.values() if policy in e["in_distribution"]]
        if not ind:
            continue
        summary["in_distribution"][variant] = {
            k: _mean_std([m[k] for m in ind]) for k in ("success_rate", "collision_rate", "return", "fallback_rate")
        }
        speeds = list(next(iter(seeds.values()))["ood"])
        summary["ood"][variant] = {
            v: {k: float(np.mean([e["ood"][v][policy][k] for e in seeds.values()]))
                for k in ("collision_rate", "fallback_rate", "success_rate")}
            for v in speeds
        }
        for seed, e in sorted(seeds.items()):
            m = e["in_distribution"][policy]
            per_seed_rows.append({"variant": variant, "seed": seed, "step": e["step"], **{
                k: m[k] for k in ("return", "success_rate", "collision_rate", "timeout_rate", "fallback_rate",
                                  "cv_mean", "cv_p99")}})
    if "rpf" in evals:
        rpf = list(evals["rpf"].values())
        summary["cv_chosen"] = {
            "mean": float(np.mean([e["in_distribution"]["greedy"]["cv_mean"] for e in rpf])),
            "p99": float(np.mean([e["in_distribution"]["greedy"]["cv_p99"] for e in rpf])),
        }
        aucs = [e["auc"] for e in rpf]
        speeds = list(rpf[0]["ood"])
        summary["beyond_paper"] = {
            "suggested_cv_safe": _mean_std([e["suggested_cv_safe"] for e in rpf]),
            **{f"auc_{key}": _mean_std_defined([a.get(key) for a in aucs])
               for key in ("collision_vs_normal", "collision_vs_normal_all_sets", "ood_vs_in_distribution")},
            "auc_ood_vs_in_distribution_by_speed": {
                v: _mean_std_defined([a.get("ood_vs_in_distribution_by_speed", {}).get(v) for a in aucs])
                for v in speeds
            },
        }
        motion = [e["cv_by_ego_motion"] for e in rpf if "cv_by_ego_motion" in e]
        if motion:  # where the highest c_v of the chosen action comes from (evaluations since it exists)
            top = next(k for k in motion[0] if k.startswith("top"))
            summary["beyond_paper"]["cv_chosen_by_ego_motion"] = {
                "stopped_below_mps": motion[0]["stopped_below_mps"],
                **{group: {k: _mean_std_defined([m[group][k] for m in motion]) for k in ("share", "cv_mean", "cv_p99")}
                   for group in ("stopped", "moving")},
                top: _mean_std_defined([m[top] for m in motion]),
            }
    # strict JSON (no NaN/Infinity), so that any JSON reader takes it: undefined values are null
    (out_dir / "summary.json").write_text(json.dumps(_finite_or_null(summary), indent=2, allow_nan=False))
    with open(out_dir / "per_seed.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(per_seed_rows[0]))
        w.writeheader()
        w.writerows(per_seed_rows)
    for agent, seeds in runs.items():  # per-seed training curves
        for seed, run in seeds.items():
            shutil.copy(run / "metrics.csv", out_dir / f"metrics_{agent}_seed{seed}.csv")
    agents_dir = out_dir / "agents"
    agents_dir.mkdir(exist_ok=True)
    for agent, seeds in runs.items():  # the networks of seed 0 (or the lowest seed), small
        shutil.copy(seeds[min(seeds)] / "agent.pt", agents_dir / f"{agent}.pt")
    plot_all(folder, out_dir / "figures", min_step=min_step)
    return summary


__all__ = ["VARIANTS", "agent_step", "evaluate_runs", "find_runs", "summarize"]
