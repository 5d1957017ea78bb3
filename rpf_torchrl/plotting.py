"""The paper's result figures (Hoel, Tram, Sjöberg, ITSC 2020, Sect. IV, Fig. 5-8), and one of value
calibration, from a sweep folder.

A *sweep folder* holds one run folder per training job, named ``<agent>_seed<seed>`` (``rpf_seed0``,
``dqn_seed3``, ...), at any depth below it (``outputs/paper_runs/rpf_seed0``,
``outputs/x/multirun/rpf_seed0``): every ``metrics.csv`` found recursively marks one run. A run
folder holds

* ``metrics.csv`` — one row per evaluation during training (``step`` and the ``eval/...`` columns);
* ``evaluation.json`` (optional) — the final evaluation of :func:`rpf_torchrl.evaluation.evaluate_agent`
  (in-distribution policies, the out-of-distribution speed sweep, the c_v trace before each collision).

Figures (each function returns the path of the PNG it wrote):

* :func:`plot_return_success` — Fig. 5, episode return (solid) and success rate (dashed) over training
  steps, mean ± std over seeds, for every agent (needs ``metrics.csv``);
* :func:`plot_cv` — Fig. 6, c_v of the chosen action over training steps with the p10-p90 and p1-p99
  bands and the c_v^safe line (needs the RPF runs' ``metrics.csv``);
* :func:`plot_cv_before_collision` — Fig. 7, c_v during the decisions before each in-distribution
  collision, t=0 at the collision (needs the RPF runs' ``evaluation.json``);
* :func:`plot_ood` — Fig. 8, collision rate and fallback share against the surrounding vehicles' set
  speed (needs ``evaluation.json``);
* :func:`plot_calibration` — not the paper's: the value estimate at the first decision against the
  return got, and the share of decisions with mean Q above 1, over training steps (needs the calibration
  columns of ``metrics.csv``);
* :func:`plot_all` — every figure whose inputs exist.

Standard deviations are over seeds with ``ddof=0`` (a single seed gives a zero-width band). Runs of one
agent that were evaluated at different steps (different lengths, a run still going) are compared on
the steps they all have (:func:`seed_matrix`).

Plotting uses :class:`matplotlib.figure.Figure` with the Agg canvas directly, never ``pyplot``, so
importing this module changes no global matplotlib state.
"""

from __future__ import annotations

import csv
import json
import math
import os
import re
import warnings
from pathlib import Path
from typing import Any, Mapping

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.lines import Line2D

#: Seconds between two decisions of the agent (paper: 4 decisions per second on average).
DECISION_DT = 0.25
#: c_v^safe of the paper (Sect. IV-A), drawn in Fig. 6 when no evaluation.json gives another value.
CV_SAFE = 0.2
#: Resolution of the PNG files.
DPI = 120
#: The ``metrics.csv`` columns of :func:`plot_calibration`: the mean Q at the first decision, the return got from
#: there, the share of decisions with mean Q above 1.
CALIBRATION_COLUMNS = ("eval/q0_mean", "eval/return0_mean", "eval/share_q_above_1")

AGENT_LABELS = {"rpf": "Ensemble RPF", "dqn": "DQN"}
AGENT_COLORS = {"rpf": "tab:blue", "dqn": "tab:red"}
_RUN_NAME = re.compile(r"^(?P<agent>.+)_seed(?P<seed>\d+)$")

Run = dict[str, Any]  # {"metrics": {column: np.ndarray}, "evaluation": dict | None, "path": Path}
Sweep = dict[str, dict[int, Run]]


# ---------------------------------------------------------------------------------------------- loading


