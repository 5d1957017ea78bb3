"""Reproduce the paper's experiments (Sect. IV): sweep, evaluate every final agent, summarise.

``scripts/reproduce.py`` drives the three stages:

* ``train``: the sweep ``seed=0..4 x agent=rpf,dqn`` at ``experiment=paper`` (optionally fewer steps),
  two jobs at a time with the joblib launcher; re-running the same command resumes every run from
  its checkpoint;
* ``evaluate``: :func:`~rpf_torchrl.evaluation.evaluate_agent` on each run's ``agent.pt`` (in
  distribution with and without the criterion, c_v^safe = 0.2 and the suggested value; the OOD sweep
  10..20 m/s), written as ``evaluation.json`` next to it, and on every milestone: each snapshot
  ``<run>/snapshots/<step>/agent.pt`` that ``training.snapshot_steps`` kept (:func:`find_milestones`),
  its ``evaluation.json`` beside it;
* ``summarize``: ``summary.json`` (the shape below), ``per_seed.csv``, the figures and one small
  RPF and one DQN agent under ``outputs/paper/``, and the same (without agents) for every milestone
  under ``outputs/paper/milestones/<step>/`` (:func:`summarize_milestones`).

The analyses that the claims rest on are :mod:`rpf_torchrl.analysis`, the script's other stages.

``summary.json``::

    {"scale": {"steps": N, "seeds": S},
     "in_distribution": {"rpf"|"rpf_gated"|"dqn": {
         "success_rate"|"collision_rate"|"timeout_rate"|"return"|"fallback_rate": {"mean", "std"}}},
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

from rpf_torchrl.checkpoint import refuse_links, replacing, write_replacing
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
        what = "no such folder" if not Path(folder).is_dir() else f"no runs (<agent>_seed<seed>/agent.pt){at}"
        raise ValueError(f"{what} under {folder}: run the 'train' stage first (or pass the sweep's --sweep-dir)")
    return runs


def _evaluate_folder(run: Path, *, episodes: int | None, force: bool) -> Path | None:
    """Evaluate the ``agent.pt`` in ``run`` (a run folder or a snapshot folder) into ``evaluation.json``
    beside it, unless it is already evaluated at the same step; returns the file written or ``None``."""
    net, cfg = load_agent(run)
    step = agent_step(run)
    out = run / "evaluation.json"
    if out.exists() and not force and json.loads(out.read_text()).get("step") == step:
        return None
    if episodes is not None:
        cfg.evaluation.num_episodes = episodes
    result = evaluate_agent(net, cfg)
    result["step"] = step
    write_results(result, run)
    print(f"evaluated {run} at step {step}", flush=True)
    return out


def evaluate_runs(
    folder: str | Path, *, episodes: int | None = None, force: bool = False, min_step: int | None = None,
    milestone: int | None = None, milestones: bool = True,
) -> list[Path]:
    """Evaluate every run's final agent (skipping those already evaluated at the same step, and with
    ``min_step`` those not yet at that step), then every milestone :func:`find_milestones` finds (each
    snapshot's ``evaluation.json`` beside it; ``milestones=False``: none). With ``milestone``, only the
    snapshots of that step (``ValueError`` if there are none)."""
    written = []
    if milestone is None:
        for agent, seeds in find_runs(folder, min_step=min_step).items():
            for seed, run in sorted(seeds.items()):
                if (out := _evaluate_folder(run, episodes=episodes, force=force)) is not None:
                    written.append(out)
    if milestone is not None or milestones:
        found = find_milestones(folder, milestone=milestone)
        for step, runs in found.items():
            for agent, seeds in runs.items():
                for seed, snap in sorted(seeds.items()):
                    if (out := _evaluate_folder(snap, episodes=episodes, force=force)) is not None:
                        written.append(out)
    return written


def find_milestones(folder: str | Path, *, milestone: int | None = None) -> dict[int, dict[str, dict[int, Path]]]:
    """``{step: {agent: {seed: snapshot_folder}}}`` for every ``<agent>_seed<seed>/snapshots/<step>/agent.pt``
    below ``folder`` (``training.snapshot_steps``), steps ascending; with ``milestone``, only that step, and
    ``ValueError`` if no run has a snapshot there."""
    found: dict[int, dict[str, dict[int, Path]]] = {}
    for agent, seeds in find_runs(folder).items():
        for seed, run in seeds.items():
            for snap in (run / "snapshots").glob("*/agent.pt"):
                if snap.parent.name.isdigit() and (milestone is None or int(snap.parent.name) == milestone):
                    found.setdefault(int(snap.parent.name), {}).setdefault(agent, {})[seed] = snap.parent
    if milestone is not None and not found:
        raise ValueError(f"no snapshots/{milestone}/agent.pt under {folder}: train with "
                         f"training.snapshot_steps=[{milestone}] (or pick a step that has one)")
    return {step: {a: dict(sorted(s.items())) for a, s in found[step].items()} for step in sorted(found)}


def _copy_rows_up_to(src: Path, dst: Path, step: int) -> None:
    """Copy a step-keyed CSV (``metrics.csv``, ``train_log.csv``) keeping the header and the rows up to ``step``."""
    if not src.is_file():
        return
    lines = src.read_text().splitlines(keepends=True)
    write_replacing(dst, "".join(lines[:1] + [ln for ln in lines[1:] if ln.strip() and float(ln.split(",", 1)[0]) <= step]))


def summarize_milestones(folder: str | Path, out_dir: str | Path, *, milestone: int | None = None) -> dict[int, dict[str, Any]]:
    """:func:`summarize` each milestone (every snapshot step found, or only ``milestone``) into
    ``<out_dir>/milestones/<step>/``: the snapshots' evaluations, the training curves up to that step, the
    figures; no shipped agents. A milestone whose snapshots are not all evaluated is skipped (named on
    stdout), or refused when asked for by ``milestone``."""
    import shutil
    import tempfile

    summaries = {}
    for step, runs in find_milestones(folder, milestone=milestone).items():
        evals = [snap / "evaluation.json" for seeds in runs.values() for snap in seeds.values()]
        missing = [e for e in evals if not e.is_file() or json.loads(e.read_text()).get("step") != step]
        if missing:
            if milestone is not None:
                raise FileNotFoundError(f"{missing[0]} is missing or of another step: run the 'evaluate' stage first")
            print(f"skipping milestone {step}: {missing[0]} is missing (run the 'evaluate' stage)", flush=True)
            continue
        with tempfile.TemporaryDirectory(prefix=f"milestone_{step}_") as tmp:
            for agent, seeds in runs.items():
                for seed, snap in seeds.items():
                    view = Path(tmp) / f"{agent}_seed{seed}"
                    view.mkdir()
                    for name in ("agent.pt", "evaluation.json", "evaluation.csv"):
                        if (snap / name).is_file():
                            shutil.copy(snap / name, view / name)
                    run = snap.parent.parent
                    for name in ("metrics.csv", "train_log.csv"):
                        _copy_rows_up_to(run / name, view / name, step)
            out = Path(out_dir) / "milestones" / str(step)
            summaries[step] = summarize(tmp, out)
            shutil.rmtree(out / "agents", ignore_errors=True)  # the shipped agents come with the final results only
    return summaries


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


def _read_evaluation(path: Path, agent: str) -> dict[str, Any]:
    """A run's ``evaluation.json``, checked for what :func:`summarize` reads; a missing, broken or partial
    file raises one line naming it and the stage that writes it."""
    if not path.is_file():
        raise FileNotFoundError(f"{path} is missing: run the 'evaluate' stage first")
    again = "run the 'evaluate' stage again with --force"
    try:
        e = json.loads(path.read_text())
    except (OSError, ValueError, RecursionError) as err:
        raise ValueError(f"{path} is unreadable ({type(err).__name__}): {again}") from None
    need = ["step", "in_distribution", "ood"] + (["auc", "suggested_cv_safe"] if agent == "rpf" else [])
    lacking = [k for k in need if not isinstance(e, dict) or k not in e]
    if lacking or not isinstance(e["step"], int) or not isinstance(e["in_distribution"], dict) \
            or "greedy" not in e["in_distribution"]:
        raise ValueError(f"{path} is not a complete evaluation (no {(lacking or ['in_distribution.greedy'])[0]}): "
                         f"{again}")
    return e


def summarize(folder: str | Path, out_dir: str | Path, *, min_step: int | None = None) -> dict[str, Any]:
    """Write ``summary.json``, ``per_seed.csv``, the figures and the two shipped agents to ``out_dir``
    (with ``min_step``: from the runs at that step or later only)."""
    from rpf_torchrl.plotting import plot_all

    folder, out_dir = Path(folder), Path(out_dir)
    runs = find_runs(folder, min_step=min_step)
    evals: dict[str, dict[int, dict]] = {}
    steps = []
    for agent, seeds in runs.items():
        for seed, run in seeds.items():
            evals.setdefault(agent, {})[seed] = _read_evaluation(run / "evaluation.json", agent)
            steps.append(evals[agent][seed]["step"])
    out_dir.mkdir(parents=True, exist_ok=True)  # only once every input is there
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
            k: _mean_std([m[k] for m in ind])
            for k in ("success_rate", "collision_rate", "timeout_rate", "return", "fallback_rate")
        }
        speeds = list(next(iter(seeds.values()))["ood"])
        summary["ood"][variant] = {
            v: {k: float(np.mean([e["ood"][v][policy][k] for e in seeds.values()]))
                for k in ("collision_rate", "fallback_rate", "success_rate")}
            for v in speeds
        }
        for seed, e in sorted(seeds.items()):
            m = e["in_distribution"][policy]
            per_seed_rows.append({"variant": variant, "seed": seed, "step": e["step"],
                                  "episodes": e.get("num_episodes", ""), **{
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
        situation = [e["cv_by_situation"] for e in rpf if "cv_by_situation" in e]
        if situation:  # where the ego was at the chosen action's c_v (evaluations since it exists)
            groups = [k for k, v in situation[0].items() if isinstance(v, dict)]
            summary["beyond_paper"]["cv_chosen_by_situation"] = {
                "stopped_below_mps": situation[0]["stopped_below_mps"], "top_pct": situation[0]["top_pct"],
                **{g: {k: _mean_std_defined([m[g][k] for m in situation]) for k in ("share", "cv_mean", "cv_p99", "top_share")}
                   for g in groups},
            }
        tails = [e["cv_tail"] for e in rpf if "cv_tail" in e]
        if tails:  # what makes c_v's top 1 % high: a small mean or a large spread (evaluations since it exists)
            summary["beyond_paper"]["cv_chosen_tail"] = {
                "top_pct": tails[0]["top_pct"],
                **{g: {k: _mean_std_defined([t[g][k] for t in tails]) for k in ("abs_mean_median", "std_median")}
                   for g in ("top", "rest")},
            }
        accounts = {seed: e["gated_collisions"] for seed, e in evals["rpf"].items() if "gated_collisions" in e}
        if accounts:  # each in-distribution collision of a gated policy (evaluations since it exists)
            summary["beyond_paper"]["gated_collisions"] = {
                policy: _collision_tally([dict(seed=seed, **r) for seed, a in sorted(accounts.items())
                                          for r in a.get(policy, [])])
                for policy in ("gated", "gated_suggested")
            }
    calibration = {agent: [e["value_calibration"] for e in ev.values() if "value_calibration" in e]
                   for agent, ev in evals.items()}
    if any(calibration.values()):  # overestimation check, every method (evaluations since it exists)
        summary["beyond_paper"]["value_calibration"] = {
            agent: {k: _mean_std_defined([c[k] for c in cs]) for k in ("q0_mean", "return0_mean", "share_q_above_1")}
            for agent, cs in calibration.items() if cs
        }
    # strict JSON (no NaN/Infinity), so that any JSON reader takes it: undefined values are null
    # every file is written beside itself and renamed into place (a link at its name is replaced, never followed)
    write_replacing(out_dir / "summary.json", json.dumps(_finite_or_null(summary), indent=2, allow_nan=False))
    with replacing(out_dir / "per_seed.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(per_seed_rows[0]))
        w.writeheader()
        w.writerows(per_seed_rows)
    for agent, seeds in runs.items():  # per-seed training curves
        for seed, run in seeds.items():
            write_replacing(out_dir / f"metrics_{agent}_seed{seed}.csv", (run / "metrics.csv").read_bytes())
    agents_dir = out_dir / "agents"
    refuse_links(agents_dir)
    agents_dir.mkdir(exist_ok=True)
    for agent, seeds in runs.items():  # the networks of seed 0 (or the lowest seed), small
        write_replacing(agents_dir / f"{agent}.pt", (seeds[min(seeds)] / "agent.pt").read_bytes())
    plot_all(folder, out_dir / "figures", min_step=min_step)
    return summary


def _collision_tally(records: list[dict[str, Any]]) -> dict[str, Any]:
    """Counts over :meth:`~rpf_torchrl.evaluation.Episodes.collision_account` records (with their seed)."""
    last = [r["last_fallback"] for r in records if "last_fallback" in r]
    return {
        "collisions": len(records),
        "plain_outcome": {k: sum(r.get("plain_outcome") == k for r in records) for k in ("goal", "collision", "timeout")},
        "fallback_acted": len(last),
        "fallback_could_not_stop": sum(f["could_stop"] is False for f in last),
        "fallback_active_at_last_decision": sum(f["active_at_last_decision"] for f in last),
        "inside_crossing_at_last_decision": sum((r["last_decision"]["ego_gap"] or 0.0) < 0 for r in records),
        "records": records,
    }


def steps_label(step: float) -> str:
    """A step count as the milestones, reports and READMEs label it.

    >>> steps_label(800_000), steps_label(1_350_000), steps_label(3e6)
    ('800k', '1.35M', '3M')
    """
    return f"{step / 1e6:g}M" if step >= 1e6 else f"{step / 1e3:g}k"


def _pm(d: dict[str, Any] | None, digits: int = 2) -> str:
    if not d or d.get("mean") is None:
        return "n/a"
    return f"{d['mean']:.{digits}f} ± {d['std']:.{digits}f}"


def _read_per_seed(out_dir: Path) -> dict[str, list[dict[str, str]]]:
    """``per_seed.csv`` of a summarised sweep, its rows grouped by variant."""
    per_seed: dict[str, list[dict[str, str]]] = {}
    with open(out_dir / "per_seed.csv") as f:
        for row in csv.DictReader(f):
            per_seed.setdefault(row["variant"], []).append(row)
    return per_seed


def _collision_count(rows: list[dict[str, str]]) -> str | None:
    """``"<collisions> in <episodes>"`` over a variant's per-seed rows, or ``None`` without episode counts."""
    if not rows or not all(r.get("episodes") for r in rows):
        return None
    n = sum(round(float(r["collision_rate"]) * int(r["episodes"])) for r in rows)
    return f"{n} in {sum(int(r['episodes']) for r in rows)}"


def claims_report(out_dir: str | Path, *, beside: dict[str, str | Path] | None = None) -> str:
    """The paper's five claims (Sect. IV) beside what a summarised sweep measured, as a Markdown table,
    then a second one of the figures beyond the paper (AUCs of c_v, the suggested c_v^safe against 0.2),
    from the files :func:`summarize` wrote to ``out_dir`` (``summary.json``, ``per_seed.csv``,
    ``metrics_<agent>_seed<s>.csv``). Figures only: whether each claim is reproduced is for the reader.

    ``beside``: ``{label: folder}`` of other summarised sweeps (e.g. an earlier run of the sweep), each one
    more column of both tables, headed by its label and scale; the rows are ``out_dir``'s (a figure beyond the
    paper that another folder lacks reads ``n/a`` there).

    Raises ``FileNotFoundError`` naming a missing file, ``ValueError`` if a summary lacks RPF or DQN.
    """
    scale, rows, beyond_rows = _claim_rows(out_dir)
    others = []  # (label, scale, the five claims' figures, {what: figure} beyond the paper), one per column
    for label, folder in (beside or {}).items():
        o_scale, o_rows, o_beyond = _claim_rows(folder)
        others.append((label, o_scale, [measured for _, _, measured in o_rows], dict(o_beyond)))
    head = (f"| # | the paper (Sect. IV) | measured here ({scale}) |"
            + "".join(f" {label} ({o_scale}) |" for label, o_scale, _, _ in others)
            + "\n|---|---|---|" + "---|" * len(others) + "\n")
    table = head + "".join(f"| {n} | {claim} | {measured} |" + "".join(f" {o[2][i]} |" for o in others) + "\n"
                           for i, (n, claim, measured) in enumerate(rows))
    beyond_head = ("\n| beyond the paper | measured here |" + "".join(f" {o[0]} |" for o in others)
                   + "\n|---|---|" + "---|" * len(others) + "\n")
    return table + beyond_head + "".join(
        f"| {what} | {measured} |" + "".join(f" {o[3].get(what, 'n/a')} |" for o in others) + "\n"
        for what, measured in beyond_rows)


def _claim_rows(out_dir: str | Path) -> tuple[str, list[tuple[str, str, str]], list[tuple[str, str]]]:
    """:func:`claims_report`'s figures for one summarised sweep: its scale label, the five claims' rows
    ``(number, claim, measured)`` and the rows beyond the paper ``(what, measured)``."""
    out_dir = Path(out_dir)
    summary = json.loads((out_dir / "summary.json").read_text())
    seeds = summary["scale"]["seeds_per_agent"]
    if not {"rpf", "dqn"} <= set(seeds):
        raise ValueError(f"{out_dir / 'summary.json'} holds {sorted(seeds)}: the claims need rpf and dqn")
    per_seed = _read_per_seed(out_dir)
    curves = {}
    for agent in ("rpf", "dqn"):
        for seed in seeds[agent]:
            with open(out_dir / f"metrics_{agent}_seed{seed}.csv") as f:
                curves[agent, seed] = [(int(r["step"]), float(r["eval/success_rate"]), float(r["eval/return"]))
                                       for r in csv.DictReader(f)]
    ind, ood, beyond = summary["in_distribution"], summary["ood"], summary["beyond_paper"]
    steps = summary["scale"]["steps"]

    def first_success(agent: str) -> str:
        firsts = [next((steps_label(st) for st, sr, _ in curves[agent, s] if sr >= 0.9), "never") for s in seeds[agent]]
        return ", ".join(firsts)

    def late_return(agent: str) -> str:
        means = [np.mean([r for st, _, r in curves[agent, s] if st >= steps / 2]) for s in seeds[agent]]
        return _pm(_mean_std(means))

    def collisions(variant: str) -> str:
        return _collision_count(per_seed.get(variant, [])) or "n/a"

    def ood_sum(variant: str) -> float:
        return sum(v["collision_rate"] for v in ood.get(variant, {}).values())

    rpf_cv = sorted(per_seed["rpf"], key=lambda r: int(r["seed"]))
    motion = beyond.get("cv_chosen_by_ego_motion", {})
    top = next((k for k in motion if k.startswith("top")), None)
    none, gated = ood_sum("rpf"), ood_sum("rpf_gated")
    change = f" ({100 * (gated - none) / none:+.0f}%)" if none else ""
    fallback = ", ".join(f"{v} m/s {x['fallback_rate']:.2f}" for v, x in ood.get("rpf_gated", {}).items())

    def account(policy: str) -> str:
        t = beyond.get("gated_collisions", {}).get(policy)
        if not t or not t["collisions"]:
            return ""
        p = t["plain_outcome"]
        return (f" [{t['collisions']}: without the criterion {p['collision']} collided too, {p['goal']} reached "
                f"the goal, {p['timeout']} timed out; the fallback acted in {t['fallback_acted']} (its last "
                f"stretch began too late to stop before the crossing in {t['fallback_could_not_stop']}, still "
                f"acting at the last decision in {t['fallback_active_at_last_decision']}); the ego was inside "
                f"the crossing at its last decision in {t['inside_crossing_at_last_decision']}]")

    rows = [
        ("1", "RPF learns faster and reaches a higher return than DQN",
         f"first test success ≥ 0.9 per seed: RPF {first_success('rpf')}; DQN {first_success('dqn')}. Mean test "
         f"return over the evaluations from {steps_label(steps / 2)} on: RPF {late_return('rpf')}, DQN "
         f"{late_return('dqn')}. Final: return {_pm(ind['rpf']['return'])} vs {_pm(ind['dqn']['return'])}, success "
         f"{_pm(ind['rpf']['success_rate'])} vs {_pm(ind['dqn']['success_rate'])}, collisions "
         f"{_pm(ind['rpf']['collision_rate'], 3)} vs {_pm(ind['dqn']['collision_rate'], 3)}, time-outs "
         f"{_pm(ind['rpf'].get('timeout_rate'))} vs {_pm(ind['dqn'].get('timeout_rate'))}"),
        ("2", "c_v of the chosen action settles near 0.04, 99th percentile near 0.15",
         f"mean {summary['cv_chosen']['mean']:.3f}, p99 {summary['cv_chosen']['p99']:.2f} (per seed "
         + ", ".join(f"{float(r['cv_mean']):.3f} / {float(r['cv_p99']):.2f}" for r in rpf_cv) + ")"
         + (f"; moving (share {_pm(motion['moving']['share'])}): {_pm(motion['moving']['cv_mean'], 3)} / "
            f"{_pm(motion['moving']['cv_p99'])}; standing (share {_pm(motion['stopped']['share'], 3)}): "
            f"{_pm(motion['stopped']['cv_mean'], 3)} / {_pm(motion['stopped']['cv_p99'])}, "
            f"share of the top 1% taken standing {_pm(motion[top])}" if motion and top else "")),
        ("3", "the criterion (c_v^safe = 0.2) removes all collisions within the training distribution",
         f"collisions in the test episodes: RPF without the criterion {collisions('rpf')}, with 0.2 "
         f"{collisions('rpf_gated')}{account('gated')}, with the suggested c_v^safe "
         f"({_pm(beyond.get('suggested_cv_safe'))}) {collisions('rpf_gated_suggested')}"
         f"{account('gated_suggested')}; DQN {collisions('dqn')}"),
        ("4", "out of distribution the criterion avoids most collisions, while DQN collides",
         f"collision rate summed over {', '.join(ood.get('rpf', {}))} m/s: RPF {none:.2f} without, {gated:.2f} with "
         f"0.2{change}, {ood_sum('rpf_gated_suggested'):.2f} with the suggested value; DQN {ood_sum('dqn'):.2f}"),
        ("5", "fallback use grows with the speed of the others",
         f"episodes with a_safe at c_v^safe = 0.2: {fallback}"),
    ]
    by_speed = beyond.get("auc_ood_vs_in_distribution_by_speed", {})
    fastest = max(ood.get("rpf_gated", {}), key=float, default=None)

    def fallback_at(variant: str, speed: str | None) -> str:
        rate = ood.get(variant, {}).get(speed, {}).get("fallback_rate")
        return "n/a" if rate is None else f"{rate:.2f}"

    beyond_rows = [
        ("ROC AUC of the per-episode maximum c_v, collision vs normal episodes (all test sets)",
         _pm(beyond.get("auc_collision_vs_normal_all_sets"))),
        ("ROC AUC, OOD vs in-distribution episodes (pooled; by speed)",
         _pm(beyond.get("auc_ood_vs_in_distribution")) + "; "
         + ", ".join(f"{v}: {_pm(x)}" for v, x in by_speed.items())),
        ("suggested c_v^safe vs 0.2: in-distribution collisions / episodes with a_safe",
         f"{_pm(beyond.get('suggested_cv_safe'))}: {collisions('rpf_gated_suggested')} / "
         f"{_pm(ind.get('rpf_gated_suggested', {}).get('fallback_rate'))} vs 0.2: {collisions('rpf_gated')} / "
         f"{_pm(ind.get('rpf_gated', {}).get('fallback_rate'))}"),
        (f"suggested vs 0.2 out of distribution: summed collisions / episodes with a_safe at {fastest} m/s",
         f"{ood_sum('rpf_gated_suggested'):.2f} / {fallback_at('rpf_gated_suggested', fastest)} vs "
         f"{gated:.2f} / {fallback_at('rpf_gated', fastest)}"),
    ]
    situation = beyond.get("cv_chosen_by_situation")
    if situation:
        groups = [g for g, v in situation.items() if isinstance(v, dict)]
        beyond_rows.append((
            f"where the ego was at the decisions: share of all / of c_v's top {situation['top_pct']:g}%, c_v mean / p99",
            "; ".join(f"{g} {_pm(situation[g]['share'])} / {_pm(situation[g]['top_share'])}, "
                      f"{_pm(situation[g]['cv_mean'], 3)} / {_pm(situation[g]['cv_p99'])}" for g in groups)))
    tail = beyond.get("cv_chosen_tail")
    if tail:
        beyond_rows.append((
            f"c_v's top {tail['top_pct']:g}% against the rest: median over decisions of the recommended action's "
            "absolute mean Q (c_v's denominator) / of its std over members (numerator)",
            f"top {_pm(tail['top']['abs_mean_median'], 3)} / {_pm(tail['top']['std_median'], 3)}; rest "
            f"{_pm(tail['rest']['abs_mean_median'], 3)} / {_pm(tail['rest']['std_median'], 3)}"))
    calibration = beyond.get("value_calibration", {})
    if calibration:
        beyond_rows.append((
            "value calibration: mean Q at the first decision vs the discounted return then got; share of decisions "
            "with mean Q above 1 (the largest possible return)",
            "; ".join(f"{agent.upper()} {_pm(c['q0_mean'])} vs {_pm(c['return0_mean'])}, {_pm(c['share_q_above_1'])}"
                      for agent, c in calibration.items())))
    return f"{steps_label(steps)} steps, {summary['scale']['seeds']} seeds", rows, beyond_rows


VARIANT_LABELS = {"rpf": "RPF, no criterion", "rpf_gated": "RPF, c_v^safe = 0.2",
                  "rpf_gated_suggested": "RPF, suggested c_v^safe", "dqn": "DQN"}


def results_tables(out_dir: str | Path) -> str:
    """The in-distribution and out-of-distribution results of a summarised sweep as two Markdown tables
    (the README's), from ``summary.json`` and ``per_seed.csv`` in ``out_dir``.

    In distribution, one row per variant (:data:`VARIANTS` present): success, collisions (mean ± std over
    the seeds, and the count over all test episodes), time-outs, return and the share of episodes with the
    fallback a_safe. Out of distribution, one column per set speed and the sum: each variant's collision
    rate, then the a_safe share of the gated variants (averaged over the seeds).

    Raises ``FileNotFoundError`` naming a missing file.
    """
    out_dir = Path(out_dir)
    summary = json.loads((out_dir / "summary.json").read_text())
    per_seed = _read_per_seed(out_dir)
    ind, ood = summary["in_distribution"], summary["ood"]
    scale = f"{steps_label(summary['scale']['steps'])} steps, {summary['scale']['seeds']} seeds"
    lines = [f"| in distribution ({scale}; the fixed test episodes) | success | collisions | time-outs | return "
             "| episodes with a_safe |", "|---|---|---|---|---|---|"]
    for variant in VARIANTS:
        if variant not in ind:
            continue
        m, tally = ind[variant], _collision_count(per_seed.get(variant, []))
        count = f" ({tally})" if tally else ""
        lines.append(f"| {VARIANT_LABELS[variant]} | {_pm(m['success_rate'])} | {_pm(m['collision_rate'], 3)}{count} | "
                     f"{_pm(m.get('timeout_rate'))} | {_pm(m['return'])} | {_pm(m.get('fallback_rate'))} |")
    speeds = list(next((v for v in ood.values() if v), {}))
    if speeds:
        lines += ["", f"| out of distribution: set speed [m/s] ({scale}) | " + " | ".join(speeds) + " | sum |",
                  "|---" * (len(speeds) + 2) + "|"]
        table_rows = [("collisions", "collision_rate", v) for v in VARIANTS] + [
            ("episodes with a_safe", "fallback_rate", v) for v in ("rpf_gated", "rpf_gated_suggested")]
        for what, key, variant in table_rows:
            if variant in ood:
                values = [ood[variant][v][key] for v in speeds]
                total = f"{sum(values):.2f}" if key == "collision_rate" else ""
                lines.append(f"| {what}, {VARIANT_LABELS[variant]} | " + " | ".join(f"{x:.2f}" for x in values)
                             + f" | {total} |")
    return "\n".join(lines) + "\n"


__all__ = ["VARIANTS", "VARIANT_LABELS", "agent_step", "claims_report", "evaluate_runs", "find_milestones", "find_runs",
           "results_tables", "steps_label", "summarize", "summarize_milestones"]
