"""The analyses that the README's claims rest on, on any sweep folder (``scripts/reproduce.py <stage>``).

Each analysis is a function that returns plain data (JSON-able dicts and lists) and a ``format_*``
function that turns it into the text the stage prints. They read what training and
``reproduce.py evaluate`` wrote; none needs a path of a particular machine.

============== ======================================= =============================================
stage          function                                reads
============== ======================================= =============================================
calibration    :func:`value_calibration`               agent files (plays the fixed test episodes)
waits          :func:`waits`                           agent files (plays them, with two probes)
replay         :func:`replay_composition`              each run's latest checkpoint (replay memory)
thresholds     :func:`threshold_sweep`                 agent files (gated at several c_v^safe)
fallback       :func:`fallback_timing`                 evaluation.json files (no simulation)
stop-rule      :func:`stop_rule`                       agent files (both rules past the stop point)
prior-spread   :func:`prior_spread`                    nothing: fresh networks on simulator states
ablation       :func:`ablation_table`                  metrics.csv / train_log.csv of labelled groups
============== ======================================= =============================================

Agent files are found by :func:`agent_files`: a file is taken as it is, a folder stands for every
``agent.pt`` below it (the runs' final agents; with ``milestone=STEP`` the snapshots
``<run>/snapshots/STEP/agent.pt`` that ``training.snapshot_steps`` wrote instead). Bad input (a path
that does not exist, a folder without agents, a non-positive threshold) raises ``FileNotFoundError``
or ``ValueError`` with a one-line message naming it.
"""

from __future__ import annotations

import io
import json
import math
import re
import statistics
from collections import Counter
from dataclasses import replace
from pathlib import Path
from typing import Any, Iterable, Sequence

import numpy as np
import torch

from rpf_torchrl.checkpoint import write_replacing
from rpf_torchrl.config import AgentConfig, NetworkConfig
from rpf_torchrl.evaluation import (
    TestSet,
    decision_hz,
    load_agent,
    read_agent_file,
    suggest_cv_safe,
)
from rpf_torchrl.envs import ACTION_NAMES, OBS_FEATURES, IntersectionConfig, IntersectionEnv
from rpf_torchrl.factory import make_network
from rpf_torchrl.layout import N_ACTIONS

#: the ego counts as standing below this speed [m/s] (the evaluation's ``cv_by_ego_motion`` uses the same)
STANDING_MPS = 1.0
SPEED = OBS_FEATURES.index("v_e")
_SEED = re.compile(r"_seed(\d+)")


# ------------------------------------------------------------------------------------------- inputs
def agent_files(paths: Iterable[str | Path], *, agent: str | None = None, milestone: int | None = None) -> list[Path]:
    """The agent files that ``paths`` stand for: a file itself; a folder every ``agent.pt`` below it,
    outside ``snapshots/`` (the runs' final agents) or, with ``milestone``, only ``snapshots/<milestone>/``.
    With ``agent`` (``"rpf"``, ``"dqn"``), only agents of that kind (by the config in the file)."""
    files: list[Path] = []
    for p in map(Path, paths):
        if p.is_file():
            found = [p]
            if agent is not None and _agent_name(p) != agent:
                raise ValueError(f"{p} holds a {_agent_name(p)} agent, not {agent}")
        elif p.is_dir():
            found = sorted(p.rglob("agent.pt"))
            if milestone is None:
                found = [f for f in found if "snapshots" not in f.relative_to(p).parts[:-1]]
            else:
                found = [f for f in found if f.parent.name == str(milestone) and f.parent.parent.name == "snapshots"]
            if agent is not None:
                found = [f for f in found if _agent_name(f) == agent]
        else:
            raise FileNotFoundError(f"{p}: no such file or folder")
        if not found:
            where = "" if milestone is None else f" in snapshots/{milestone}/"
            raise ValueError(f"no {agent + ' ' if agent else ''}agent.pt{where} under {p}")
        files += found
    return files


def _agent_name(path: Path) -> str:
    return str(read_agent_file(path)["config"]["agent"]["name"])


def run_label(path: Path) -> str:
    """A short name for an agent file: its run folder (``rpf_seed0``), ``rpf_seed0@500000`` for a snapshot,
    the file name for any other file."""
    path = Path(path)
    if path.name == "agent.pt" and path.parent.parent.name == "snapshots":
        return f"{path.parents[2].name}@{path.parent.name}"
    return path.parent.name if path.name == "agent.pt" else path.name


def _seed_of(path: Path) -> int | None:
    for part in reversed(Path(path).parts):
        m = _SEED.search(part)
        if m:
            return int(m[1])
    return None


def _test_set(cfg, episodes: int | None) -> TestSet:
    ecfg = cfg.evaluation if episodes is None else replace(cfg.evaluation, num_episodes=int(episodes))
    return TestSet(cfg.env, ecfg)


def _positive(values: Sequence[float], key: str) -> list[float]:
    values = [float(v) for v in values]
    if not values or any(not v > 0 for v in values):
        raise ValueError(f"{key} must be positive numbers, got {values}")
    return values


def _rates(e) -> dict[str, float]:
    return {"success_rate": float(e.goal.mean()), "timeout_rate": float(e.timeout.mean()),
            "collision_rate": float(e.collision.mean())}