def read_step_csv(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """A run's ``metrics.csv`` or ``train_log.csv`` as ``{column: float array}``, sorted by step, one row per
    step (the last one wins: a resumed run may log a step twice); empty cells are NaN.

    Raises ``ValueError`` for a file that is not such a CSV (no ``step`` column, a step that is not a number,
    rows longer than the header).
    """
    try:
        with open(path, newline="") as f:
            rows = list(csv.DictReader(f))
    except (UnicodeDecodeError, csv.Error) as e:
        raise ValueError(f"{path} is not a readable CSV file ({type(e).__name__})") from None
    if not rows:
        return {}
    columns = list(rows[0].keys())
    if None in columns or any(None in r for r in rows):
        raise ValueError(f"{path} has rows with more fields than its header")

    def num(x: str | None) -> float:
        try:
            return float(x) if x not in (None, "") else math.nan
        except ValueError:
            return math.nan

    data = {c: np.array([num(r.get(c)) for r in rows], dtype=float) for c in columns}
    if "step" not in data:
        raise ValueError(f"{path} has no 'step' column (columns: {columns})")
    steps = data["step"]
    if not np.isfinite(steps).all():
        bad = int(np.flatnonzero(~np.isfinite(steps))[0]) + 2
        raise ValueError(f"{path} line {bad}: the step is not a number")
    # keep the last row of each step (a resumed run may re-log one), then sort by step
    _, last_rev = np.unique(steps[::-1], return_index=True)
    keep = np.sort(len(steps) - 1 - last_rev)
    keep = keep[np.argsort(steps[keep], kind="stable")]
    return {c: v[keep] for c, v in data.items()}


def load_sweep(folder: str | os.PathLike, *, min_step: int | None = None) -> Sweep:
    """Read every run below ``folder``: ``{agent: {seed: {"metrics", "evaluation", "path"}}}``.

    With ``min_step``, runs whose last evaluation is before that step (unfinished) are left out, with a
    warning naming them.

    ``metrics`` is ``{column: np.ndarray}`` (float, sorted by step); ``evaluation`` is the parsed
    ``evaluation.json`` or ``None``; ``path`` is the run folder. A folder holding ``metrics.csv`` whose
    name is not ``<agent>_seed<seed>`` is skipped with a warning, as is a second run of the same agent
    and seed (the one with more evaluation rows is kept).

    Raises ``FileNotFoundError`` if ``folder`` does not exist and ``ValueError`` if it holds no runs.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise FileNotFoundError(f"sweep folder {folder} does not exist")
    sweep: Sweep = {}
    skipped: list[str] = []

    def skip(reason: str) -> None:
        skipped.append(reason)
        warnings.warn(f"skipping {reason}", stacklevel=3)

    for mpath in sorted(folder.rglob("metrics.csv")):
        run_dir = mpath.parent
        m = _RUN_NAME.match(run_dir.name)
        if m is None:
            skip(f"{mpath}: its folder is not named <agent>_seed<seed>")
            continue
        agent, seed = m["agent"], int(m["seed"])
        try:
            metrics = read_step_csv(mpath)
        except (OSError, ValueError) as e:
            skip(f"{mpath}: broken ({e})")
            continue
        if not metrics or metrics["step"].size == 0:
            skip(f"{mpath}: no evaluation rows")
            continue
        if min_step is not None and metrics["step"][-1] < min_step:
            skip(f"{run_dir}: at step {int(metrics['step'][-1])} < {min_step}")
            continue
        epath = run_dir / "evaluation.json"
        evaluation = None
        if epath.is_file():
            with open(epath) as f:
                evaluation = json.load(f)  # json reads the Infinity / NaN that evaluate.py writes
        run = {"metrics": metrics, "evaluation": evaluation, "path": run_dir}
        old = sweep.setdefault(agent, {}).get(seed)
        if old is not None:
            keep, drop = (run, old) if metrics["step"].size > old["metrics"]["step"].size else (old, run)
            warnings.warn(f"two runs of {agent} seed {seed}: using {keep['path']}, ignoring {drop['path']}",
                          stacklevel=2)
            run = keep
        sweep[agent][seed] = run
    if not sweep and skipped:
        raise ValueError(f"no usable runs in {folder}: skipped " + "; ".join(skipped))
    if not sweep:
        raise ValueError(f"no runs in {folder}: expected <agent>_seed<seed>/metrics.csv somewhere below it")
    known = list(AGENT_LABELS)  # rpf, dqn first, then any other agent alphabetically
    order = sorted(sweep, key=lambda a: (known.index(a) if a in known else len(known), a))
    return {a: dict(sorted(sweep[a].items())) for a in order}


def seed_matrix(runs: Mapping[int, Run], column: str) -> tuple[np.ndarray, np.ndarray]:
    """``(steps, values)`` of one metrics column over the seeds of one agent, on the steps all have.

    ``values`` is ``[num_seeds, num_steps]`` in the seed order of ``runs``. Seeds lacking the column
    are left out; with none left both arrays are empty.
    """
    have = [r["metrics"] for r in runs.values() if column in r["metrics"]]
    if not have:
        return np.zeros(0), np.zeros((0, 0))
    common = have[0]["step"]
    for m in have[1:]:
        common = np.intersect1d(common, m["step"])
    rows = [m[column][np.searchsorted(m["step"], common)] for m in have]
    return common, np.asarray(rows, dtype=float).reshape(len(rows), common.size)


def _with_evaluation(runs: Mapping[int, Run]) -> dict[int, dict]:
    return {s: r["evaluation"] for s, r in runs.items() if r.get("evaluation")}


# ---------------------------------------------------------------------------------------------- helpers


def _label(agent: str) -> str:
    return AGENT_LABELS.get(agent, agent)


def _color(agent: str, i: int) -> str:
    return AGENT_COLORS.get(agent, f"C{(i + 2) % 10}")


def _step_scale(max_step: float) -> tuple[float, str]:
    if max_step >= 1e6:
        return 1e6, "training steps [millions]"
    if max_step >= 1e4:
        return 1e3, "training steps [thousands]"
    return 1.0, "training steps"


def _seeds_text(n: int) -> str:
    return f"{n} seed" + ("" if n == 1 else "s")


def _mean_std(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN columns stay NaN
        return np.nanmean(x, axis=0), np.nanstd(x, axis=0)


def _new_figure(nrows: int = 1, figsize: tuple[float, float] = (7.0, 4.2)):
    fig = Figure(figsize=figsize, layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(nrows, 1, squeeze=False)[:, 0]
    return fig, axes


def _save(fig: Figure, out: str | os.PathLike) -> Path:
    from rpf_torchrl.checkpoint import replacing

    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    # drawn into a fresh temporary file and renamed into place: a link at ``out`` is replaced, never followed
    with replacing(out, "wb") as f:
        fig.savefig(f, dpi=DPI, format=out.suffix[1:] or "png")
    return out


# ---------------------------------------------------------------------------------------------- figures


def plot_return_success(sweep: Sweep, out: str | os.PathLike) -> Path:
    """Fig. 5: episode return (solid) and success rate (dashed) of the test episodes over training
    steps, mean ± std over seeds (shaded), one colour per agent; the legend gives each agent's seeds."""
    fig, (ax,) = _new_figure()
    curves = {a: (seed_matrix(r, "eval/return"), seed_matrix(r, "eval/success_rate"))
              for a, r in sweep.items()}
    max_step = max((s.max() for (s, _), _ in curves.values() if s.size), default=0.0)
    scale, xlabel = _step_scale(max_step)
    seeds, handles = [], []
    for i, (agent, ((s_ret, ret), (s_suc, suc))) in enumerate(curves.items()):
        c = _color(agent, i)
        label = f"{_label(agent)} ({_seeds_text(len(sweep[agent]))})"
        seeds.append(len(sweep[agent]))
        for steps, vals, ls, name in ((s_ret, ret, "-", "return"), (s_suc, suc, "--", "success")):
            if not steps.size:
                continue
            mu, sd = _mean_std(vals)
            ax.plot(steps / scale, mu, ls, color=c)
            ax.fill_between(steps / scale, mu - sd, mu + sd, color=c, alpha=0.2, linewidth=0)
        handles.append(Line2D([], [], color=c, lw=6, alpha=0.6, label=label))
    handles += [Line2D([], [], color="k", ls="-", label="episode return"),
                Line2D([], [], color="k", ls="--", label="success rate")]
    ax.set_xlabel(xlabel)
    ax.set_ylabel("episode return [-] (solid), success rate [-] (dashed)")
    ax.grid(alpha=0.3)
    ax.legend(handles=handles, fontsize="small", loc="lower right")
    n = f"{min(seeds)}-{max(seeds)}" if seeds and min(seeds) != max(seeds) else str(seeds[0] if seeds else 0)
    ax.set_title(f"Test episodes during training (paper Fig. 5)\n"
                 f"mean ± std over {n} seeds, up to {max_step:,.0f} training steps", fontsize="medium")
    return _save(fig, out)


def _cv_safe_of(runs: Mapping[int, Run]) -> float:
    vals = {float(e["cv_safe"]) for e in _with_evaluation(runs).values()
            if isinstance(e.get("cv_safe"), (int, float)) and math.isfinite(e["cv_safe"])}
    return vals.pop() if len(vals) == 1 else CV_SAFE


def plot_cv(sweep: Sweep, out: str | os.PathLike, agent: str = "rpf", cv_safe: float | None = None) -> Path:
    """Fig. 6: c_v of the chosen action in the test episodes over training steps: the seed mean of
    ``eval/cv_mean`` (line), of ``eval/cv_p10``-``eval/cv_p90`` (dark band) and of
    ``eval/cv_p1``-``eval/cv_p99`` (bright band), and a dashed line at c_v^safe (``cv_safe``; default
    the runs' evaluation.json value if they agree, else 0.2)."""
    if agent not in sweep:
        raise KeyError(f"no {agent} runs in the sweep (agents: {sorted(sweep)})")
    runs = sweep[agent]
    cols = ["eval/cv_mean", "eval/cv_p1", "eval/cv_p10", "eval/cv_p90", "eval/cv_p99"]
    # only seeds having every column, on their common steps
    runs = {s: r for s, r in runs.items() if all(c in r["metrics"] for c in cols)}
    if not runs:
        raise KeyError(f"the {agent} runs have no c_v columns {cols}")
    mats = {c: seed_matrix(runs, c) for c in cols}
    steps = mats["eval/cv_mean"][0]
    mean = {c: _mean_std(v)[0] for c, (_, v) in mats.items()}
    cv_safe = _cv_safe_of(runs) if cv_safe is None else cv_safe
    scale, xlabel = _step_scale(steps.max() if steps.size else 0.0)
    fig, (ax,) = _new_figure()
    x = steps / scale
    c = _color(agent, 0)
    ax.fill_between(x, mean["eval/cv_p1"], mean["eval/cv_p99"], color=c, alpha=0.18, linewidth=0,
                    label="percentiles 1-99")
    ax.fill_between(x, mean["eval/cv_p10"], mean["eval/cv_p90"], color=c, alpha=0.45, linewidth=0,
                    label="percentiles 10-90")
    ax.plot(x, mean["eval/cv_mean"], color=c, label="mean")
    ax.axhline(cv_safe, color="k", ls="--", lw=1, label=f"$c_\\mathrm{{v}}^\\mathrm{{safe}}={cv_safe:g}$")
    ax.set_xlabel(xlabel)
    ax.set_ylabel("$c_\\mathrm{v}$ of the chosen action [-]")
    if np.nanmax(mean["eval/cv_p99"]) > 20 * cv_safe:  # early training: c_v spans decades
        ax.set_yscale("log")
    else:
        ax.set_ylim(bottom=0)
    ax.grid(alpha=0.3)
    ax.legend(fontsize="small", loc="upper right")
    ax.set_title(f"{_label(agent)}: $c_\\mathrm{{v}}$ in the test episodes (paper Fig. 6)\n"
                 f"mean over {_seeds_text(len(runs))}, up to {steps.max() if steps.size else 0:,.0f} "
                 "training steps",
                 fontsize="medium")
    return _save(fig, out)


def _plot_traces(ax, traces: list[np.ndarray], color: str, cv_safe: float, empty_text: str) -> None:
    """c_v traces right-aligned at the collision (t = 0), one faint line each, and their mean."""
    if traces:
        horizon = max(t.size for t in traces)
        mat = np.full((len(traces), horizon), np.nan)
        for i, t in enumerate(traces):
            mat[i, horizon - t.size:] = t  # right-aligned: the last entry is the collision
        times = -DECISION_DT * np.arange(horizon - 1, -1, -1)
        for i, row in enumerate(mat):
            ax.plot(times, row, color=color, alpha=max(0.08, min(0.5, 3.0 / len(traces))), lw=0.8,
                    label="single collision episode" if i == 0 else None)
        ax.plot(times, _mean_std(mat)[0], color="k", lw=2, label="mean")
        ax.axhline(cv_safe, color="k", ls="--", lw=1, label=f"$c_\\mathrm{{v}}^\\mathrm{{safe}}={cv_safe:g}$")
        ax.set_xlim(times[0], 0)
        positive = mat[np.isfinite(mat) & (mat > 0)]
        if positive.size and positive.max() > 20 * cv_safe:  # a few traces far above the rest: log axis
            ax.set_yscale("log")
            ax.set_ylim(bottom=max(positive.min(), 1e-3))
        else:
            ax.set_ylim(bottom=0)
        ax.legend(fontsize="small", loc="upper left")
    else:
        ax.text(0.5, 0.5, empty_text, transform=ax.transAxes, ha="center", va="center", fontsize="large")
        ax.set_xlim(-DECISION_DT * 19, 0)
        ax.set_ylim(0, 1)
    ax.set_xlabel("time before the collision, $t$ [s]")
    ax.set_ylabel("$c_\\mathrm{v}$ of the chosen action [-]")
    ax.grid(alpha=0.3)


def plot_cv_before_collision(sweep: Sweep, out: str | os.PathLike, agent: str = "rpf") -> Path:
    """Fig. 7: c_v of the chosen action during the last decisions before each collision (policy without
    the criterion), t=0 s at the collision and ``-0.25 s`` per earlier decision; one faint line per
    collision episode of every seed, and their mean. Panel (a): the in-distribution test episodes (the
    paper's figure); panel (b), where the evaluations have them: the collisions of the out-of-distribution
    sets (every speed). A panel without collisions says so."""
    if agent not in sweep:
        raise KeyError(f"no {agent} runs in the sweep (agents: {sorted(sweep)})")
    evals = _with_evaluation(sweep[agent])
    if not evals:
        raise KeyError(f"no {agent} run has an evaluation.json")

    def as_traces(lists) -> list[np.ndarray]:
        return [np.asarray(t, dtype=float) for t in lists or [] if len(t)]

    traces = [t for e in evals.values() for t in as_traces(e.get("cv_before_collision"))]
    with_ood = [e for e in evals.values() if e.get("cv_before_collision_ood")]  # evaluated at OOD speeds
    ood_traces = [t for e in with_ood for lists in e["cv_before_collision_ood"].values() for t in as_traces(lists)]
    speeds = sorted({float(v) for e in with_ood for v in e["cv_before_collision_ood"]})
    fig, axes = _new_figure(nrows=2 if with_ood else 1, figsize=(7.0, 7.6 if with_ood else 4.2))
    c, cv_safe = _color(agent, 0), _cv_safe_of(sweep[agent])
    steps = max(r["metrics"]["step"].max() for r in sweep[agent].values())

    def count(n: int) -> str:
        return f"{n} collision episode{'' if n == 1 else 's'}"

    _plot_traces(axes[0], traces, c, cv_safe, "no collisions in the test episodes")
    if with_ood:
        axes[0].set_title(f"(a) within the training distribution: {count(len(traces))}", fontsize="medium")
        _plot_traces(axes[1], ood_traces, c, cv_safe, "no collisions out of distribution")
        axes[1].set_title(f"(b) out of distribution (set speeds {speeds[0]:g}–{speeds[-1]:g} m/s): "
                          f"{count(len(ood_traces))}", fontsize="medium")
        fig.suptitle(f"{_label(agent)}: $c_\\mathrm{{v}}$ before collisions, without the criterion (paper Fig. 7)\n"
                     f"{_seeds_text(len(evals))}, agents after {steps:,.0f} training steps", fontsize="medium")
    else:
        axes[0].set_title(f"{_label(agent)}: $c_\\mathrm{{v}}$ before in-distribution collisions (paper Fig. 7)\n"
                          f"{count(len(traces))} over {_seeds_text(len(evals))}, agents after {steps:,.0f} "
                          "training steps", fontsize="medium")
    return _save(fig, out)


def _ood_curve(evals: Mapping[int, dict], policy: str, metric: str) -> tuple[np.ndarray, np.ndarray]:
    """``(speeds, values[num_seeds, num_speeds])`` of one OOD metric, on the speeds every seed has."""
    per_seed = []
    for e in evals.values():
        d = {float(v): row[policy][metric] for v, row in (e.get("ood") or {}).items()
             if policy in row and metric in row[policy]}
        if d:
            per_seed.append(d)
    if not per_seed:
        return np.zeros(0), np.zeros((0, 0))
    speeds = sorted(set.intersection(*(set(d) for d in per_seed)))
    return np.array(speeds), np.array([[d[v] for v in speeds] for d in per_seed], dtype=float)


def plot_ood(sweep: Sweep, out: str | os.PathLike) -> Path:
    """Fig. 8: test episodes with every surrounding vehicle at one set speed. (a) collision rate of
    ensemble RPF without (``greedy``) and with (``gated``) the confidence criterion, and of DQN (and any
    other agent's ``greedy`` policy); (b) share of episodes where the fallback action a_safe was used at
    least once, RPF with the criterion. Mean ± std over the seeds that have an evaluation.json."""
    fig, (ax_a, ax_b) = _new_figure(2, figsize=(7.0, 6.4))
    series = []  # (axis, agent, policy, metric, label, color, linestyle)
    for i, agent in enumerate(sweep):
        c = _color(agent, i)
        if agent == "rpf":
            series += [(ax_a, agent, "greedy", "collision_rate", "Ensemble RPF, without criterion", c, "--"),
                       (ax_a, agent, "gated", "collision_rate", "Ensemble RPF, with criterion", c, "-"),
                       (ax_b, agent, "gated", "fallback_rate", "Ensemble RPF, with criterion", c, "-")]
        else:
            series.append((ax_a, agent, "greedy", "collision_rate", _label(agent), c, "-"))
    seeds, drawn = {}, 0
    for ax, agent, policy, metric, label, c, ls in series:
        evals = _with_evaluation(sweep[agent])
        speeds, vals = _ood_curve(evals, policy, metric)
        if not speeds.size:
            continue
        mu, sd = _mean_std(vals)
        seeds[agent] = vals.shape[0]
        ax.errorbar(speeds, mu, yerr=sd, fmt="o" + ls, color=c, capsize=3, ms=4,
                    label=f"{label} ({_seeds_text(vals.shape[0])})")
        drawn += 1
    if not drawn:
        raise KeyError("no run has out-of-distribution results in its evaluation.json")
    ax_a.set_ylabel("collision rate [-]")
    ax_a.set_title("(a) proportion of collisions")
    ax_b.set_ylabel("episodes with $a_\\mathrm{safe}$ used [-]")
    ax_b.set_title("(b) proportion of episodes where $a_\\mathrm{safe}$ was used at least once")
    for ax in (ax_a, ax_b):
        ax.set_xlabel("set speed of the surrounding vehicles, $v_\\mathrm{d}^j$ [m/s]")
        ax.set_ylim(bottom=0)
        ax.grid(alpha=0.3)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize="small", loc="upper left")
    steps = [max(r["metrics"]["step"].max() for r in sweep[a].values()) for a in seeds]
    fig.suptitle(f"Outside the training distribution (paper Fig. 8)\nmean ± std over seeds "
                 f"({', '.join(f'{_label(a)}: {n}' for a, n in seeds.items())}), "
                 f"agents after {max(steps):,.0f} training steps", fontsize="medium")
    return _save(fig, out)


