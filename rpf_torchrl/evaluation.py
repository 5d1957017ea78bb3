"""Fixed test sets, in and out of distribution, and their metrics (paper Sect. IV).

The test set is ``evaluation.num_episodes`` episodes drawn by a batched
:class:`~rpf_torchrl.envs.IntersectionEnv` seeded with ``evaluation.seed`` (a seed no training run
uses): the same episodes for every evaluation of every run. The out-of-distribution sets are the
same episodes with every other vehicle's desired speed set to one value (``env.ood_speed``).

Each episode runs from reset to its first ``done``; rows that finish early keep being stepped
(the batch moves together) but their outputs are ignored. The policy is the mean-greedy policy
with the confidence criterion (:class:`~rpf_torchrl.modules.ConfidenceGatedQValueModule`);
``cv_safe=inf`` is the plain greedy policy (DQN, or RPF without the criterion).

Metrics (all per episode, averaged over the test set, except the ``cv_*`` ones, which are over
every decision of every episode): ``return``, ``success_rate`` (goal reached), ``collision_rate``,
``timeout_rate``, ``fallback_rate`` (share of episodes with at least one fallback action),
``length`` (decisions), ``cv_mean`` and ``cv_p<q>`` (c_v of the recommended, i.e. mean-greedy
available, action).
"""

from __future__ import annotations

import csv
import json
import math
import os
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np
import torch

from rpf_torchrl.config import AgentConfig, Config, EvaluationConfig
from rpf_torchrl.envs import ACTION_NAMES, OBS_FEATURES, IntersectionConfig, IntersectionEnv
from rpf_torchrl.factory import make_network
from rpf_torchrl.modules import EnsembleQNetwork, make_gated_actor
from rpf_torchrl.modules.actors import _masked_argmax  # the gated actor's own choice of the recommended action



def decision_hz(env_cfg: IntersectionConfig) -> float:
    """Decisions per second on average (paper: 25 Hz simulation, 6.25 simulation steps per decision)."""
    schedule = list(env_cfg.substep_schedule)
    return len(schedule) / (sum(schedule) * env_cfg.sim_dt)


def max_decisions(env_cfg: IntersectionConfig) -> int:
    """An upper bound on the decisions of one episode (the timeout, plus a margin)."""
    return int(math.ceil(env_cfg.max_time * decision_hz(env_cfg))) + 8


def _top_mask(cv: np.ndarray, top: float) -> np.ndarray:
    """The decisions among c_v's highest ``top`` % (all False for no decisions)."""
    return cv >= np.percentile(cv, 100 - top) if cv.size else np.zeros(0, bool)


def _cv_group(cv: np.ndarray, sel: np.ndarray) -> dict[str, float]:
    """A group ``sel`` of decisions: its share of all, mean and 99th percentile of its c_v (NaN if empty)."""
    return {
        "share": float(sel.mean()) if cv.size else float("nan"),
        "cv_mean": float(cv[sel].mean()) if sel.any() else float("nan"),
        "cv_p99": float(np.percentile(cv[sel], 99)) if sel.any() else float("nan"),
    }


