"""One training step of a population, part by part: run as a file by ``scripts/bench.py speed``.

    python step_worker.py AGENT SEEDS BLOCKS STEPS

imports whichever ``rpf_torchrl`` comes first on ``sys.path`` (``PYTHONPATH`` points it at a baseline checkout),
builds the paper's trainer (Algorithm 1: one environment step per seed, then one update of every member), warms
it past ``learning_starts`` and prints one JSON line: per part, the wall milliseconds of one step in the fastest
of ``BLOCKS`` blocks of ``STEPS`` steps (the minimum rejects the time other processes took). Only methods that
every checkout since round 2 has are used (``Trainer._collect/_store/_record_episodes/_sample``, the loss, the
optimiser, the updater).
"""

import json
import sys
import tempfile
import time


def main(agent: str, seeds: int, blocks: int, steps: int) -> dict:
    import torch

    from rpf_torchrl.config import compose, to_config
    from rpf_torchrl.train import Trainer

    torch.set_num_threads(1)
    cfg = to_config(compose([
        f"agent={agent}", "training.total_steps=1000000", "training.learning_starts=500",
        "training.checkpoint_interval=1000000", "logger.backend=none", "logger.progress_bar=false",
        "evaluation.interval=1000000", "evaluation.num_episodes=1",
        f"training.seeds=[{','.join(str(s) for s in range(seeds))}]",
    ]))
    with tempfile.TemporaryDirectory() as tmp:
        trainer = Trainer(cfg, tmp)
        torch.set_flush_denormal(True)  # as Trainer.run
        for _ in range(600):  # fill past the batch size
            trainer._store(trainer._collect())
        clock = time.perf_counter
        parts = ("collect", "store", "sample", "loss", "backward", "adam", "updater")

        def step(t: dict) -> None:
            c0 = clock()
            data = trainer._collect()
            c1 = clock()
            trainer._store(data)
            trainer._record_episodes(data)
            c2 = clock()
            batch = trainer._sample()
            c3 = clock()
            trainer.optim.zero_grad(set_to_none=True)
            out = trainer.loss(batch)
            c4 = clock()
            out["loss"].backward()
            c5 = clock()
            trainer.optim.step()
            c6 = clock()
            trainer.updater.step()
            c7 = clock()
            for name, a, b in zip(parts, (c0, c1, c2, c3, c4, c5, c6), (c1, c2, c3, c4, c5, c6, c7)):
                t[name] += b - a

        for _ in range(50):
            step(dict.fromkeys(parts, 0.0))
        best, best_total = None, float("inf")
        for _ in range(blocks):
            t = dict.fromkeys(parts, 0.0)
            t0 = clock()
            for _ in range(steps):
                step(t)
            total = clock() - t0
            if total < best_total:
                best_total, best = total, t
    out = {k: 1e3 * v / steps for k, v in best.items()}
    out["total"] = 1e3 * best_total / steps
    return out


if __name__ == "__main__":
    agent, seeds, blocks, steps = sys.argv[1], *map(int, sys.argv[2:5])
    print(json.dumps(main(agent, seeds, blocks, steps)), flush=True)
