"""Simulator throughput: IntersectionEnv at B = 1, 64, 1024 against highway-env's intersection-v0.

Both run in the same process, one after the other, at 25 Hz simulation / 4 Hz decisions:

* ours: ``env.step_and_maybe_reset`` (the collector's path, auto-resets included) with random
  actions in {take way, give way, follow car 1} (always legal); a batched step counts B decisions;
* highway-env ``intersection-v0`` (``simulation_frequency=25, policy_frequency=4``, 4 other
  vehicles, no new spawns, Kinematics observation of 5 vehicles, no rendering): ``env.step``
  with random actions, resets excluded from the timing (it is re-drawn until it has 4 others).

Usage: ``python scripts/bench.py env [--seconds 2] [--batch-sizes 1 64 1024] [--backend jit]``
or ``python -m rpf_torchrl.benchmarks.env``.
"""

from __future__ import annotations

import argparse
import time
import warnings
from typing import List, Optional

import torch

__all__ = ["main", "bench_ours", "bench_highway"]


def bench_ours(batch_size: int, seconds: float, backend: str = "jit", seed: int = 0) -> float:
    """Decisions per second of IntersectionEnv with ``batch_size`` rows."""
    from rpf_torchrl.envs import IntersectionEnv

    env = IntersectionEnv(batch_size=[batch_size], seed=seed, backend=backend)
    g = torch.Generator().manual_seed(seed)
    actions = torch.randint(0, 3, (64, batch_size), generator=g)
    td = env.reset()
    for i in range(20):  # warm-up (TorchScript profiling runs, allocator)
        td["action"] = actions[i % 64]
        _, td = env.step_and_maybe_reset(td)
    n = 0
    t0 = time.perf_counter()
    while True:
        for _ in range(10):
            td["action"] = actions[n % 64]
            _, td = env.step_and_maybe_reset(td)
            n += 1
        el = time.perf_counter() - t0
        if el >= seconds:
            break
    return n * batch_size / el


def bench_highway(seconds: float, n_others: int = 4, seed: int = 0) -> tuple[float, float]:
    """(decisions per second, mean number of other vehicles) of highway-env's intersection-v0."""
    import gymnasium as gym
    import highway_env  # noqa: F401  (registers the envs)

    warnings.filterwarnings("ignore")
    env = gym.make("intersection-v0", render_mode=None)
    env.unwrapped.configure(
        {
            "simulation_frequency": 25,
            "policy_frequency": 4,
            "initial_vehicle_count": 10,
            "spawn_probability": 0.0,
            "duration": 20,
            "observation": {
                "type": "Kinematics",
                "vehicles_count": n_others + 1,
                "features": ["presence", "x", "y", "vx", "vy", "cos_h", "sin_h"],
                "absolute": True,
                "flatten": False,
                "observe_intentions": False,
            },
        }
    )
    env.action_space.seed(seed)
    rng_seed = [seed]

    def reset():
        while True:
            env.reset(seed=rng_seed[0])
            rng_seed[0] += 1
            road = env.unwrapped.road
            ego = env.unwrapped.controlled_vehicles
            others = [v for v in road.vehicles if v not in ego]
            if len(others) >= n_others:
                road.vehicles[:] = list(ego) + others[:n_others]
                return

    reset()
    for _ in range(5):
        env.step(env.action_space.sample())
    reset()
    n, busy, count = 0, 0.0, 0
    while busy < seconds:
        a = env.action_space.sample()
        t = time.perf_counter()
        _, _, term, trunc, _ = env.step(a)
        busy += time.perf_counter() - t
        n += 1
        count += len(env.unwrapped.road.vehicles) - 1
        if term or trunc:
            reset()
    env.close()
    return n / busy, count / n


def main(argv: Optional[List[str]] = None) -> dict:
    p = argparse.ArgumentParser(prog="bench.py env", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--seconds", type=float, default=2.0, help="measuring time per figure (s)")
    p.add_argument("--batch-sizes", type=int, nargs="+", default=[1, 64, 1024])
    p.add_argument("--backend", default="jit", choices=["eager", "jit", "compile"])
    p.add_argument("--threads", type=int, default=1, help="torch.set_num_threads (default 1: one core)")
    p.add_argument("--no-highway", action="store_true", help="skip highway-env")
    args = p.parse_args(argv)
    if args.seconds <= 0:
        p.error(f"--seconds={args.seconds} must be > 0")
    if any(b < 1 for b in args.batch_sizes):
        p.error(f"--batch-sizes={args.batch_sizes} must be >= 1")
    torch.set_num_threads(args.threads)
    results: dict = {}
    if not args.no_highway:
        hw, n_others = bench_highway(args.seconds)
        results["highway"] = hw
        print(f"highway-env intersection-v0 (25/4 Hz, {n_others:.2f} others avg): {hw:10.0f} decisions/s")
    for b in args.batch_sizes:
        ours = bench_ours(b, args.seconds, backend=args.backend)
        results[b] = ours
        ratio = f"  = {ours / results['highway']:8.1f} x highway-env" if "highway" in results else ""
        print(f"IntersectionEnv B={b:<5d} ({args.backend}, {args.threads} thread): {ours:10.0f} decisions/s{ratio}")
    return results


if __name__ == "__main__":  # pragma: no cover
    main()