def plot_calibration(sweep: Sweep, out: str | os.PathLike) -> Path:
    """Value calibration over training (not a figure of the paper): (a) the mean Q of the recommended action
    at the first decision of the test episodes (solid) and the discounted return then got from it (dashed),
    (b) the share of test decisions whose mean Q exceeds 1, the largest return an episode can give; mean ±
    std over seeds, one colour per agent (needs the ``eval/q0_mean``, ``eval/return0_mean`` and
    ``eval/share_q_above_1`` columns of ``metrics.csv``). A value runaway shows as (a)'s solid line leaving
    the dashed one and (b) rising."""
    fig, (ax_a, ax_b) = _new_figure(2, figsize=(7.0, 6.4))
    where = dict(zip(CALIBRATION_COLUMNS, ((ax_a, "-"), (ax_a, "--"), (ax_b, "-"))))  # q0 / return0 / share
    curves = {a: {col: seed_matrix(runs, col) for col in CALIBRATION_COLUMNS} for a, runs in sweep.items()}
    max_step = max((s.max() for c in curves.values() for s, _ in c.values() if s.size), default=0.0)
    scale, xlabel = _step_scale(max_step)
    handles = []
    for i, (agent, by_column) in enumerate(curves.items()):
        c, n = _color(agent, i), 0
        for column, (steps, vals) in by_column.items():
            if not steps.size:
                continue
            ax, ls = where[column]
            n = max(n, vals.shape[0])
            mu, sd = _mean_std(vals)
            ax.plot(steps / scale, mu, ls, color=c)
            ax.fill_between(steps / scale, mu - sd, mu + sd, color=c, alpha=0.2, linewidth=0)
        if n:
            handles.append(Line2D([], [], color=c, lw=6, alpha=0.6, label=f"{_label(agent)} ({_seeds_text(n)})"))
    ax_a.legend(handles=handles + [Line2D([], [], color="k", ls="-", label="mean Q of the recommended action"),
                                   Line2D([], [], color="k", ls="--", label="discounted return got")],
                fontsize="small", loc="best")
    ax_a.set_ylabel("at the first decision [-]")
    ax_a.set_title("(a) mean Q at the first decision of the test episodes against the return got")
    ax_b.axhline(0.0, color="k", lw=0.5)
    ax_b.set_ylabel("share of decisions [-]")
    ax_b.set_title("(b) share of test decisions with mean Q > 1 (above any return)")
    for ax in (ax_a, ax_b):
        ax.set_xlabel(xlabel)
        ax.grid(alpha=0.3)
    fig.suptitle(f"Value calibration on the test episodes during training (not in the paper)\n"
                 f"mean ± std over seeds, up to {max_step:,.0f} training steps", fontsize="medium")
    return _save(fig, out)