# ---------------------------------------------------------------------------------- value calibration
def value_calibration(files: Sequence[Path], *, episodes: int | None = None) -> list[dict[str, Any]]:
    """Per agent file: the ensemble's mean Q of the chosen action at each fixed test episode's first decision
    against the discounted return the policy then got (:meth:`~rpf_torchrl.evaluation.Episodes.value_calibration`),
    the share of decisions valued above 1 (the largest return there is), Q along goal episodes k decisions before
    the goal against γ^k (:meth:`~rpf_torchrl.evaluation.Episodes.values_before_goal`), how far each member's own
    best action's Q exceeds its Q of the played one (:meth:`~rpf_torchrl.evaluation.Episodes.member_gaps`), and the
    test outcome rates."""
    rows = []
    for f in files:
        net, cfg = load_agent(f)
        e = _test_set(cfg, episodes).run(net)
        c = e.value_calibration(cfg.agent.gamma)
        rows.append({"agent": run_label(f), "path": str(f), "step": int(read_agent_file(f)["step"]),
                     "episodes": int(e.goal.size), **{k: c[k] for k in ("q0_mean", "return0_mean", "share_q_above_1")},
                     "before_goal": e.values_before_goal(cfg.agent.gamma), "excess": e.value_excess(),
                     "member_gaps": e.member_gaps(), **_rates(e)})
    return rows


def format_calibration(rows: list[dict[str, Any]]) -> str:
    lines = [f"{r['agent']} at {r['step']:,}: Q at the first decision {r['q0_mean']:.3f}, discounted return "
             f"{r['return0_mean']:.3f}, decisions with mean Q above 1 {r['share_q_above_1']:.2f}, time-outs "
             f"{r['timeout_rate']:.2f}; along goal episodes, Q k decisions before the goal (γ^k): "
             + ", ".join(f"k={k} {v['q_mean']:.3f} ({v['gamma_k']:.3f})" for k, v in r.get("before_goal", {}).items())
             + ("; Q above " + ", ".join(f"{lv} {x:.2f}" for lv, x in r["excess"]["above"].items())
                + f" of decisions (mean of those above 1 {r['excess']['mean_above_1']:.3f}, max {r['excess']['max']:.3f});"
                f" standing {r['excess']['standing_share']:.2f} of decisions, {r['excess']['standing_above_1']:.2f} of"
                f" them above 1 (moving {r['excess']['moving_above_1']:.2f})"
                + "; of all decisions above 1: the goal's own {goal_last:.3f}, the one before {goal_before_last:.3f},"
                  " the rest {other:.3f}".format(**r["excess"]["above_1_where"])
                + f" (the goal's own decisions above 1: {r['excess']['goal_last_above_1']:.2f})" if "excess" in r else "")
             + ("; members' own best action not the played one in {disagree_share:.2f} of member-decisions, its Q "
                "above theirs of the played one by {gap_mean:.4f} on average ({gap_where_disagree:.4f} where they "
                "differ)".format(**r["member_gaps"]) if "member_gaps" in r else "")
             for r in rows]
    if len(rows) > 1:
        lines.append(f"mean over {len(rows)}: Q {np.mean([r['q0_mean'] for r in rows]):.3f}, return "
                     f"{np.mean([r['return0_mean'] for r in rows]):.3f}")
    return "\n".join(lines) + "\n"


# ------------------------------------------------------------------------------------------- waits
def random_actions(eps: float, seed: int = 123):
    """An ``action_hook`` for :meth:`TestSet.run`: each decision replaced with probability ``eps`` by a
    uniformly random legal learned action (seeded)."""
    g = torch.Generator().manual_seed(seed)

    def hook(td):
        legal = td["action_mask"][..., :N_ACTIONS].float()
        rnd = torch.multinomial(legal, 1, generator=g).squeeze(-1)
        return torch.where(torch.rand(legal.shape[0], generator=g) < eps, rnd, td["action"])

    return hook


def take_way_after(n: int, speed_scale: float, standing: float = STANDING_MPS):
    """An ``action_hook``: take way for the rest of the episode once the ego has stood ``n`` decisions in a row."""
    state: dict[str, torch.Tensor] = {}

    def hook(td):
        now = td["observation"][..., SPEED] * speed_scale < standing
        count = state.get("count", torch.zeros_like(td["action"]))
        state["count"] = torch.where(now, count + 1, torch.zeros_like(count))
        state["go"] = state.get("go", torch.zeros_like(now)) | (state["count"] >= n)
        return torch.where(state["go"], torch.zeros_like(td["action"]), td["action"])

    return hook