@dataclass
class Episodes:
    """The outcome of a test set: per-episode arrays ``[N]`` and per-decision arrays ``[T, N]``."""

    returns: np.ndarray
    goal: np.ndarray
    collision: np.ndarray
    timeout: np.ndarray
    fallback_any: np.ndarray
    length: np.ndarray
    cv_TN: np.ndarray  # c_v of the recommended action; NaN after the episode ended
    fallback_TN: np.ndarray
    action_TN: np.ndarray  # -1 after the episode ended
    ego_speed_TN: np.ndarray  # the ego's speed [m/s] when it decided; NaN after the episode ended
    #: the ego's front bumper's distance [m] to the near edge of the nearest occupied crossing it has not
    #: cleared, when it decided (negative: past that edge, the stop point, inside the crossing); NaN when
    #: no such crossing or after the episode ended. Defaults to all-NaN for records made without it.
    ego_gap_TN: np.ndarray | None = None
    #: mean over members of Q(s, a) of the recommended action (c_v's denominator); all-NaN if not recorded
    q_mean_TN: np.ndarray | None = None
    #: the reward of every decision's step; NaN after the episode ended; all-NaN if not recorded
    reward_TN: np.ndarray | None = None
    #: mean over members of max_a Q_k(s, a) − Q_k(s, recommended), each member's own best action among the
    #: available ones against the recommended one (0 where they agree); all-NaN if not recorded
    member_gap_TN: np.ndarray | None = None
    #: the share of members whose own best available action is not the recommended one; all-NaN if not recorded
    member_disagree_TN: np.ndarray | None = None

    def __post_init__(self):
        if self.ego_gap_TN is None:
            self.ego_gap_TN = np.full(self.cv_TN.shape, np.nan)
        if self.q_mean_TN is None:
            self.q_mean_TN = np.full(self.cv_TN.shape, np.nan)
        if self.reward_TN is None:
            self.reward_TN = np.full(self.cv_TN.shape, np.nan)
        if self.member_gap_TN is None:
            self.member_gap_TN = np.full(self.cv_TN.shape, np.nan)
        if self.member_disagree_TN is None:
            self.member_disagree_TN = np.full(self.cv_TN.shape, np.nan)

    def value_calibration(self, gamma: float) -> dict[str, float]:
        """The ensemble's mean Q of the recommended action at each episode's first decision against the
        discounted return the policy then got from there (γ = ``gamma``), averaged over the episodes; and
        the share of all decisions whose mean Q exceeds the largest return an episode can give (1: the
        goal's reward; every other reward is ≤ 0), which only an overestimate can. A greedy policy's
        return is at most the optimal value that Q estimates, so ``q0_mean`` well above ``return0_mean``
        with a near-optimal policy, or any Q above 1, is overestimation."""
        alive = ~np.isnan(self.reward_TN)
        disc = gamma ** np.arange(self.reward_TN.shape[0])[:, None]
        g0 = np.where(alive, self.reward_TN, 0.0) * disc
        q = self.q_mean_TN[~np.isnan(self.cv_TN)]
        return {
            "gamma": float(gamma),
            "q0_mean": float(np.mean(self.q_mean_TN[0])),
            "return0_mean": float(g0.sum(0).mean()),
            "share_q_above_1": float((q > 1.0).mean()) if q.size else float("nan"),
        }

    def value_excess(self, *, stopped_below: float = 1.0, levels: Sequence[float] = (1.0, 1.02, 1.05)) -> dict[str, Any]:
        """How far the values above 1 (the largest return: only an overestimate exceeds it) go: the share of
        decisions whose mean Q of the recommended action exceeds each of ``levels``, the mean and largest Q among
        those above 1, and, for the decisions taken standing (ego below ``stopped_below`` m/s) and moving, their
        share and the share of each above 1 (the standing loop is where the runaway grows); and where the decisions
        above 1 are (``above_1_where``, shares of all decisions, which sum to ``above["1"]``): the goal's own
        decision (true value 1, so an unbiased estimate is above 1 about half the time, and the argmax over
        several actions that all reach the goal more often), the one before it (true value γ), and the rest; with
        ``goal_last_above_1``, the share of the goal's own decisions valued above 1."""
        alive = ~np.isnan(self.cv_TN)
        q, v = self.q_mean_TN[alive], self.ego_speed_TN[alive]
        standing = v < stopped_below
        over = q[q > 1.0]
        last_TN = np.zeros(alive.shape, dtype=bool)  # the goal's own decision, and the one before it
        before_TN = np.zeros(alive.shape, dtype=bool)
        last_TN[self._before_goal(0)] = True
        before_TN[self._before_goal(1)] = True
        last, before = last_TN[alive], before_TN[alive]

        def share(x: np.ndarray) -> float:
            return float(x.mean()) if x.size else float("nan")

        return {
            "above_1_where": {"goal_last": share((q > 1.0) & last), "goal_before_last": share((q > 1.0) & before),
                              "other": share((q > 1.0) & ~last & ~before)},
            "goal_last_above_1": share(q[last] > 1.0),
            "above": {f"{lv:g}": share(q > lv) for lv in levels},
            "mean_above_1": float(over.mean()) if over.size else float("nan"),
            "max": float(q.max()) if q.size else float("nan"),
            "standing_share": share(standing),
            "standing_above_1": share(q[standing] > 1.0),
            "moving_above_1": share(q[~standing] > 1.0),
        }

    def member_gaps(self) -> dict[str, float]:
        """How far each member's own greedy value exceeds its value of the action the ensemble plays, over all
        decisions: the mean over decisions and members of ``max_a Q_k(s, a) − Q_k(s, recommended)``
        (``gap_mean``), the share of member-decisions whose own best action is another one (``disagree_share``)
        and the mean gap among those (``gap_where_disagree``: the gap is 0 where a member agrees). Member k's
        Double DQN target at s' evaluates k's own best action; in training one member acts per episode, so that
        action is played, and its value corrected, only where it is the actor's too — a positive gap is what
        k's backups add beyond the value of the actions that get played. All three are 0 for a single network."""
        alive = ~np.isnan(self.cv_TN)
        gap, dis = self.member_gap_TN[alive], self.member_disagree_TN[alive]
        if not gap.size or np.isnan(gap).all():
            return {"gap_mean": float("nan"), "disagree_share": float("nan"), "gap_where_disagree": float("nan")}
        g, d = float(gap.mean()), float(dis.mean())
        return {"gap_mean": g, "disagree_share": d, "gap_where_disagree": g / d if d > 0 else 0.0}

    def values_before_goal(self, gamma: float, ks: Sequence[int] = (0, 1, 5, 10, 20)) -> dict[int, dict[str, float]]:
        """Along the episodes that reached the goal: the mean over those episodes of the ensemble's mean Q of the
        recommended action ``k`` decisions before the last one (``k = 0``: the decision whose step reached the
        goal), against ``gamma**k``, the value of a policy that reaches the goal ``k`` decisions later with no
        other reward (every other reward is ≤ 0, so a Q above it is an overestimate). Episodes shorter than
        ``k + 1`` decisions are left out of ``k``'s mean (``n`` counts the rest)."""
        out: dict[int, dict[str, float]] = {}
        for k in ks:
            vals = self.q_mean_TN[self._before_goal(k)]
            out[int(k)] = {"q_mean": float(np.mean(vals)) if vals.size else float("nan"),
                           "gamma_k": float(gamma ** k), "n": int(vals.size)}
        return out

    def _before_goal(self, k: int) -> tuple[np.ndarray, np.ndarray]:
        """``(decision, episode)`` indices into the ``[T, N]`` arrays of the decision ``k`` before the last one
        (``k = 0``: the decision whose step reached the goal) in each episode that reached the goal and has it."""
        n = np.flatnonzero(self.goal)
        t = self.length[n].astype(int) - 1 - int(k)
        return t[t >= 0], n[t >= 0]

    def cv_tail(self, *, top: float = 1.0) -> dict[str, Any]:
        """What makes c_v's top ``top`` % high: the median of |mean| (c_v's denominator) and of the std over
        members (its numerator, c_v × |mean|) of the recommended action, in the top and in the rest."""
        alive = ~np.isnan(self.cv_TN)
        cv, mean = self.cv_TN[alive], np.abs(self.q_mean_TN[alive])
        std = cv * mean
        out: dict[str, Any] = {"top_pct": top}
        is_top = _top_mask(cv, top)
        for name, sel in (("top", is_top), ("rest", ~is_top)):
            out[name] = {
                "decisions": int(sel.sum()),
                "abs_mean_median": float(np.median(mean[sel])) if sel.any() else float("nan"),
                "std_median": float(np.median(std[sel])) if sel.any() else float("nan"),
            }
        return out

    def cv_values(self) -> np.ndarray:
        """c_v of the recommended action at every decision of every episode."""
        return self.cv_TN[~np.isnan(self.cv_TN)]

    def max_cv(self) -> np.ndarray:
        """Per-episode maximum c_v (NaN-safe)."""
        return np.nanmax(np.where(np.isnan(self.cv_TN), -np.inf, self.cv_TN), axis=0)

    def metrics(self, percentiles: Sequence[float] = (1, 10, 90, 99)) -> dict[str, float]:
        cv = self.cv_values()
        out = {
            "return": float(self.returns.mean()),
            "success_rate": float(self.goal.mean()),
            "collision_rate": float(self.collision.mean()),
            "timeout_rate": float(self.timeout.mean()),
            "fallback_rate": float(self.fallback_any.mean()),
            "length": float(self.length.mean()),
            "cv_mean": float(cv.mean()) if cv.size else float("nan"),
        }
        for q in percentiles:
            out[f"cv_p{q:g}"] = float(np.percentile(cv, q)) if cv.size else float("nan")
        return out

    def cv_by_ego_motion(self, *, stopped_below: float = 1.0, top: float = 1.0) -> dict[str, Any]:
        """c_v of the recommended action split by whether the ego stood (speed < ``stopped_below`` m/s)
        when it decided: per group the share of decisions, mean and 99th percentile of c_v; and which
        share of the ``top`` % highest-c_v decisions were taken standing."""
        alive = ~np.isnan(self.cv_TN)
        cv, speed = self.cv_TN[alive], self.ego_speed_TN[alive]
        stopped = speed < stopped_below
        out: dict[str, Any] = {"stopped_below_mps": stopped_below}
        for name, sel in (("stopped", stopped), ("moving", ~stopped)):
            out[name] = _cv_group(cv, sel)
        top_share = float(stopped[_top_mask(cv, top)].mean()) if cv.size else float("nan")
        out[f"top{top:g}pct_share_stopped"] = top_share
        return out

    def cv_by_situation(self, *, stopped_below: float = 1.0, top: float = 1.0) -> dict[str, Any]:
        """c_v of the recommended action by where the ego was when it decided: ``standing`` (speed below
        ``stopped_below`` m/s), else ``approaching`` (before the near edge of the next occupied crossing,
        ``ego_gap_TN >= 0``), ``crossing`` (past that edge, not yet clear) or ``cleared`` (no occupied
        crossing left ahead): per group the share of decisions, mean and 99th percentile of c_v, and the
        share of the ``top`` % highest-c_v decisions it holds."""
        alive = ~np.isnan(self.cv_TN)
        cv, speed, gap = self.cv_TN[alive], self.ego_speed_TN[alive], self.ego_gap_TN[alive]
        standing = speed < stopped_below
        groups = {
            "standing": standing,
            "approaching": ~standing & (gap >= 0),
            "crossing": ~standing & (gap < 0),
            "cleared": ~standing & np.isnan(gap),
        }
        is_top = _top_mask(cv, top)
        out: dict[str, Any] = {"stopped_below_mps": stopped_below, "top_pct": top}
        for name, sel in groups.items():
            out[name] = {**_cv_group(cv, sel),
                         "top_share": float(sel[is_top].mean()) if is_top.any() else float("nan")}
        return out

    def collision_account(self, plain: "Episodes | None" = None, *, fallback_decel: float) -> list[dict[str, Any]]:
        """One record per collision episode of this (gated) policy: how the same test episode ended for the
        ``plain`` policy (``"goal"``, ``"collision"`` or ``"timeout"``; absent without it), the number of
        decisions and of fallback decisions, the ego's speed and gap to the crossing (``ego_gap_TN``) at its
        last decision, and, where the fallback acted, at the onset of its last stretch of fallback decisions
        (the one nearest the collision): the decision, the decisions left to the collision, c_v, the ego's
        speed and gap, whether a stop at ``fallback_decel`` [m/s²] fits in that gap (``could_stop``:
        v² / (2 a) <= gap) and whether the fallback still acted at the last decision."""
        def nan_none(x: float) -> float | None:
            return None if math.isnan(x) else x

        records = []
        for n in np.flatnonzero(self.collision):
            end = int(self.length[n])
            fb = self.fallback_TN[:end, n]
            rec: dict[str, Any] = {"episode": int(n), "decisions": end, "fallback_decisions": int(fb.sum())}
            if plain is not None:
                rec["plain_outcome"] = ("goal" if plain.goal[n] else "collision" if plain.collision[n]
                                        else "timeout" if plain.timeout[n] else "other")
            rec["last_decision"] = {"ego_speed": float(self.ego_speed_TN[end - 1, n]),
                                    "ego_gap": nan_none(float(self.ego_gap_TN[end - 1, n]))}
            if fb.any():
                last = int(np.flatnonzero(fb)[-1])
                t = last
                while t > 0 and fb[t - 1]:
                    t -= 1
                v, gap = float(self.ego_speed_TN[t, n]), float(self.ego_gap_TN[t, n])
                stop = v * v / (2 * fallback_decel)
                rec["last_fallback"] = {
                    "onset": t, "decisions_to_collision": end - 1 - t, "active_at_last_decision": last == end - 1,
                    "cv": float(self.cv_TN[t, n]), "ego_speed": v, "ego_gap": nan_none(gap),
                    "stopping_distance": stop, "could_stop": None if math.isnan(gap) else bool(stop <= gap),
                }
            records.append(rec)
        return records

    def cv_before_collisions(self, horizon: int = 20) -> list[list[float]]:
        """For each collision episode, c_v of its last ``horizon`` decisions (the last one is the collision)."""
        traces = []
        for n in np.flatnonzero(self.collision):
            end = int(self.length[n])
            traces.append(self.cv_TN[max(0, end - horizon):end, n].tolist())
        return traces


