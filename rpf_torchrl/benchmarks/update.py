"""Benchmark of one ensemble update, against its peers, all measured in the same run.

Figures (each an update = sample a member-aligned batch from a replay buffer, loss, backward, Adam step,
target-updater step):

* ``batched K``   one K-member update, all members in one batched computation ([K, M] batch), the
                  frozen prior's values read from the batch (stored at insertion: the training default);
* ``prior run K`` the same update running the prior network on the sampled states instead (peer of
                  ``batched K``; its batch gathers the stored priors too, which it does not use);
* ``ensemble target K``  the same update with ``target_action="ensemble"`` (every member's online f on
                  every member's s', the mean prior at s' from the stored priors; peer of ``batched K``,
                  information: what the option costs);
* ``loop K×1``    the same work as a Python loop over K separate K=1 networks, each with its own
                  loss and optimiser (peer of ``batched K``; target: batched ≥ 4× faster);
* ``single K=1``  one K=1 update (peer of ``batched K``; target: ``batched K`` ≤ 2× it);
* ``DQN``         for information, the DQN baseline's update (K=1, no prior, p_add=1);
* ``sample``      sampling alone, [K, M] from a full buffer of ``--capacity`` transitions (peer:
                  ``batched K``; target: < 10 % of it).
* ``Adam, subnormal moments``  one Adam step of the K-member network whose first moments are 30 %
                  subnormal (what weights that rarely get a gradient reach in training, their moments
                  decaying by β1 per update), with subnormals flushed (``torch.set_flush_denormal``, what
                  the trainer does) and not (peer; information).

All buffers are full, hold ``--capacity`` synthetic transitions with the env's keys, and return only the
keys the loss reads (``sample_keys=loss.in_keys``).

The measurements are interleaved (one repeat of each figure in turn), so that load from other processes
on a shared machine hits every figure alike; the median of the repeats is reported.

Run: ``python -m rpf_torchrl.benchmarks.update`` (or ``scripts/bench.py update``); ``--help`` for options.
"""

from __future__ import annotations

import argparse
import statistics
import time
from typing import Callable, Sequence

import torch
from tensordict import TensorDict

from rpf_torchrl.data import BootstrapReplayBuffer
from rpf_torchrl.modules import EnsembleQNetwork
from rpf_torchrl.objectives import make_loss_and_updater, update_step
from rpf_torchrl.train import PRIOR_KEYS, flush_denormal_enabled, select_priors

from rpf_torchrl.layout import N_ACTIONS, OBS_DIM  # noqa: E402


def synthetic_transitions(n: int, *, generator: torch.Generator, prior_members: int = 0) -> TensorDict:
    """``n`` random transitions with the env's keys and shapes (observations in [-1, 1]); with
    ``prior_members`` K > 0 also stored prior values ``[n, K, A]`` at s and s' (what training stores)."""
    g = generator
    priors = {}
    if prior_members:
        priors = {key: torch.randn(n, prior_members, N_ACTIONS, generator=g) for key in PRIOR_KEYS}

    def obs():
        return torch.rand(n, OBS_DIM, generator=g) * 2 - 1

    def flag(p=0.0):
        return torch.rand(n, 1, generator=g) < p

    terminated = flag(0.02)
    return TensorDict(
        {
            "observation": obs(),
            "action_mask": torch.rand(n, N_ACTIONS, generator=g) < 0.8,
            "action": torch.randint(N_ACTIONS, (n,), generator=g),
            "collision": flag(),
            "goal_reached": flag(),
            "ensemble_index": torch.randint(10, (n,), generator=g),
            ("collector", "traj_ids"): torch.randint(1000, (n,), generator=g),
            ("next", "observation"): obs(),
            ("next", "action_mask"): torch.rand(n, N_ACTIONS, generator=g) < 0.8,
            ("next", "reward"): torch.randn(n, 1, generator=g) * 0.1,
            ("next", "done"): terminated.clone(),
            ("next", "terminated"): terminated,
            ("next", "truncated"): flag(),
            ("next", "collision"): flag(),
            ("next", "goal_reached"): flag(),
            **priors,
        },
        batch_size=[n],
    )


