"""``scripts/bench.py train``: environment steps per second of the whole training loop with updates
(collector, replay, one K-member update per step, target update), RPF (K=10) beside DQN (K=1) in
the same run, and the projected wall time of the paper's 3M-step run. ``--compare-replay-read`` also
times each agent with the replay memory read by indexing the whole stored TensorDict (what TorchRL's
``LazyTensorStorage.get`` does; the same keys and values) instead of one gather per key read, in the same run.

The clock runs only after ``learning_starts`` (every step then carries an update) and excludes the
evaluations; see ``time/steps_per_second`` in a run's ``train_log.csv`` for the same figure in training.
"""

from __future__ import annotations

import argparse
import contextlib
import tempfile
from typing import Sequence
from unittest import mock

import torch
from tensordict import TensorDict

from rpf_torchrl.data import PopulationReplayBuffer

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
    prefill: int = 0,
) -> float:
    """Environment steps per second of the training loop, with updates, after ``warmup`` steps without
    them, summed over the seeds of a population (``seeds``; ``None``: one run of seed 0);
    ``overrides``: further Hydra overrides, e.g. ``training.updates_per_step=0.25``; ``prefill``: synthetic
    transitions stored in every replay buffer before the run (random observations), so that sampling
    reads a buffer of that size (the paper's runs sample from a full 500k buffer after 500k steps)."""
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
        if prefill:
            _prefill(trainer, prefill)
        trainer.run()
        rows = [r for r in trainer.train_rows[0] if r["step"] > warmup]
    per_seed = sum(r["time/steps_per_second"] for r in rows) / len(rows)
    return per_seed * len(trainer.seeds)


def _prefill(trainer: Trainer, n: int) -> None:
    from rpf_torchrl.train import PRIOR_KEYS, REPLAY_KEYS

    one = trainer.env.fake_tensordict()[:1].select(*REPLAY_KEYS)
    S = len(trainer.seeds)
    td = one.expand(S, n).clone()
    td["observation"].uniform_(-1, 1)
    td["next", "observation"].uniform_(-1, 1)
    td["next", "truncated"].zero_()
    if trainer.net.prior is not None:
        p = trainer.net.prior_values(td["observation"][:, 0])  # [S, K, A] (a row of each seed)
        shape = (S, n, *p.shape[1:])
        td.set(PRIOR_KEYS[0], torch.randn(shape))
        td.set(PRIOR_KEYS[1], torch.randn(shape))
    trainer.replay.extend(td)


def _torchrl_read(replay: PopulationReplayBuffer, slots: torch.Tensor) -> dict:
    # TorchRL/tensordict's generic read: the whole stored TensorDict indexed with the [S K, M] slots
    keys = replay._read_keys()
    data = TensorDict(dict(replay._leaves), batch_size=[replay.num_seeds * replay.capacity])[slots]
    return {key: data.get(key) for key in keys}


def torchrl_replay_read():
    """Context in which the trainer's replay memory is read by indexing the whole stored TensorDict."""
    return mock.patch.object(PopulationReplayBuffer, "_gather", _torchrl_read)


def main(argv=None) -> dict[str, float]:
    p = argparse.ArgumentParser(prog="bench.py train")
    p.add_argument("--steps", type=int, default=4000, help="timed steps (with updates) per agent")
    p.add_argument("--warmup", type=int, default=1000, help="steps before updates start (not timed)")
    p.add_argument("--num-envs", type=int, default=1)
    p.add_argument("--steps-per-collect", type=int, default=1)
    p.add_argument("--prefill", type=int, default=0,
                   help="synthetic transitions stored in the replay buffer before the run (e.g. 500000: a full buffer)")
    p.add_argument("--compare-replay-read", action="store_true",
                   help="also time each agent with TorchRL's own storage read (same run)")
    p.add_argument("overrides", nargs="*", help="Hydra overrides for both agents, e.g. agent.batch_size=128")
    a = p.parse_args(argv)
    out = {}
    reads = ("gather", "torchrl") if a.compare_replay_read else ("gather",)
    for agent in ("rpf", "dqn"):
        for read in reads:
            with torchrl_replay_read() if read == "torchrl" else contextlib.nullcontext():
                sps = measure(agent, steps=a.steps, warmup=a.warmup, num_envs=a.num_envs,
                              steps_per_collect=a.steps_per_collect, overrides=a.overrides, prefill=a.prefill)
            out[agent if read == "gather" else f"{agent}_torchrl_read"] = sps
        if a.compare_replay_read:
            print(f"{agent:4s} gather read {out[agent]:6.0f} vs whole-TensorDict read "
                  f"{out[f'{agent}_torchrl_read']:6.0f} env steps/s: {out[agent] / out[f'{agent}_torchrl_read']:.3f}x")
    for agent in ("rpf", "dqn"):
        sps = out[agent]
        print(f"{agent:4s} training loop: {sps:8.0f} env steps/s with updates"
              f"  -> 3M steps in {3e6 / sps / 3600:5.2f} h (target for rpf: >= 1000 steps/s, < 1 h)")
    print(f"rpf / dqn throughput ratio: {out['rpf'] / out['dqn']:.2f}")
    return out


if __name__ == "__main__":
    main()