class TestSet:
    """The fixed test episodes of one env config, run with any ensemble network.

    >>> from rpf_torchrl.config import EvaluationConfig
    >>> from rpf_torchrl.envs import IntersectionConfig
    >>> from rpf_torchrl.modules import EnsembleQNetwork
    >>> ts = TestSet(IntersectionConfig(), EvaluationConfig(num_episodes=4))
    >>> m = ts.evaluate(EnsembleQNetwork(num_members=3), cv_safe=0.2)
    >>> sorted(m)[:4]
    ['collision_rate', 'cv_mean', 'cv_p1', 'cv_p10']
    """

    def __init__(self, env_cfg: IntersectionConfig, eval_cfg: EvaluationConfig):
        self.env_cfg = env_cfg
        self.eval_cfg = eval_cfg
        self.max_decisions = max_decisions(env_cfg)

    def run(self, net: EnsembleQNetwork, *, cv_safe: float = math.inf, ood_speed: float | None = None,
            action_hook: Callable[[Any], torch.Tensor] | None = None) -> Episodes:
        """Play every test episode once with the (gated) mean-greedy policy of ``net``.

        ``action_hook``, if given, probes the policy: each decision it is called with the actor's output
        (a TensorDict with ``observation``, ``action_mask``, ``action``, ``action_value``, ``action_cv``,
        ``fallback_used``) and the actions it returns (shape ``[num_episodes]``) are the ones played and
        recorded; the recorded c_v, Q and fallback use stay the policy's. The environment
        raises on an action its mask forbids.
        """
        env_cfg = self.env_cfg if ood_speed is None else replace(self.env_cfg, ood_speed=float(ood_speed))
        n = self.eval_cfg.num_episodes
        env = IntersectionEnv(env_cfg, batch_size=[n], seed=self.eval_cfg.seed)
        actor = make_gated_actor(net, cv_safe=cv_safe)
        alive = torch.ones(n, dtype=torch.bool)
        returns = torch.zeros(n)
        goal = torch.zeros(n, dtype=torch.bool)
        collision = torch.zeros(n, dtype=torch.bool)
        timeout = torch.zeros(n, dtype=torch.bool)
        length = torch.zeros(n, dtype=torch.long)
        cvs, fallbacks, actions, ego_speeds, ego_gaps, q_means, rewards = [], [], [], [], [], [], []
        member_gaps, member_disagree = [], []
        speed_index = OBS_FEATURES.index("v_e")
        edge_index = [i for i, name in enumerate(OBS_FEATURES) if name.startswith("ps_e_")]
        cleared = env_cfg.lane_width + env_cfg.vehicle_length  # bumper this far past the near edge: rear out
        was_training = net.training
        net.eval()
        try:
            with torch.no_grad():
                td = env.reset()
                for _ in range(self.max_decisions):
                    td = actor(td)
                    if action_hook is not None:
                        td["action"] = action_hook(td)
                    cvs.append(torch.where(alive, td["action_cv"], torch.nan))
                    q_NKA = td["action_value"]
                    mean_NA = q_NKA.mean(-2)  # the recommended action: mean-greedy among available
                    allowed_NA = td["action_mask"][..., : mean_NA.shape[-1]]
                    recommended = _masked_argmax(mean_NA, allowed_NA)
                    q_means.append(torch.where(alive, mean_NA.gather(-1, recommended.unsqueeze(-1)).squeeze(-1), torch.nan))
                    # each member's own best available action against the recommended one (Episodes.member_gaps)
                    own_NK = _masked_argmax(q_NKA, allowed_NA.unsqueeze(-2).expand_as(q_NKA))
                    rec_NK = recommended.unsqueeze(-1).expand_as(own_NK)
                    gap_NK = (q_NKA.gather(-1, own_NK.unsqueeze(-1)) - q_NKA.gather(-1, rec_NK.unsqueeze(-1))).squeeze(-1)
                    member_gaps.append(torch.where(alive, gap_NK.mean(-1), torch.nan))
                    member_disagree.append(torch.where(alive, (own_NK != rec_NK).float().mean(-1), torch.nan))
                    fallbacks.append(td["fallback_used"] & alive)
                    actions.append(torch.where(alive, td["action"], -1))
                    ego_speed = td["observation"][..., speed_index] * env_cfg.obs_speed_scale
                    ego_speeds.append(torch.where(alive, ego_speed, torch.nan))
                    edge = td["observation"][..., edge_index] * env_cfg.obs_distance_scale  # empty slot: -scale
                    gap = torch.where(edge >= -cleared, edge, torch.inf).amin(-1)
                    ego_gaps.append(torch.where(alive & gap.isfinite(), gap, torch.nan))
                    td = env.step(td)
                    nxt = td["next"]
                    returns += nxt["reward"].squeeze(-1) * alive
                    rewards.append(torch.where(alive, nxt["reward"].squeeze(-1), torch.nan))
                    length += alive.long()
                    ended = nxt["done"].squeeze(-1) & alive
                    goal |= ended & nxt["goal_reached"].squeeze(-1)
                    collision |= ended & nxt["collision"].squeeze(-1)
                    timeout |= ended & nxt["truncated"].squeeze(-1) & ~nxt["terminated"].squeeze(-1)
                    alive &= ~ended
                    if not bool(alive.any()):
                        break
                    td = nxt.exclude("reward", "done", "terminated", "truncated")
        finally:
            net.train(was_training)
        if bool(alive.any()):
            raise RuntimeError(f"{int(alive.sum())} test episodes did not end within {self.max_decisions} decisions")
        check_finite_decisions(torch.stack(cvs), torch.stack(actions), ood_speed=ood_speed)
        fallback_TN = torch.stack(fallbacks).numpy()
        return Episodes(
            returns=returns.numpy(),
            goal=goal.numpy(),
            collision=collision.numpy(),
            timeout=timeout.numpy(),
            fallback_any=fallback_TN.any(0),
            length=length.numpy(),
            cv_TN=torch.stack(cvs).float().numpy(),
            fallback_TN=fallback_TN,
            action_TN=torch.stack(actions).numpy(),
            ego_speed_TN=torch.stack(ego_speeds).float().numpy(),
            ego_gap_TN=torch.stack(ego_gaps).float().numpy(),
            q_mean_TN=torch.stack(q_means).float().numpy(),
            reward_TN=torch.stack(rewards).float().numpy(),
            member_gap_TN=torch.stack(member_gaps).float().numpy(),
            member_disagree_TN=torch.stack(member_disagree).float().numpy(),
        )

    def evaluate(self, net: EnsembleQNetwork, *, cv_safe: float = math.inf,
                 ood_speed: float | None = None) -> dict[str, float]:
        """:meth:`run` then :meth:`Episodes.metrics`."""
        return self.run(net, cv_safe=cv_safe, ood_speed=ood_speed).metrics(self.eval_cfg.cv_percentiles)