def waits(files: Sequence[Path], *, episodes: int | None = None, last: int = 20, random_eps: float = 0.05,
          take_way_n: int = 10, standing: float = STANDING_MPS) -> dict[str, Any]:
    """Where and why the agents wait until their test episodes time out, per agent file and in total:

    * where each time-out ends (the ego's gap at its last decision: before the stop point of an occupied
      crossing, past it, or no occupied crossing ahead) and the actions of its last ``last`` decisions;
    * c_v and mean Q of the recommended action at the decisions taken standing in the episodes that time
      out, standing in the others, and moving;
    * two probes: ``random_eps`` random legal actions at test time, and taking way once the ego has stood
      ``take_way_n`` decisions in a row (``TestSet.run``'s ``action_hook``: only the played actions change).
    """
    per_agent, ends_all = [], Counter()
    for f in files:
        net, cfg = load_agent(f)
        ts = _test_set(cfg, episodes)
        e = ts.run(net)
        ends, acts = Counter(), Counter()
        for i in np.flatnonzero(e.timeout):
            acts.update(ACTION_NAMES[a] for a in e.action_TN[max(0, e.length[i] - last):e.length[i], i])
            gap = e.ego_gap_TN[e.length[i] - 1, i]
            ends["no occupied crossing ahead" if np.isnan(gap) else
                 "before the stop point" if gap > 0 else "past the stop point"] += 1
        alive = ~np.isnan(e.cv_TN)
        still = alive & (e.ego_speed_TN < standing)
        timed_out = np.broadcast_to(e.timeout[None, :], e.cv_TN.shape)
        groups = {}
        for name, sel in (("standing, time-outs", still & timed_out), ("standing, other episodes", still & ~timed_out),
                          ("moving", alive & ~still)):
            groups[name] = {"decisions": int(sel.sum()),
                            "cv_mean": float(np.mean(e.cv_TN[sel])) if sel.any() else None,
                            "q_mean": float(np.mean(e.q_mean_TN[sel])) if sel.any() else None}
        probes = {f"random_{random_eps:g}": _rates(ts.run(net, action_hook=random_actions(random_eps))),
                  f"take_way_after_{take_way_n}": _rates(ts.run(net, action_hook=take_way_after(
                      take_way_n, cfg.env.obs_speed_scale, standing)))}
        ends_all.update(ends)
        per_agent.append({"agent": run_label(f), "path": str(f), "step": int(read_agent_file(f)["step"]),
                          "episodes": int(e.goal.size), **_rates(e), "timeouts": int(e.timeout.sum()),
                          "timeout_ends": dict(ends), f"actions_last_{last}": dict(acts.most_common()),
                          "decisions": groups, "probes": probes})
    return {"agents": per_agent, "timeouts": sum(a["timeouts"] for a in per_agent), "timeout_ends": dict(ends_all)}


def format_waits(result: dict[str, Any]) -> str:
    def rates(r):
        return f"success {r['success_rate']:.2f}, time-outs {r['timeout_rate']:.2f}, collisions {r['collision_rate']:.2f}"

    lines = []
    for a in result["agents"]:
        lines.append(f"== {a['agent']} at {a['step']:,}: {rates(a)}")
        acts = next(v for k, v in a.items() if k.startswith("actions_last_"))
        lines.append(f"  time-outs end: {a['timeout_ends']}; actions of their last decisions: {acts}")
        for name, g in a["decisions"].items():
            if g["decisions"]:
                lines.append(f"  {name:25s} decisions {g['decisions']:5d}, c_v mean {g['cv_mean']:.3f}, "
                             f"mean Q {g['q_mean']:.3f}")
        for name, r in a["probes"].items():
            lines.append(f"  probe {name}: {rates(r)}")
    lines.append(f"all: {result['timeouts']} time-outs end {result['timeout_ends']}")
    return "\n".join(lines) + "\n"


# -------------------------------------------------------------------------------- replay composition
def replay_composition(paths: Iterable[str | Path], *, standing: float = STANDING_MPS) -> list[dict[str, Any]]:
    """What the replay memory of each run's latest checkpoint holds (every run with a ``checkpoint/`` below
    ``paths``): its transitions, the share from standing to standing (the ego below ``standing`` m/s before
    and after the decision), their mean reward, and the share of each action there. Only the memory's
    written rows count (a memory not yet full has unwritten rows). The speed scale is the run's own (its
    ``agent.pt``)."""
    from tensordict import TensorDict

    from rpf_torchrl.checkpoint import CheckpointStore

    rows = []
    for p in map(Path, paths):
        if not p.exists():
            raise FileNotFoundError(f"{p}: no such folder")
        roots = sorted({q.parent for q in p.rglob("LATEST") if q.parent.name == "checkpoint"})
        if not roots:
            raise ValueError(f"no checkpoint/LATEST under {p}: the replay memory is read from a run's checkpoint")
        for root in roots:
            ckpt = CheckpointStore(root).latest()
            if ckpt is None:
                raise ValueError(f"{root / 'LATEST'} names no checkpoint folder")
            storage = ckpt / "replay" / "storage"
            meta = storage / "storage_metadata.json"
            if not meta.is_file():
                raise FileNotFoundError(f"{meta}: no replay memory in this checkpoint")
            n = int(json.loads(meta.read_text())["len"])
            scale = load_agent(root.parent / "agent.pt")[1].env.obs_speed_scale
            td = TensorDict.load_memmap(storage)[:n]
            still = ((td["observation"][:, SPEED] * scale < standing)
                     & (td["next", "observation"][:, SPEED] * scale < standing))
            k = int(still.sum())
            actions = torch.bincount(td["action"][still], minlength=N_ACTIONS)[:N_ACTIONS]
            rows.append({
                "run": root.parent.name, "path": str(root.parent), "step": CheckpointStore.step_of(ckpt),
                "transitions": n, "standing_to_standing": k, "share": k / n if n else float("nan"),
                "mean_reward_there": float(td["next", "reward"].reshape(-1)[still].mean()) if k else None,
                "actions_there": {ACTION_NAMES[a]: int(c) / k if k else 0.0 for a, c in enumerate(actions.tolist())},
            })
    return rows


def format_replay(rows: list[dict[str, Any]]) -> str:
    out = []
    for r in rows:
        acts = ", ".join(f"{a} {s:.2f}" for a, s in r["actions_there"].items())
        reward = "n/a" if r["mean_reward_there"] is None else f"{r['mean_reward_there']:.4f}"
        out.append(f"{r['run']} at {r['step']:,}: {r['transitions']:,} transitions, standing -> standing "
                   f"{r['share']:.3f}, mean reward there {reward}; actions there: {acts}")
    return "\n".join(out) + "\n"