def fill(rb: BootstrapReplayBuffer, n: int, *, seed: int, chunk: int = 100_000, prior_members: int = 0) -> None:
    g = torch.Generator().manual_seed(seed)
    done = 0
    while done < n:
        m = min(chunk, n - done)
        rb.extend(synthetic_transitions(m, generator=g, prior_members=prior_members))
        done += m


class _Agent:
    """A network + loss + target updater + Adam + the buffer it samples from."""

    def __init__(
        self,
        num_members: int,
        rb: BootstrapReplayBuffer,
        *,
        lr: float,
        interval: int,
        prior_scale: float = 1.0,
        stored_prior: bool = False,
        target_action: str = "member",
    ) -> None:
        self.net = EnsembleQNetwork(num_members=num_members, prior_scale=prior_scale)
        self.loss, self.updater, self.optim = make_loss_and_updater(self.net, lr=lr, target_update_interval=interval,
                                                                    target_action=target_action)
        self.rb = rb
        self.stored_prior = stored_prior
        self.ensemble = target_action == "ensemble"

    def update(self) -> None:
        batch = self.rb.sample()
        if self.stored_prior:  # what Trainer._sample does
            select_priors(batch, self.net.num_members, ensemble_mean=self.ensemble)
        else:  # the prior network runs in the update
            for key in PRIOR_KEYS:
                batch.pop(key, None)
        update_step(batch, self.loss, self.optim, self.updater)


class _SubnormalAdam:
    """An Adam step of a K-member network whose first moments are ``share`` subnormal, their gradients
    zero (weights that rarely get a gradient), optionally with subnormals flushed during the step."""

    def __init__(self, num_members: int, *, flush: bool, share: float = 0.3, seed: int = 0) -> None:
        g = torch.Generator().manual_seed(seed)
        net = EnsembleQNetwork(num_members=num_members)
        self.params = [p for p in net.parameters() if p.requires_grad]
        self.optim = torch.optim.Adam(self.params, lr=5e-4)
        self.rare = []
        for p in self.params:
            rare = torch.rand(p.shape, generator=g) < share
            p.grad = torch.randn(p.shape, generator=g).masked_fill_(rare, 0.0)
            self.rare.append(rare)
        self.optim.step()  # creates the moments
        self.flush, self.steps = flush, 0

    def step(self) -> None:
        if self.steps % 100 == 0:  # 1.1e-38 * 0.9^n stays subnormal (> 1.4e-45) for 150 steps
            for p, rare in zip(self.params, self.rare):
                self.optim.state[p]["exp_avg"].masked_fill_(rare, 1.1e-38)
        self.steps += 1
        before = flush_denormal_enabled()
        torch.set_flush_denormal(self.flush)
        try:
            self.optim.step()
        finally:
            torch.set_flush_denormal(before)


def _time(fn: Callable[[], object]) -> float:
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