# ---------------------------------------------------------------------------------------------- all


FIGURES = {
    "fig5_return_success.png": plot_return_success,
    "fig6_cv.png": plot_cv,
    "fig7_cv_before_collision.png": plot_cv_before_collision,
    "fig8_ood.png": plot_ood,
    "calibration.png": plot_calibration,
}


def _missing_inputs(sweep: Sweep, name: str) -> str | None:
    """Why figure ``name`` cannot be made from ``sweep`` (``None`` if it can)."""
    if name == "fig5_return_success.png":
        if not any(seed_matrix(r, "eval/return")[0].size for r in sweep.values()):
            return "no metrics.csv has an eval/return column"
        return None
    if name == "fig6_cv.png":
        if "rpf" not in sweep:
            return "no rpf runs"
        if not seed_matrix(sweep["rpf"], "eval/cv_mean")[0].size:
            return "the rpf metrics.csv have no eval/cv_* columns"
        return None
    if name == "fig7_cv_before_collision.png":
        if "rpf" not in sweep:
            return "no rpf runs"
        if not _with_evaluation(sweep["rpf"]):
            return "no rpf run has an evaluation.json"
        return None
    if name == "fig8_ood.png":
        if not any(e.get("ood") for r in sweep.values() for e in _with_evaluation(r).values()):
            return "no run has an evaluation.json with out-of-distribution results"
        return None
    if name == "calibration.png":
        if not any(seed_matrix(r, c)[0].size for r in sweep.values() for c in CALIBRATION_COLUMNS):
            return "no metrics.csv has the calibration columns (eval/q0_mean, eval/return0_mean, eval/share_q_above_1)"
        return None
    raise KeyError(name)


def plot_all(
    folder: str | os.PathLike, out_dir: str | os.PathLike | None = None, *, min_step: int | None = None
) -> list[Path]:
    """Make every figure whose inputs exist below ``folder``, into ``out_dir`` (default
    ``folder/figures``); print which figures were skipped and why. Returns the written paths.
    ``min_step`` leaves out unfinished runs (see :func:`load_sweep`).

    Raises like :func:`load_sweep` when ``folder`` holds no runs.
    """
    sweep = load_sweep(folder, min_step=min_step)
    out_dir = Path(folder) / "figures" if out_dir is None else Path(out_dir)
    runs = ", ".join(f"{_label(a)}: seeds {sorted(r)}" for a, r in sweep.items())
    print(f"sweep {folder}: {runs}")
    paths = []
    for name, fn in FIGURES.items():
        why = _missing_inputs(sweep, name)
        if why is not None:
            print(f"skipped {name}: {why}")
            continue
        paths.append(fn(sweep, out_dir / name))
    return paths