# ------------------------------------------------------------------------------------ threshold sweep
def threshold_sweep(files: Sequence[Path], cv_safes: Sequence[float] = (0.1, 0.15, 0.2, 0.25, 0.3), *,
                    episodes: int | None = None) -> dict[str, Any]:
    """In-distribution collisions of ensemble agents on the fixed test episodes without the criterion and gated
    at each of ``cv_safes``: collisions, goals, episodes with a_safe, and how the plain policy ended each
    gated collision's episode (:meth:`~rpf_torchrl.evaluation.Episodes.collision_account`); per agent and
    in total."""
    cv_safes = _positive(cv_safes, "cv_safe")
    rows = []
    for f in files:
        net, cfg = load_agent(f)
        if cfg.agent.num_members < 2:
            raise ValueError(f"{f}: a {cfg.agent.name} agent of one member has no c_v to gate on")
        ts = _test_set(cfg, episodes)
        plain = ts.run(net)
        row: dict[str, Any] = {"agent": run_label(f), "path": str(f), "step": int(read_agent_file(f)["step"]),
                               "episodes": int(plain.collision.size), "none": {"collisions": int(plain.collision.sum())}}
        for thr in cv_safes:
            e = ts.run(net, cv_safe=thr)
            acc = e.collision_account(plain, fallback_decel=cfg.env.fallback_max_decel)
            row[f"{thr:g}"] = {"collisions": int(e.collision.sum()), "goals": int(e.goal.sum()),
                               "fallback_episodes": int(e.fallback_any.sum()),
                               "plain_outcome": dict(Counter(r["plain_outcome"] for r in acc))}
        rows.append(row)
    total = {"agents": len(rows), "episodes": sum(r["episodes"] for r in rows),
             "none": {"collisions": sum(r["none"]["collisions"] for r in rows)}}
    for thr in cv_safes:
        k = f"{thr:g}"
        outcome = Counter()
        for r in rows:
            outcome.update(r[k]["plain_outcome"])
        total[k] = {key: sum(r[k][key] for r in rows) for key in ("collisions", "goals", "fallback_episodes")}
        total[k]["plain_outcome"] = dict(sorted(outcome.items()))
    return {"cv_safe": cv_safes, "rows": rows, "total": total}


def format_thresholds(result: dict[str, Any]) -> str:
    keys = [f"{t:g}" for t in result["cv_safe"]]
    lines = [f"{r['agent']} at {r['step']:,}: none {r['none']['collisions']}, "
             + ", ".join(f"{k}: {r[k]['collisions']}" for k in keys) for r in result["rows"]]
    t = result["total"]
    lines += ["", f"{t['agents']} agents, {t['episodes']} test episodes: collisions without the criterion "
              f"{t['none']['collisions']}"]
    for k in keys:
        lines.append(f"c_v^safe {k}: collisions {t[k]['collisions']} (plain policy there: {t[k]['plain_outcome']}), "
                     f"goals {t[k]['goals']}, episodes with a_safe {t[k]['fallback_episodes']}")
    return "\n".join(lines) + "\n"


# ---------------------------------------------------------------------- fallback timing (evaluations)
def evaluation_files(paths: Iterable[str | Path], *, agent: str = "rpf", milestone: int | None = None) -> list[Path]:
    """Every evaluation (``reproduce.py evaluate``'s ``evaluation.json``, or a copy such as
    ``evaluations/rpf_seed0.json``) of ``agent`` at or below ``paths``; with ``milestone``, only those of
    that step. Other JSON files are passed over."""
    found: list[Path] = []
    for p in map(Path, paths):
        if not p.exists():
            raise FileNotFoundError(f"{p}: no such file or folder")
        candidates = [p] if p.is_file() else sorted(p.rglob("*.json"))
        mine = []
        for c in candidates:
            try:
                d = json.loads(c.read_text())
            except (OSError, ValueError):
                continue
            if (isinstance(d, dict) and {"in_distribution", "num_episodes", "step"} <= set(d)
                    and d.get("agent") == agent and (milestone is None or d["step"] == milestone)):
                mine.append(c)
        if not mine:
            at = "" if milestone is None else f" at step {milestone}"
            raise ValueError(f"no {agent} evaluation (evaluation.json){at} under {p}: run the 'evaluate' stage first")
        found += mine
    return found


def warning_time(trace: Sequence[float], cv_safe: float, decision_s: float) -> float:
    """How long [s] before the collision (the trace's last decision) the chosen action's c_v has been above
    ``cv_safe``: the trailing run of such decisions, ``decision_s`` each (0: not at the last decision).

    >>> warning_time([0.1, 0.3, 0.25, 0.4], 0.2, 0.25)
    0.75
    """
    n = next((i for i, cv in enumerate(reversed(trace)) if cv <= cv_safe), len(trace))
    return n * decision_s