def check_finite_decisions(cv_TN: torch.Tensor, action_TN: torch.Tensor, *, ood_speed: float | None = None) -> None:
    """Refuse a test set whose live decisions (``action >= 0``) have a non-finite c_v: c_v's denominator is
    guarded, so only a NaN or infinite Q-value (a NaN observation, or NaN weights) makes one, and the metrics
    (which skip the NaN c_v of ended episodes) would silently drop those decisions. Raises
    ``FloatingPointError`` counting them and naming the first."""
    bad = (action_TN >= 0) & ~torch.isfinite(cv_TN)
    if bool(bad.any()):
        t, e = (int(i) for i in bad.nonzero()[0])
        where = "" if ood_speed is None else f" (out of distribution, {ood_speed:g} m/s)"
        raise FloatingPointError(
            f"{int(bad.any(0).sum())} of {bad.shape[1]} test episodes{where} reached decisions with non-finite "
            f"Q-values ({int(bad.sum())} decisions, the first: episode {e}, decision {t}): their observations or "
            "the networks hold NaN or infinite values; no metrics are computed from them")


def suggest_cv_safe(cv_values: np.ndarray, *, margin: float = 4 / 3, percentile: float = 99.0) -> float:
    """The paper's rule, automated: c_v^safe a margin above the in-distribution 99th percentile of the
    chosen action's c_v (the paper saw 0.15 and chose 0.2, a margin of 4/3), rounded up to 0.01."""
    if cv_values.size == 0:
        raise ValueError("suggest_cv_safe needs at least one c_v value")
    raw = float(np.percentile(cv_values, percentile)) * margin
    return max(0.01, math.ceil(raw * 100 - 1e-9) / 100)


