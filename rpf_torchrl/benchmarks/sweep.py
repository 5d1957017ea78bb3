"""``scripts/bench.py sweep``: a population of seeds against the same seeds as separate runs, measured in
one run, and the projected wall time of the paper's whole sweep (5 seeds × RPF and DQN × 3M steps).

For each agent (RPF K=10, DQN), on one core each way:

* ``population`` — one process training ``--seeds`` agents in lockstep (``training.seeds``); its
  aggregate throughput is the sum over seeds of env steps per second;
* ``separate`` — the same seeds as separate runs, one after the other on the same core; their aggregate
  throughput is the number of steps of all runs over the time all of them take (the harmonic mean of their
  rates: separate processes sharing one core share its time).

Both use the paper's training loop (Algorithm 1: one environment step per agent, then one update of every
member; ``num_envs=1, steps_per_collect=1``) and count only steps with updates (after a warm-up without
them), evaluations excluded. The projection adds the evaluations (one 100-episode test-set evaluation
timed here, times the paper's 61 per seed) and assumes the RPF and the DQN population run side by side,
one per core.
"""

from __future__ import annotations

import argparse
import time

import torch

from rpf_torchrl.benchmarks.train import measure
from rpf_torchrl.config import EvaluationConfig
from rpf_torchrl.envs import IntersectionConfig

PAPER_STEPS = 3_000_000
PAPER_EVALUATIONS = PAPER_STEPS // 50_000 + 1  # every 50k steps and at step 0


def evaluation_seconds(agent: str, *, episodes: int = 100) -> float:
    """Wall time of one evaluation of one agent on the fixed test set (``episodes`` episodes)."""
    from rpf_torchrl.evaluation import TestSet
    from rpf_torchrl.modules import EnsembleQNetwork

    net = EnsembleQNetwork(num_members=10) if agent == "rpf" else EnsembleQNetwork(num_members=1, prior_scale=0.0)
    test = TestSet(IntersectionConfig(), EvaluationConfig(num_episodes=episodes))
    test.evaluate(net)  # warm-up (TorchScript)
    t0 = time.perf_counter()
    test.evaluate(net)
    return time.perf_counter() - t0


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(prog="bench.py sweep", description=__doc__.split("\n\n")[0])
    p.add_argument("--seeds", type=int, default=5, help="population size S (seeds 0..S-1)")
    p.add_argument("--steps", type=int, default=3000, help="timed steps per seed (with updates)")
    p.add_argument("--warmup", type=int, default=1000, help="steps per seed before updates start (not timed)")
    p.add_argument("--num-envs", type=int, default=1, help="environments per seed")
    p.add_argument("--steps-per-collect", type=int, default=1)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--eval-episodes", type=int, default=100, help="episodes of the timed evaluation (scaled to 100)")
    p.add_argument("overrides", nargs="*", help="Hydra overrides for every run")
    a = p.parse_args(argv)
    torch.set_num_threads(a.threads)
    seeds = list(range(a.seeds))
    kw = dict(steps=a.steps, warmup=a.warmup, num_envs=a.num_envs, steps_per_collect=a.steps_per_collect,
              overrides=[f"training.num_threads={a.threads}", *a.overrides])
    out: dict = {}
    for agent in ("rpf", "dqn"):
        pop = measure(agent, seeds=seeds, **kw)
        rates = [measure(agent, **{**kw, "overrides": [*kw["overrides"], f"seed={s}"]}) for s in seeds]
        separate = len(rates) / sum(1.0 / r for r in rates)
        out[agent] = {"population": pop, "separate": separate, "eval_s": evaluation_seconds(agent, episodes=a.eval_episodes) * 100 / a.eval_episodes}
        print(f"{agent}: population of {a.seeds}: {pop:7.0f} env steps/s | {a.seeds} separate runs: "
              f"{separate:7.0f} env steps/s | population / separate: {pop / separate:.2f}×"
              + ("  (target ≥ 3×: " + ("ok)" if pop / separate >= 3 else "MISSED)") if agent == "rpf" else ""),
              flush=True)
    total = a.seeds * PAPER_STEPS
    hours = {}
    for way in ("population", "separate"):
        per_agent = {ag: (total / o[way] + a.seeds * PAPER_EVALUATIONS * o["eval_s"]) / 3600 for ag, o in out.items()}
        # population: RPF on one core, DQN on the other; separate: 2·S runs spread over both cores
        hours[way] = max(per_agent.values()) if way == "population" else sum(per_agent.values()) / 2
    print(f"one evaluation (100 episodes): rpf {out['rpf']['eval_s']:.1f} s, dqn {out['dqn']['eval_s']:.1f} s")
    print(f"projected paper sweep ({a.seeds} seeds × rpf, dqn × 3M steps, 2 cores): populations "
          f"{hours['population']:.1f} h | separate runs {hours['separate']:.1f} h | "
          f"{hours['separate'] / hours['population']:.2f}× faster  (target ≤ 4 h: "
          + ("ok)" if hours["population"] <= 4 else "MISSED)"))
    out["projected_hours"] = hours
    return out


if __name__ == "__main__":
    main()