def fallback_timing(files: Sequence[Path], *, decision_s: float | None = None) -> dict[str, Any]:
    """The gated collisions' account from RPF evaluations (no simulation), per evaluated step and in total:

    * collisions in the fixed test episodes without the criterion, at the evaluation's c_v^safe and at the
      suggested value (per seed);
    * how the plain policy ended each episode the gated one collided in;
    * how long before each of the plain policy's collisions the chosen action's c_v was above c_v^safe
      (:func:`warning_time` on ``cv_before_collision``, capped at its 20 decisions);
    * the fallback's last stretch before each gated collision against the stopping distance: never flagged
      (no fallback), began too late to stop (v²/2a beyond the gap to the stop point), could stop; its speed,
      gap and stopping distance at the onset.

    Evaluations with the same step and the same content (a run's final evaluation and its snapshot's) count once.
    """
    decision_s = 1.0 / decision_hz(IntersectionConfig()) if decision_s is None else float(decision_s)
    seen, by_step = set(), {}
    for f in files:
        d = json.loads(Path(f).read_text())
        key = (d["step"], json.dumps(d["in_distribution"], sort_keys=True), json.dumps(d.get("gated_collisions"), sort_keys=True))
        if key in seen:
            continue
        seen.add(key)
        by_step.setdefault(int(d["step"]), []).append((_seed_of(Path(f)), Path(f), d))
    steps, all_records = [], {"gated": [], "gated_suggested": []}
    totals = Counter()
    all_warned: list[float] = []
    for step in sorted(by_step):
        runs = sorted(by_step[step], key=lambda r: (r[0] is None, r[0] if r[0] is not None else 0, str(r[1])))
        row: dict[str, Any] = {"step": step, "evaluations": len(runs), "episodes": sum(d["num_episodes"] for _, _, d in runs),
                               "seeds": [s for s, _, _ in runs], "collisions": {}}
        for policy in ("greedy", "gated", "gated_suggested"):
            per = [round(d["in_distribution"][policy]["collision_rate"] * d["num_episodes"])
                   if policy in d["in_distribution"] else 0 for _, _, d in runs]
            row["collisions"][policy] = {"total": sum(per), "per_evaluation": per}
            totals[policy] += sum(per)
        cv_safe = {float(d["cv_safe"]) for _, _, d in runs}
        warned = sorted(warning_time(tr, float(d["cv_safe"]), decision_s)
                        for _, _, d in runs for tr in d.get("cv_before_collision", []))
        row["warning_s"] = warned
        all_warned += warned
        row["cv_safe"] = sorted(cv_safe)
        for policy in ("gated", "gated_suggested"):
            recs = [dict(seed=s, step=step, **r) for s, _, d in runs for r in d.get("gated_collisions", {}).get(policy, [])]
            all_records[policy] += recs
            row[policy] = _fallback_tally(recs)
        steps.append(row)
    return {"decision_s": decision_s, "steps": steps,
            "total": {"collisions": dict(totals), "warning_s_median": statistics.median(all_warned) if all_warned else None,
                      "plain_collisions": len(all_warned), "never_warned": sum(w == 0 for w in all_warned),
                      "warned_1.5s_or_more": sum(w >= 1.5 for w in all_warned),
                      **{p: _fallback_tally(r) for p, r in all_records.items()}}}


#: a fallback whose last stretch began below this speed [m/s] began creeping at the stop line, not at speed
CREEP_MPS = 5.0


def _fallback_tally(records: list[dict[str, Any]], *, creep: float = CREEP_MPS) -> dict[str, Any]:
    """Counts over :meth:`~rpf_torchrl.evaluation.Episodes.collision_account` records: the plain policy's
    outcome; never flagged (no fallback); the fallback's last stretch begun at speed (>= ``creep`` m/s) too late
    to stop before the stop point (v²/2a beyond the gap), with the ranges of its speed, gap and stopping
    distance there; begun creeping (below ``creep``), and of those how many could have stopped."""
    onset = [r["last_fallback"] for r in records if "last_fallback" in r]

    def span(key: str, sel: list[dict]) -> list[float] | None:
        vals = [x[key] for x in sel if x.get(key) is not None]
        return [min(vals), max(vals)] if vals else None

    fast = [o for o in onset if o["ego_speed"] >= creep]
    late = [o for o in fast if o["could_stop"] is False]
    slow = [o for o in onset if o["ego_speed"] < creep]
    return {
        "collisions": len(records),
        "plain_outcome": dict(sorted(Counter(r.get("plain_outcome", "unknown") for r in records).items())),
        "never_flagged": len(records) - len(onset),
        "fallback_could_not_stop": sum(o["could_stop"] is False for o in onset),
        "fallback_could_stop": sum(o["could_stop"] is True for o in onset),
        "fallback_no_crossing_ahead": sum(o["could_stop"] is None for o in onset),
        "fallback_active_at_last_decision": sum(bool(o["active_at_last_decision"]) for o in onset),
        "creep_mps": creep,
        "at_speed_too_late": len(late),
        "at_speed_too_late_onset": {"ego_speed": span("ego_speed", late), "ego_gap": span("ego_gap", late),
                                    "stopping_distance": span("stopping_distance", late)},
        "at_speed_could_stop": len(fast) - len(late),
        "creeping": len(slow),
        "creeping_could_stop": sum(o["could_stop"] is True for o in slow),
        "records": records,
    }


