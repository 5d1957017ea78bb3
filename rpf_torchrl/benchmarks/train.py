"""``scripts/bench.py train``: environment steps per second of the whole training loop with updates
(collector, replay, one K-member update per step, target update), RPF (K=10) beside DQN (K=1) in
the same run, and the projected wall time of the paper's 3M-step run.

The clock runs only after ``learning_starts`` (every step then carries an update) and excludes the
evaluations; see ``time/steps_per_second`` in a run's ``train_log.csv`` for the same figure in training.
"""

from __future__ import annotations

import argparse
import tempfile
from typing import Sequence

from rpf_torchrl.config import compose, to_config
from rpf_torchrl.train import Trainer


def measure(
    agent: str,
    *,
    steps: int,
    warmup: int,
    num_envs: int,
    steps_per_collect: int,
    seeds: Sequence[int] | None = None,
    overrides: Sequence[str] = (),
) -> float:
    """Environment steps per second of the training loop, with updates, after ``warmup`` steps without
    them, summed over the seeds of a population (``seeds``; ``None``: one run of seed 0);
    ``overrides``: further Hydra overrides, e.g. ``training.updates_per_step=0.25``."""
    batch = num_envs * steps_per_collect
    pop = [] if seeds is None else [f"training.seeds=[{','.join(str(s) for s in seeds)}]"]
    cfg = to_config(compose([
        f"agent={agent}",
        f"training.total_steps={warmup + steps}",
        f"training.learning_starts={warmup}",
        f"training.num_envs={num_envs}",
        f"training.steps_per_collect={steps_per_collect}",
        f"training.checkpoint_interval={batch * 10**6}",
        f"logger.log_interval={warmup}",
        "logger.backend=none",
        "logger.progress_bar=false",
        f"evaluation.interval={10**9}",
        "evaluation.num_episodes=1",
        *pop,
        *overrides,
    ]))
    with tempfile.TemporaryDirectory() as tmp:
        trainer = Trainer(cfg, tmp)
        trainer.run()
        rows = [r for r in trainer.train_rows[0] if r["step"] > warmup]
    per_seed = sum(r["time/steps_per_second"] for r in rows) / len(rows)
    return per_seed * len(trainer.seeds)


def main(argv=None) -> dict[str, float]:
    p = argparse.ArgumentParser(prog="bench.py train")
    p.add_argument("--steps", type=int, default=4000, help="timed steps (with updates) per agent")
    p.add_argument("--warmup", type=int, default=1000, help="steps before updates start (not timed)")
    p.add_argument("--num-envs", type=int, default=1)
    p.add_argument("--steps-per-collect", type=int, default=1)
    p.add_argument("overrides", nargs="*", help="Hydra overrides for both agents, e.g. agent.batch_size=128")
    a = p.parse_args(argv)
    out = {}
    for agent in ("rpf", "dqn"):
        out[agent] = measure(agent, steps=a.steps, warmup=a.warmup, num_envs=a.num_envs,
                             steps_per_collect=a.steps_per_collect, overrides=a.overrides)
    for agent, sps in out.items():
        print(f"{agent:4s} training loop: {sps:8.0f} env steps/s with updates"
              f"  -> 3M steps in {3e6 / sps / 3600:5.2f} h (target for rpf: >= 1000 steps/s, < 1 h)")
    print(f"rpf / dqn throughput ratio: {out['rpf'] / out['dqn']:.2f}")
    return out


if __name__ == "__main__":
    main()