def roc_auc(positive: np.ndarray, negative: np.ndarray) -> float:
    """Area under the ROC curve of a score separating ``positive`` from ``negative`` (Mann-Whitney U,
    ties counted half). NaN when either side is empty."""
    pos, neg = np.asarray(positive, float), np.asarray(negative, float)
    if pos.size == 0 or neg.size == 0:
        return float("nan")
    allv = np.concatenate([pos, neg])
    order = allv.argsort(kind="mergesort")
    ranks = np.empty_like(allv)
    sorted_v = allv[order]
    # average ranks over ties
    i = 0
    while i < len(sorted_v):
        j = i
        while j + 1 < len(sorted_v) and sorted_v[j + 1] == sorted_v[i]:
            j += 1
        ranks[order[i:j + 1]] = (i + j) / 2 + 1
        i = j + 1
    u = ranks[: pos.size].sum() - pos.size * (pos.size + 1) / 2
    return float(u / (pos.size * neg.size))


class AgentFileError(ValueError):
    """An ``agent.pt`` that is missing, empty or not one written by training (the message names the file)."""


def read_agent_file(path: str | os.PathLike) -> dict:
    """The contents of an ``agent.pt`` (``net``, ``config``, ``step``), loaded with ``weights_only=True``
    (tensors and plain containers only: a file cannot run code). ``path`` may be a run folder."""
    path = Path(path)
    if path.is_dir():
        path = path / "agent.pt"
    if not path.is_file():
        raise AgentFileError(f"{path}: no such agent file")
    if path.stat().st_size == 0:
        raise AgentFileError(f"{path} is empty (0 bytes)")
    try:
        blob = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # noqa: BLE001 - any failure to read means "not an agent file"
        first = str(e).strip().splitlines()[0] if str(e).strip() else ""
        raise AgentFileError(f"{path} is not an agent file written by training ({type(e).__name__}: {first[:120]})") from None
    if not (isinstance(blob, dict) and {"net", "config", "step"} <= set(blob) and isinstance(blob["config"], dict)):
        keys = sorted(blob) if isinstance(blob, dict) else type(blob).__name__
        raise AgentFileError(f"{path} is not an agent file written by training (it holds {keys}, "
                             "not net/config/step)")
    return blob