def run(
    *,
    num_members: int = 10,
    batch_size: int = 32,
    capacity: int = 500_000,
    repeats: int = 200,
    warmup: int = 20,
    threads: int | None = None,
    seed: int = 0,
) -> dict[str, dict[str, float]]:
    """Measure the four figures; returns ``{name: {"median_s", "min_s"}}`` and prints a table."""
    if threads is not None:
        torch.set_num_threads(threads)
    torch.manual_seed(seed)
    K, M = num_members, batch_size

    t0 = time.perf_counter()
    big = BootstrapReplayBuffer(capacity=capacity, num_members=K, p_add=0.5, batch_size=M, seed=seed)
    fill(big, capacity, seed=seed, prior_members=K)
    # K=1 buffer of the same size for the single update and the loop (shared by the loop's members:
    # sampling from one buffer per member would cost the same).
    small = BootstrapReplayBuffer(capacity=capacity, num_members=1, p_add=0.5, batch_size=M, seed=seed + 1)
    fill(small, capacity, seed=seed + 1)
    fill_s = time.perf_counter() - t0

    interval = 20_000
    batched = _Agent(K, big, lr=5e-4, interval=interval, stored_prior=True)
    prior_run = _Agent(K, big, lr=5e-4, interval=interval)
    ensemble = _Agent(K, big, lr=5e-4, interval=interval, stored_prior=True, target_action="ensemble")
    # sample only what the loss reads (everything stays stored)
    big.sample_keys = list(batched.loss.in_keys) + list(PRIOR_KEYS)
    small.sample_keys = list(batched.loss.in_keys)
    loop = [_Agent(1, small, lr=5e-4, interval=interval) for _ in range(K)]
    single = _Agent(1, small, lr=5e-4, interval=interval)
    # informational: the DQN baseline's update (K=1, no prior, p_add=1)
    dqn_rb = BootstrapReplayBuffer(capacity=capacity, num_members=1, p_add=1.0, batch_size=M, seed=seed + 2)
    fill(dqn_rb, capacity, seed=seed + 2)
    dqn = _Agent(1, dqn_rb, lr=5e-4, interval=interval, prior_scale=0.0)
    dqn_rb.sample_keys = list(batched.loss.in_keys)

    def loop_update():
        for agent in loop:
            agent.update()

    figures: dict[str, Callable[[], object]] = {
        f"batched K={K}": batched.update,
        f"prior run K={K}": prior_run.update,
        f"ensemble target K={K}": ensemble.update,
        f"loop {K}×(K=1)": loop_update,
        "single K=1": single.update,
        f"sample [{K},{M}] from {len(big):,}": big.sample,
        "DQN baseline (K=1, β=0)": dqn.update,
        f"Adam K={K}, 30% subnormal moments": _SubnormalAdam(K, flush=False, seed=seed).step,
        f"Adam K={K}, the same, flushed": _SubnormalAdam(K, flush=True, seed=seed).step,
    }
    for fn in figures.values():
        for _ in range(warmup):
            fn()
    times: dict[str, list[float]] = {name: [] for name in figures}
    for _ in range(repeats):
        for name, fn in figures.items():
            times[name].append(_time(fn))
    stats = {name: {"median_s": statistics.median(v), "min_s": min(v)} for name, v in times.items()}

    names = list(figures)
    b, ag, ens, lp, s1, smp, dqn_s, sub, flushed = (stats[n]["median_s"] for n in names)

    def verdict(target: str, ok: bool) -> str:
        return f"target {target}: " + ("ok" if ok else "MISSED")

    rows = [
        (names[0], stats[names[0]], "", ""),
        (names[1], stats[names[1]], f"stored prior is {ag / b:.2f}× faster", "(information)"),
        (names[2], stats[names[2]], f"costs {ens / b:.2f}× batched", "(information)"),
        (names[3], stats[names[3]], f"batched is {lp / b:.1f}× faster", verdict("≥ 4×", lp / b >= 4)),
        (names[4], stats[names[4]], f"batched costs {b / s1:.2f}× it", verdict("≤ 2×", b / s1 <= 2)),
        (names[5], stats[names[5]], f"{100 * smp / b:.1f}% of a batched update", verdict("< 10%", smp / b < 0.10)),
        (names[6], stats[names[6]], f"batched costs {b / dqn_s:.2f}× it", "(information)"),
        (names[7], stats[names[7]], "", ""),
        (names[8], stats[names[8]], f"flushing is {sub / flushed:.1f}× faster", "(information; the trainer flushes)"),
    ]
    print(
        f"update benchmark: K={K}, M={M}, torch {torch.__version__}, threads={torch.get_num_threads()}, "
        f"repeats={repeats} (interleaved, median; min in brackets), buffers filled in {fill_s:.1f}s"
    )
    width = max(len(r[0]) for r in rows)
    for name, st, ratio, target in rows:
        median_ms, min_ms = st["median_s"] * 1e3, st["min_s"] * 1e3
        print(f"  {name:<{width}}  {median_ms:8.3f} ms  [{min_ms:7.3f}]  {ratio:<28} {target}")
    return stats


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="bench.py update", description=__doc__.split("\n\n")[0])
    parser.add_argument("--members", type=int, default=10, help="K (default 10)")
    parser.add_argument("--batch-size", type=int, default=32, help="M per member (default 32)")
    parser.add_argument("--capacity", type=int, default=500_000, help="size of the full K-member buffer")
    parser.add_argument("--repeats", type=int, default=200)
    parser.add_argument("--warmup", type=int, default=20)
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's, = cores)")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    run(
        num_members=args.members,
        batch_size=args.batch_size,
        capacity=args.capacity,
        repeats=args.repeats,
        warmup=args.warmup,
        threads=args.threads,
        seed=args.seed,
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