def format_fallback(result: dict[str, Any]) -> str:
    lines = []
    for r in result["steps"]:
        c = r["collisions"]
        cells = ", ".join(f"{name} {c[p]['total']} {c[p]['per_evaluation']}"
                          for p, name in (("greedy", "none"), ("gated", "gated"), ("gated_suggested", "suggested")))
        g = r["gated"]
        lines.append(f"{r['step']:,} ({r['evaluations']} evaluations, {r['episodes']} episodes; c_v^safe "
                     f"{'/'.join(f'{x:g}' for x in r['cv_safe'])}): {cells}; gated: the plain policy in those episodes "
                     f"{g['plain_outcome']}, never flagged {g['never_flagged']}, the fallback at speed too late to "
                     f"stop {g['at_speed_too_late']}, creeping {g['creeping']}; the plain policy's "
                     f"collisions: c_v above c_v^safe for the last {', '.join(f'{w:g}' for w in r['warning_s'])} s")
    t = result["total"]
    g = t["gated"]
    med = "n/a" if t["warning_s_median"] is None else f"{t['warning_s_median']:g}"
    lines.append(f"all: collisions {t['collisions']}; gated: the plain policy in those episodes {g['plain_outcome']}; "
                 f"the plain policy's {t['plain_collisions']} collisions: c_v above c_v^safe for the last {med} s "
                 f"(median), never in {t['never_warned']}, 1.5 s or more in {t['warned_1.5s_or_more']}")
    for policy in ("gated", "gated_suggested"):
        g = t[policy]
        o = g["at_speed_too_late_onset"]

        def rng(x, unit):
            return "n/a" if x is None else f"{x[0]:.1f} to {x[1]:.1f} {unit}"

        lines.append(f"{policy}: {g['collisions']} collisions; never flagged {g['never_flagged']}; the fallback's last "
                     f"stretch began at speed (>= {g['creep_mps']:g} m/s) inside its stopping distance in "
                     f"{g['at_speed_too_late']} (at {rng(o['ego_speed'], 'm/s')}, {rng(o['ego_gap'], 'm')} before the "
                     f"stop point, needing {rng(o['stopping_distance'], 'm')}), at speed with room to stop in "
                     f"{g['at_speed_could_stop']}, creeping at the stop line in {g['creeping']} (room to stop in "
                     f"{g['creeping_could_stop']}); still acting at the last decision in "
                     f"{g['fallback_active_at_last_decision']}")
    return "\n".join(lines) + "\n"


# -------------------------------------------------------------------------------- the stop-point rule
def stop_rule(files: Sequence[Path], *, rules: Sequence[str] = ("drive_on", "brake"),
              episodes: int | None = None) -> dict[str, Any]:
    """What the paper-silent rule past the stop point (``env.give_way_past_stop``) does to gated agents: the
    fixed test episodes under each rule without the criterion, at the agent's c_v^safe and at its suggested
    value (computed as ``evaluate`` does), with each gated collision told."""
    rows = {}
    for f in files:
        net, cfg = load_agent(f)
        if cfg.agent.num_members < 2:
            raise ValueError(f"{f}: a {cfg.agent.name} agent of one member has no c_v to gate on")
        row: dict[str, Any] = {"step": int(read_agent_file(f)["step"]), "path": str(f)}
        for rule in rules:
            ts = TestSet(replace(cfg.env, give_way_past_stop=rule), _test_set(cfg, episodes).eval_cfg)
            plain = ts.run(net)
            if rule == rules[0]:
                row["suggested_cv_safe"] = suggest_cv_safe(plain.cv_values(), margin=cfg.evaluation.suggest_margin)
            for name, thr in (("greedy", math.inf), ("gated", cfg.agent.cv_safe), ("gated_suggested", row["suggested_cv_safe"])):
                e = plain if name == "greedy" else ts.run(net, cv_safe=thr)
                row[f"{rule}/{name}"] = {
                    "collisions": int(e.collision.sum()), "goals": int(e.goal.sum()),
                    "fallback_episodes": int(e.fallback_any.sum()), "episodes": int(e.goal.size),
                    "account": [] if name == "greedy" else e.collision_account(plain, fallback_decel=cfg.env.fallback_max_decel),
                }
        rows[run_label(f)] = row
    return rows


def format_stop_rule(rows: dict[str, Any]) -> str:
    keys = [k for k in next(iter(rows.values())) if "/" in k]
    lines = [f"{name}: " + ", ".join(f"{k} {r[k]['collisions']}/{r[k]['goals']}" for k in keys)
             + " (collisions/goals)" for name, r in rows.items()]
    for k in keys:
        lines.append(f"{k:26s} collisions {sum(r[k]['collisions'] for r in rows.values()):3d}, goals "
                     f"{sum(r[k]['goals'] for r in rows.values()):3d}, episodes with a_safe "
                     f"{sum(r[k]['fallback_episodes'] for r in rows.values()):3d} (of "
                     f"{sum(r[k]['episodes'] for r in rows.values())})")
    return "\n".join(lines) + "\n"


# ---------------------------------------------------------------------------------------- prior spread
def simulator_states(num_envs: int = 1000, decisions: int = 10, *, seed: int = 7,
                     env_cfg: IntersectionConfig | None = None) -> torch.Tensor:
    """``num_envs × decisions`` observations of the simulator under uniformly random legal actions (seeded)."""
    if num_envs < 1 or decisions < 1:
        raise ValueError(f"num_envs={num_envs} and decisions={decisions} must be >= 1")
    env = IntersectionEnv(env_cfg or IntersectionConfig(), batch_size=[num_envs], seed=seed)
    g = torch.Generator().manual_seed(seed)
    td = env.reset()
    obs = []
    for _ in range(decisions):
        obs.append(td["observation"].clone())
        td["action"] = torch.multinomial(td["action_mask"][..., :N_ACTIONS].float(), 1, generator=g).squeeze(-1)
        _, td = env.step_and_maybe_reset(td)
    return torch.cat(obs)