def load_agent(path: str | os.PathLike) -> tuple[EnsembleQNetwork, Config]:
    """Load an ``agent.pt`` written by training (networks only) and the config that built it
    (:func:`read_agent_file`: ``weights_only=True``); :class:`AgentFileError` names a bad file."""
    path = Path(path)
    if path.is_dir():
        path = path / "agent.pt"
    blob = read_agent_file(path)
    c = blob["config"]
    try:
        agent = dict(c["agent"])
        if isinstance(agent.get("network", {}), dict):
            # files written before agent.network.init existed (2a1ea18) were all trained with torch's init;
            # the schema's default (xavier_normal) would misreport them
            agent["network"] = {"init": "torch", **agent.get("network", {})}
        cfg = Config(
            env=IntersectionConfig(**c["env"]),
            agent=AgentConfig(**agent),  # its network dict becomes a NetworkConfig in __post_init__
            evaluation=EvaluationConfig(**c["evaluation"]),
            seed=c["seed"],
            experiment_name=c["experiment_name"],
        )
        net = make_network(cfg.agent)
        net.load_state_dict(blob["net"])
    except (KeyError, TypeError, ValueError, RuntimeError) as e:
        first = str(e).strip().splitlines()[0] if str(e).strip() else ""
        raise AgentFileError(f"{path} does not hold a loadable agent ({type(e).__name__}: {first[:160]})") from None
    for name, value in net.state_dict().items():  # NaN weights give NaN Q-values and c_v: name them here
        if value.is_floating_point() and not bool(torch.isfinite(value).all()):
            bad = int((~torch.isfinite(value)).sum())
            raise AgentFileError(f"{path} holds non-finite weights ({bad} of {value.numel()} values of {name} are "
                                 f"NaN or infinite, step {blob.get('step')}): the networks cannot be evaluated")
    net.eval()
    return net, cfg


def evaluate_agent(net: EnsembleQNetwork, cfg: Config, *, cv_safe: float | None = None,
                   ood_speeds: Sequence[float] | None = None) -> dict[str, Any]:
    """The full evaluation of a trained agent (paper Sect. IV-A/B, Fig. 5-8).

    In distribution: without the criterion, with ``cv_safe`` (default ``agent.cv_safe``) and with the
    suggested value; out of distribution: the same three policies at each speed of ``ood_speeds``.
    Also the c_v percentiles, the c_v trace before each collision, an account of each in-distribution
    collision of the gated policies (:meth:`Episodes.collision_account`), and ROC AUCs of the per-episode
    maximum c_v for separating collision episodes (in distribution) and OOD episodes from normal ones.
    """
    ecfg = cfg.evaluation
    ts = TestSet(cfg.env, ecfg)
    cv_safe = cfg.agent.cv_safe if cv_safe is None else cv_safe
    speeds = list(ecfg.ood_speeds if ood_speeds is None else ood_speeds)
    ensemble = cfg.agent.num_members > 1

    plain = ts.run(net)
    suggested = suggest_cv_safe(plain.cv_values(), margin=ecfg.suggest_margin) if ensemble else math.inf
    policies = {"greedy": math.inf}
    if ensemble:
        policies |= {"gated": cv_safe, "gated_suggested": suggested}
    result: dict[str, Any] = {
        "agent": cfg.agent.name,
        "cv_safe": cv_safe,
        "suggested_cv_safe": suggested,
        "num_episodes": ecfg.num_episodes,
        "in_distribution": {"greedy": plain.metrics(ecfg.cv_percentiles)},
        "ood": {},
        "cv_by_ego_motion": plain.cv_by_ego_motion(),  # in distribution, policy without the criterion
        "cv_by_situation": plain.cv_by_situation(),  # the same, by where the ego was
        "cv_tail": plain.cv_tail(),  # the same: the top 1 %'s mean and std against the rest's
        "value_calibration": plain.value_calibration(cfg.agent.gamma),  # Q at the start vs the return got
        "cv_before_collision": plain.cv_before_collisions(),
        "cv_before_collision_ood": {},  # speed -> traces, policy without the criterion
    }
    result["gated_collisions"] = {}  # in distribution: each collision of a gated policy, beside the plain one
    for name, thr in policies.items():
        if name != "greedy":
            eps = ts.run(net, cv_safe=thr)
            result["in_distribution"][name] = eps.metrics(ecfg.cv_percentiles)
            result["gated_collisions"][name] = eps.collision_account(plain, fallback_decel=cfg.env.fallback_max_decel)
    ood_max_cv = []
    for v in speeds:
        row = {}
        for name, thr in policies.items():
            eps = ts.run(net, cv_safe=thr, ood_speed=v)
            row[name] = eps.metrics(ecfg.cv_percentiles)
            if name == "greedy":
                ood_max_cv.append((v, eps.max_cv(), eps.collision))
                result["cv_before_collision_ood"][f"{v:g}"] = eps.cv_before_collisions()
        result["ood"][f"{v:g}"] = row
    id_max = plain.max_cv()
    beyond = [m for v, m, _ in ood_max_cv if v > cfg.env.other_speed_max]
    # every greedy episode (in distribution and at every OOD speed): collision episodes vs the others
    all_max = np.concatenate([id_max, *[m for _, m, _ in ood_max_cv]])
    all_col = np.concatenate([plain.collision, *[c for _, _, c in ood_max_cv]])
    result["auc"] = {
        "collision_vs_normal": roc_auc(id_max[plain.collision], id_max[~plain.collision]),
        "collision_vs_normal_all_sets": roc_auc(all_max[all_col], all_max[~all_col]),
        "ood_vs_in_distribution": roc_auc(np.concatenate(beyond) if beyond else np.array([]), id_max),
        "ood_vs_in_distribution_by_speed": {f"{v:g}": roc_auc(m, id_max) for v, m, _ in ood_max_cv},
    }
    return result