def prior_spread(inits: Sequence[str] = ("keras", "xavier_normal", "torch"), *, seeds: Sequence[int] = (0, 1, 2),
                 num_envs: int = 1000, decisions: int = 10, num_members: int = 10,
                 prior_scale: float = 1.0) -> dict[str, Any]:
    """The prior's spread over the members: the std over the ``num_members`` members of p(s, a) (without β),
    averaged over ``num_envs × decisions`` simulator states and the actions, for each network init and each
    seed (the network built as training builds it: :func:`~rpf_torchrl.factory.make_network` with that seed)."""
    agents = {init: AgentConfig(num_members=num_members, prior_scale=prior_scale,
                                network=NetworkConfig(init=init))  # an unknown init is refused here, naming the key
              for init in inits}
    obs = simulator_states(num_envs, decisions)
    out: dict[str, Any] = {"states": int(obs.shape[0]), "num_members": num_members, "seeds": list(seeds), "spread": {}}
    for init, agent in agents.items():
        vals = []
        for s in seeds:
            p = make_network(agent, seed=int(s)).prior_values(obs)  # [N, K, A]
            vals.append(float(p.std(dim=1, unbiased=False).mean()))
        out["spread"][init] = vals
    return out


def format_prior_spread(result: dict[str, Any]) -> str:
    return "".join(f"{init}: std over {result['num_members']} members of p(s, a), mean over {result['states']} states "
                   f"and the actions, seeds {result['seeds']}: {[round(v, 3) for v in vals]}\n"
                   for init, vals in result["spread"].items())


# --------------------------------------------------------------------------------------------- ablation
def parse_groups(specs: Sequence[str], *, what: str = "group") -> dict[str, Path]:
    """``["label=folder", ...]`` → ``{label: folder}``; a spec without ``=`` or a missing folder is refused
    (the message names the option as ``what``)."""
    groups: dict[str, Path] = {}
    for spec in specs:
        label, sep, folder = spec.partition("=")
        if not sep or not label or not folder:
            raise ValueError(f"{what} {spec!r} is not LABEL=FOLDER")
        if not Path(folder).is_dir():
            raise FileNotFoundError(f"{what} {label}: {folder}: no such folder")
        groups[label] = Path(folder)
    if not groups:
        raise ValueError("no groups: give LABEL=FOLDER (one agent's runs per folder)")
    return groups


def ablation_table(groups: dict[str, Path], *, steps: Sequence[int] = (500_000, 750_000, 1_000_000),
                   train_window: tuple[int, int] | None = None) -> dict[str, Any]:
    """Test time-outs, success and return of several training groups side by side (mean and std over each
    group's seeds, and over the seeds every group has), from each run's ``metrics.csv`` (evaluations on the
    fixed test episodes), and the share of training episodes timed out over ``train_window`` (``train_log.csv``;
    default: the last fifth up to the last step), and c_v of the chosen action at the last step."""
    from rpf_torchrl.plotting import load_sweep, read_step_csv, seed_matrix

    steps = [int(s) for s in steps]
    lo, hi = train_window or (int(steps[-1] * 0.8), steps[-1])
    loaded, agents = {}, {}
    for label, folder in groups.items():
        sweep = load_sweep(folder)
        if len(sweep) != 1:
            raise ValueError(f"group {label}: {folder} holds runs of {sorted(sweep)}, not of one agent")
        (agents[label], loaded[label]), = sweep.items()
    common = sorted(set.intersection(*(set(r) for r in loaded.values())))

    def stat(values) -> dict[str, float] | None:
        v = np.asarray(values, float).ravel()
        return None if v.size == 0 or not np.isfinite(v).all() else {"mean": float(v.mean()), "std": float(v.std())}

    def at(sub, column, step):
        st, values = seed_matrix(sub, column)
        return stat(values[:, st == step]) if step in st else None

    def train_timeouts(path: Path) -> float:
        log = read_step_csv(path / "train_log.csv") if (path / "train_log.csv").is_file() else {}
        if not log:
            return float("nan")
        keep = (log["step"] > lo) & (log["step"] <= hi) & np.isfinite(log["train/success_rate"])
        if not keep.any() or log["step"][keep][-1] < hi:
            return float("nan")
        return float(np.mean(1 - log["train/success_rate"][keep] - log["train/collision_rate"][keep]))

    rows = []
    for label, runs in loaded.items():
        for seeds in [sorted(runs)] + ([common] if sorted(runs) != common else []):
            sub = {s: runs[s] for s in seeds}
            row = {"group": label, "agent": agents[label], "seeds": seeds,
                   "timeout_rate": {s: at(sub, "eval/timeout_rate", s) for s in steps},
                   "success_rate": at(sub, "eval/success_rate", steps[-1]),
                   "return": at(sub, "eval/return", steps[-1]),
                   "train_timeouts": stat([train_timeouts(r["path"]) for r in sub.values()])}
            if agents[label] != "dqn":
                row["cv_mean"], row["cv_p99"] = at(sub, "eval/cv_mean", steps[-1]), at(sub, "eval/cv_p99", steps[-1])
            rows.append(row)
    return {"steps": steps, "train_window": [lo, hi], "rows": rows}


def _label_k(step: int) -> str:
    return f"{step // 1000}k"


def format_ablation(result: dict[str, Any]) -> str:
    steps, (lo, hi) = result["steps"], result["train_window"]

    def pm(d, digits=2):
        return "—" if d is None else f"{d['mean']:.{digits}f} ± {d['std']:.{digits}f}"

    last = _label_k(steps[-1])
    lines = ["| group | seeds | " + " | ".join(f"test time-outs at {_label_k(s)}" for s in steps)
             + f" | test success at {last} | test return at {last} | training episodes timed out, "
             f"{_label_k(lo)}–{_label_k(hi)} | c_v of the chosen action at {last}: mean / p99 |",
             "|---" * (6 + len(steps)) + "|"]
    for r in result["rows"]:
        cells = [pm(r["timeout_rate"][s]) for s in steps] + [pm(r["success_rate"]), pm(r["return"]), pm(r["train_timeouts"])]
        cells.append("—" if "cv_mean" not in r or r["cv_mean"] is None else f"{pm(r['cv_mean'], 3)} / {pm(r['cv_p99'])}")
        lines.append(f"| {r['group']} | {','.join(map(str, r['seeds']))} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def plot_ablation(groups: dict[str, Path], path: str | Path, *, until: int) -> None:
    """The test time-out rate against the training step, mean ± std over each group's seeds, up to ``until``."""
    from matplotlib.figure import Figure  # no pyplot: no global matplotlib state is touched

    from rpf_torchrl.plotting import load_sweep, seed_matrix

    fig = Figure(figsize=(7, 4.2))
    ax = fig.subplots()
    for label, folder in groups.items():
        (_, runs), = load_sweep(folder).items()
        steps, values = seed_matrix(runs, "eval/timeout_rate")
        keep = steps <= until
        mean, std = values[:, keep].mean(0), values[:, keep].std(0)
        ax.plot(steps[keep] / 1e6, mean, label=f"{label} ({values.shape[0]} seeds)")
        ax.fill_between(steps[keep] / 1e6, mean - std, mean + std, alpha=0.2)
    ax.set_xlabel("training steps [million]")
    ax.set_ylabel("test episodes timed out")
    ax.set_ylim(0, 1)
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    buffer = io.BytesIO()
    fig.savefig(buffer, dpi=120, format=Path(path).suffix.lstrip(".") or "png")
    write_replacing(path, buffer.getvalue())  # never through a link, never half-written


# ------------------------------------------------------------------------------------ the CLI's stages
#: stage name -> one line of help (scripts/reproduce.py)
STAGES = {
    "calibration": "Q at the first decision vs the discounted return got, per agent (value overestimation)",
    "waits": "where the time-outs end, c_v and Q standing, and two probes of the policy",
    "replay": "share of standing -> standing transitions in each run's checkpointed replay memory",
    "thresholds": "gated collisions at several c_v^safe (--cv-safe)",
    "fallback": "the gated collisions' account from the evaluations: warning time, fallback vs stopping distance",
    "stop-rule": "gated collisions under both rules past the stop point (env.give_way_past_stop)",
    "prior-spread": "std over members of the prior on simulator states, per init (--inits)",
    "ablation": "test time-outs of labelled groups side by side (--group LABEL=FOLDER; writes --json's folder figure)",
}


def run_stage(stage: str, paths: Sequence[str | Path], *, agent: str | None = None, milestone: int | None = None,
              episodes: int | None = None, cv_safe: Sequence[float] = (0.1, 0.15, 0.2, 0.25, 0.3),
              inits: Sequence[str] = ("keras", "xavier_normal", "torch"), groups: Sequence[str] = (),
              steps: Sequence[int] = (500_000, 750_000, 1_000_000), num_states: int = 10_000,
              figure: str | Path | None = None) -> tuple[Any, str]:
    """Run one analysis stage on ``paths``; returns ``(data, text)``."""
    if stage == "calibration":
        data = value_calibration(agent_files(paths, agent=agent, milestone=milestone), episodes=episodes)
        return data, format_calibration(data)
    if stage == "waits":
        data = waits(agent_files(paths, agent=agent or "rpf", milestone=milestone), episodes=episodes)
        return data, format_waits(data)
    if stage == "replay":
        data = replay_composition(paths)
        return data, format_replay(data)
    if stage == "thresholds":
        cv_safe = _positive(cv_safe, "--cv-safe")
        data = threshold_sweep(agent_files(paths, agent=agent or "rpf", milestone=milestone), cv_safe, episodes=episodes)
        return data, format_thresholds(data)
    if stage == "fallback":
        data = fallback_timing(evaluation_files(paths, agent=agent or "rpf", milestone=milestone))
        return data, format_fallback(data)
    if stage == "stop-rule":
        data = stop_rule(agent_files(paths, agent=agent or "rpf", milestone=milestone), episodes=episodes)
        return data, format_stop_rule(data)
    if stage == "prior-spread":
        if num_states < 10 or num_states % 10:
            raise ValueError(f"--num-states={num_states} must be a positive multiple of 10 (environments x 10 decisions)")
        data = prior_spread(inits, num_envs=num_states // 10, decisions=10)
        return data, format_prior_spread(data)
    if stage == "ablation":
        parsed = parse_groups(groups)
        data = ablation_table(parsed, steps=steps)
        if figure is not None:
            plot_ablation(parsed, figure, until=int(max(steps) * 1.5))
        return data, format_ablation(data)
    raise ValueError(f"unknown stage {stage!r} (known: {', '.join(STAGES)})")


__all__ = [
    "STAGES", "ablation_table", "agent_files", "evaluation_files", "fallback_timing", "format_ablation",
    "format_calibration", "format_fallback", "format_prior_spread", "format_replay", "format_stop_rule",
    "format_thresholds", "format_waits", "parse_groups", "plot_ablation", "prior_spread", "random_actions",
    "replay_composition", "run_label", "run_stage", "simulator_states", "stop_rule", "take_way_after",
    "threshold_sweep", "value_calibration", "waits", "warning_time",
]