def render_episode(net: EnsembleQNetwork, cfg: Config, path: str | os.PathLike, *, episode: int = 0,
                   cv_safe: float = math.inf, ood_speed: float | None = None, fps: int = 4) -> int:
    """Write test episode ``episode`` (of the fixed test set) as a GIF, each frame showing the chosen
    action and its c_v; returns the number of frames."""
    from rpf_torchrl.envs import save_gif

    n = cfg.evaluation.num_episodes
    if not 0 <= episode < n:
        raise ValueError(f"episode={episode} is outside [0, {n - 1}] (evaluation.num_episodes={n})")
    env_cfg = cfg.env if ood_speed is None else replace(cfg.env, ood_speed=float(ood_speed))
    env = IntersectionEnv(env_cfg, batch_size=[n], seed=cfg.evaluation.seed)
    actor = make_gated_actor(net, cv_safe=cv_safe)
    frames = []
    with torch.no_grad():
        td = env.reset()
        hz = decision_hz(env_cfg)
        for t in range(max_decisions(env_cfg)):
            td = actor(td)
            a = int(td["action"][episode])
            text = f"t={t / hz:5.2f} s  {ACTION_NAMES[a]}  c_v={float(td['action_cv'][episode]):.3f}"
            frames.append(env.render(index=episode, text=text))
            td = env.step(td)
            nxt = td["next"]
            if bool(nxt["done"][episode]):
                outcome = "collision" if bool(nxt["collision"][episode]) else (
                    "goal" if bool(nxt["goal_reached"][episode]) else "timeout")
                frames.append(env.render(index=episode, text=f"{text}  -> {outcome}"))
                break
            td = nxt.exclude("reward", "done", "terminated", "truncated")
    save_gif(frames, path, fps=fps)
    return len(frames)


def write_results(result: dict[str, Any], out_dir: str | os.PathLike, stem: str = "evaluation") -> tuple[Path, Path]:
    """Write the result as JSON and a flat CSV (one row per distribution x policy).

    Each file is written beside itself and renamed into place, the CSV first: a write interrupted at any point
    leaves the previous files whole (or none), never a truncated JSON that the next ``evaluate`` cannot parse.
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    jpath, cpath = out_dir / f"{stem}.json", out_dir / f"{stem}.csv"
    rows = []
    for name, m in result["in_distribution"].items():
        rows.append({"distribution": "in", "speed": "", "policy": name, **m})
    for v, row in result["ood"].items():
        for name, m in row.items():
            rows.append({"distribution": "ood", "speed": v, "policy": name, **m})

    def write_csv(f):
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)

    _write_replacing(cpath, write_csv, newline="")
    _write_replacing(jpath, lambda f: json.dump(result, f, indent=2))
    return jpath, cpath


def _write_replacing(path: Path, write, **open_kw) -> None:
    """Write ``path`` through ``write(file)`` into a fresh temporary file beside it (a new random name,
    created exclusively: a link already in the folder is never followed), then rename it over ``path``."""
    from rpf_torchrl.checkpoint import replacing

    with replacing(path, "w", **open_kw) as f:
        write(f)


__all__ = ["AgentFileError", "Episodes", "decision_hz", "max_decisions", "TestSet", "evaluate_agent", "load_agent",
           "read_agent_file", "render_episode", "roc_auc", "suggest_cv_safe", "write_results"]
