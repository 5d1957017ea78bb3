"""``scripts/bench.py speed``: a population's training step part by part, this checkout beside a baseline
checkout in the same run; the step's arithmetic floor; the projected paper sweep; and each change measured
before and after in the same process.

    git worktree add ../base 673eed2             # the commit before round 3's speed work
    python scripts/bench.py speed --baseline ../base

* **Step, part by part** (``step_worker.py`` in a subprocess per checkout, the two alternating ``--reps``
  times; each figure the fastest block of all): collect (actor + ``env.step_and_maybe_reset``), store (prior
  values + replay write + episode records), sample, loss, backward, Adam, target updater; RPF and DQN, a
  population of ``--seeds`` and a single run. Printed as baseline ms | now ms | ratio.
* **Floor**: the matrix products of one RPF population step (acting, the prior at insertion, the update's
  three forward passes and its backward), each timed alone with ``torch.baddbmm``/``bmm`` at its own shape;
  their sum is the time of the step's arithmetic at the throughput these shapes get.
* **Projection**: the paper's sweep (``--seeds`` seeds × RPF and DQN × 3M steps, an evaluation every 50k)
  from this checkout's population steps, RPF on one core and DQN on the other.
* **Changes**: each measured both ways in this process — fused vs single-tensor Adam; one online forward
  over s and s′ together vs two; the loss's overhead over its bare network passes; the environment's
  TorchRL overhead over the simulator's ``_step``; the sample's gathers over its index draws; the actor's
  pass over every member against one over each agent's acting member only; with ``--compile``, the simulator
  and the loss under ``torch.compile``.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import torch

WORKER = Path(__file__).with_name("step_worker.py")
PARTS = ("collect", "store", "sample", "loss", "backward", "adam", "updater", "total")
PAPER_STEPS = 3_000_000
PAPER_EVALUATIONS = PAPER_STEPS // 50_000 + 1


def run_worker(root: Path | None, agent: str, seeds: int, blocks: int, steps: int) -> dict:
    """One ``step_worker.py`` run on the checkout at ``root`` (None: this one)."""
    env = dict(os.environ)
    if root is not None:
        env["PYTHONPATH"] = str(Path(root).resolve())
    out = subprocess.run([sys.executable, str(WORKER), agent, str(seeds), str(blocks), str(steps)],
                         env=env, capture_output=True, text=True, check=False)
    if out.returncode != 0:
        raise SystemExit(f"step_worker.py failed on {root or 'this checkout'}:\n{out.stderr[-2000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def _best(a: dict | None, b: dict) -> dict:
    return b if a is None or b["total"] < a["total"] else a


def _timed(f, *, blocks: int = 15, n: int = 20, clock=time.perf_counter) -> float:
    """Milliseconds of one call of ``f``: the fastest of ``blocks`` blocks of ``n`` calls, on ``clock``
    (``time.thread_time``: this thread's CPU time, robust to other processes on the core)."""
    for _ in range(3):
        f()
    best = float("inf")
    for _ in range(blocks):
        t0 = clock()
        for _ in range(n):
            f()
        best = min(best, (clock() - t0) / n)
    return 1e3 * best


def matmul_floor(seeds: int = 5, members: int = 10, batch: int = 32) -> dict:
    """The matrix products of one RPF population step of the paper's network, each timed alone at its shape."""
    from rpf_torchrl.modules.ensemble import _padded_rows

    G = seeds * members
    act_rows = _padded_rows(members, 1)  # one state per agent, padded as the network pads it
    store_rows = _padded_rows(members, 2)  # s and s'
    layers = lambda n: [(4 * n, 6, 32), (4 * n, 32, 16), (n, 3, 16), (n, 80, 64), (n, 64, 7)]  # noqa: E731
    calls = []  # (count, G, rows, in, out) of x[G, rows, in] @ w[G, in, out]
    calls += [(2, G, *s) for s in layers(act_rows)]  # acting: f and the prior
    calls += [(1, G, *s) for s in layers(store_rows)]  # the prior at insertion
    calls += [(3, G, *s) for s in layers(batch)]  # update: online f at s', target f at s', online f at s
    n = batch  # backward of the online pass: weight gradients, and input gradients below the first layers
    calls += [(1, G, i, r, o) for r, i, o in layers(n)]  # dW = xᵀ g: [G, in, rows] @ [G, rows, out]
    calls += [(1, G, r, o, i) for r, i, o in layers(n)[1:2] + layers(n)[3:]]  # dX = g Wᵀ (slot 2, joint, head)
    total_ms, flops = 0.0, 0
    for count, g, r, i, o in calls:
        x, w, b = torch.randn(g, r, i), torch.randn(g, i, o), torch.randn(g, 1, o)
        total_ms += count * _timed(lambda: torch.baddbmm(b, x, w))
        flops += count * 2 * g * r * i * o
    return {"ms": total_ms, "gflop": flops / 1e9, "gflops": flops / total_ms / 1e6}


def acting_member_q(net, obs_BO: torch.Tensor, member_B: torch.Tensor) -> torch.Tensor:
    """``[B, A]``: Q of each row's acting member only (f + β p), its weights gathered from the population's and
    the row zero-padded to 16 rows so that every block stays 64-byte aligned: the pass the bench times
    against the trained actor's pass over all members (equal to it up to rounding)."""
    from rpf_torchrl.modules.ensemble import _BoundLinear

    S, K = net.population_size, net.num_members
    B = obs_BO.shape[0]
    idx = (torch.arange(B) // (B // S)) * K + member_B.to(torch.int64)  # each row's member, population-wide
    with torch.no_grad():
        x = torch.cat([obs_BO[:, None], obs_BO.new_zeros(B, 15, obs_BO.shape[-1])], 1)
        q = 0.0
        for trunk, scale in ((net.f, 1.0), (net.prior, net.prior_scale)):
            if trunk is None:
                continue
            w = [t.index_select(0, idx) for t in trunk.weights()]
            q = q + scale * trunk._run(x, [_BoundLinear(a, b) for a, b in zip(w[0::2], w[1::2])], inplace=True)
    return q[:, 0]


def acting_member_effect(net, obs_BO: torch.Tensor, member_B: torch.Tensor) -> tuple[float, float]:
    """Milliseconds of the Thompson actor's network pass as trained (all ``K`` members of each row's agent)
    and of :func:`acting_member_q` on the same rows."""

    def all_members():
        with torch.no_grad():
            net(obs_BO)

    return _timed(all_members), _timed(lambda: acting_member_q(net, obs_BO, member_B))


def change_effects(seeds: int = 5) -> list[tuple[str, float, float]]:
    """``(change, before ms, after ms)``, each pair measured in this process on an RPF population."""
    import tempfile

    from torchrl.envs.utils import ExplorationType, set_exploration_type

    from rpf_torchrl.config import compose, to_config
    from rpf_torchrl.train import Trainer

    cfg = to_config(compose(["agent=rpf", "training.learning_starts=500", "logger.backend=none",
                             "logger.progress_bar=false", "evaluation.num_episodes=1",
                             f"training.seeds=[{','.join(str(s) for s in range(seeds))}]"]))
    out = []
    with tempfile.TemporaryDirectory() as tmp:
        tr = Trainer(cfg, tmp)
        torch.set_flush_denormal(True)
        for _ in range(600):
            tr._store(tr._collect())
        batch = tr._sample()
        loss, net = tr.loss, tr.net

        def grads():
            tr.optim.zero_grad(set_to_none=True)
            loss(batch)["loss"].backward()

        grads()
        single = torch.optim.Adam(list(loss.parameters()), lr=cfg.agent.lr, foreach=False, fused=False)
        out.append(("Adam: single-tensor -> fused where bit-safe", _timed(single.step), _timed(tr.optim.step)))
        trunk, w = net.f.functional, net.f.weights()
        s, s2 = batch["observation"], batch["next", "observation"]
        both = torch.cat([s, s2], 1)

        def separate():
            with torch.no_grad():
                trunk(w, s2)
            trunk(w, s).sum().backward()

        def together():
            trunk(w, both)[:, : s.shape[1]].sum().backward()

        out.append(("online f at s and s': two passes -> one pass (not taken)", _timed(separate), _timed(together)))

        _, online_w, target_w, _ = loss._fast_weights()  # the tensors the loss reads (bench only)

        def bare():
            with torch.no_grad():
                trunk(online_w, s2)
                trunk(target_w, s2)
            trunk(online_w, s)

        out.append(("loss: its 3 bare network passes -> the whole loss", _timed(bare), _timed(lambda: loss(batch))))
        with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):
            td = tr.actor(tr.carrier.copy())
            base = tr.env.base_env

            give_way = td.clone()
            give_way["action"] = torch.ones_like(give_way["action"])  # always available

            def sim():
                base._step(give_way.clone())

            def wrapped():
                tr.carrier = tr.env.step_and_maybe_reset(tr.actor(tr.carrier))[1]

            out.append(("env: the simulator's _step -> actor + TorchRL step_and_maybe_reset",
                        _timed(sim), _timed(wrapped)))
            out.append(("actor: every member of every agent -> only each agent's acting member (not taken)",
                        *acting_member_effect(net, td["observation"], td["ensemble_index"])))
        replay = tr.replay

        def draws():
            for sampler, view in zip(replay.samplers, replay._views):
                sampler.sample(view, replay.batch_size)

        out.append(("sample: index draws alone -> the whole sample (gathers)", _timed(draws), _timed(replay.sample)))
    return out


def compile_effects(seeds: int = 5, members: int = 10, batch: int = 32) -> list[tuple[str, float, float, str]]:
    """``(change, eager ms, compiled ms, note)``: the simulator's step of ``seeds`` rows under TorchScript vs
    ``torch.compile`` (``env.backend``), and the update's loss forward + backward (the trunk's functional passes,
    the Double DQN target, Huber) eager vs ``torch.compile``; each note gives the compile time and how far
    the results are apart. Slow (two compilations, ~1 min): ``bench.py speed --compile``."""
    from rpf_torchrl.envs import IntersectionEnv
    from rpf_torchrl.modules.ensemble import EnsembleQNetwork

    out = []
    runs = {}
    for backend in ("jit", "compile"):
        env = IntersectionEnv({"backend": backend}, batch_size=[seeds], seed=list(range(seeds)))
        td = env.reset()
        t0 = time.perf_counter()
        obs = []
        for _ in range(300):
            td["action"] = torch.ones(seeds, dtype=torch.long)  # give way: always available
            step, td = env.step_and_maybe_reset(td)
            obs.append(step["next", "observation"].clone())
        first = time.perf_counter() - t0
        give_way = td.clone()
        give_way["action"] = torch.ones(seeds, dtype=torch.long)
        runs[backend] = (_timed(lambda: env._step(give_way.clone()), blocks=7, n=30, clock=time.thread_time), torch.stack(obs), first)
    diff = (runs["jit"][1] - runs["compile"][1]).abs().max().item()
    out.append((f"simulator _step of {seeds} rows: TorchScript -> torch.compile", runs["jit"][0], runs["compile"][0],
                f"first 300 steps {runs['compile'][2]:.0f} s with compilation; observations up to {diff:.1e} apart"))

    net = EnsembleQNetwork(num_members=members, prior_scale=1.0, population_size=seeds)
    G = seeds * members
    g = torch.Generator().manual_seed(0)
    s, s2 = torch.rand(G, batch, 27, generator=g), torch.rand(G, batch, 27, generator=g)
    w = [t.detach().clone().requires_grad_(True) for t in net.f.weights()]
    tw = [t.detach().clone() for t in net.f.weights()]
    a = torch.randint(0, 6, (G, batch, 1), generator=g)
    r = torch.rand(G, batch, generator=g)

    def loss_fn(w, tw, s, s2, a, r):
        with torch.no_grad():
            a2 = net.f.functional(w, s2).argmax(-1, keepdim=True)
            y = r + 0.99 * net.f.functional(tw, s2).gather(-1, a2).squeeze(-1)
        q = net.f.functional(w, s).gather(-1, a).squeeze(-1)
        return torch.nn.functional.huber_loss(q, y, reduction="sum", delta=10.0)

    def step(fn):
        return torch.autograd.grad(fn(w, tw, s, s2, a, r), w)

    eager = _timed(lambda: step(loss_fn), blocks=7, n=30, clock=time.thread_time)
    t0 = time.perf_counter()
    compiled_fn = torch.compile(loss_fn, dynamic=False)
    step(compiled_fn)
    seconds = time.perf_counter() - t0
    gdiff = max((x - y).abs().max().item() for x, y in zip(step(loss_fn), step(compiled_fn)))
    out.append((f"loss forward + backward ({G} members x {batch}): eager -> torch.compile", eager,
                _timed(lambda: step(compiled_fn), blocks=7, n=30, clock=time.thread_time), f"{seconds:.0f} s to compile; gradients up to {gdiff:.1e} apart"))
    return out


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(prog="bench.py speed", description=__doc__.split("\n\n")[0])
    p.add_argument("--baseline", default=None, help="a checkout to compare with (e.g. a worktree of 673eed2)")
    p.add_argument("--seeds", type=int, default=5, help="population size S")
    p.add_argument("--reps", type=int, default=3, help="alternations of baseline and this checkout")
    p.add_argument("--blocks", type=int, default=8, help="blocks per worker run (the fastest is kept)")
    p.add_argument("--steps", type=int, default=40, help="steps per block")
    p.add_argument("--compile", action="store_true", help="also time the simulator and the loss under torch.compile")
    a = p.parse_args(argv)
    from rpf_torchrl.benchmarks.sweep import evaluation_seconds  # the sweep bench's timing of one evaluation

    torch.set_num_threads(1)
    roots = {"now": None} if a.baseline is None else {"baseline": Path(a.baseline), "now": None}
    configs = [("rpf", a.seeds), ("dqn", a.seeds), ("rpf", 1), ("dqn", 1)]
    res: dict = {}
    for agent, S in configs:
        for _ in range(a.reps):
            for name, root in roots.items():
                res[(agent, S, name)] = _best(res.get((agent, S, name)), run_worker(root, agent, S, a.blocks, a.steps))
        print(f"-- {agent}, {'population of %d' % S if S > 1 else 'single run'}: ms per step"
              + (" (baseline | now | baseline/now)" if a.baseline else ""), flush=True)
        for part in PARTS:
            now = res[(agent, S, "now")][part]
            if a.baseline:
                base = res[(agent, S, "baseline")][part]
                print(f"   {part:9s} {base:7.2f} | {now:7.2f} | {base / now:5.2f}x", flush=True)
            else:
                print(f"   {part:9s} {now:7.2f}", flush=True)
        if a.baseline:
            r = res[(agent, S, "baseline")]["total"] / res[(agent, S, "now")]["total"]
            target = {("rpf", True): 2.5, ("dqn", True): 2.0, ("rpf", False): 1.5, ("dqn", False): 1.5}[(agent, S > 1)]
            print(f"   step {r:.2f}x faster than the baseline (target >= {target}x: {'ok' if r >= target else 'MISSED'})")
    floor = matmul_floor(a.seeds)
    step = res[("rpf", a.seeds, "now")]["total"]
    print(f"floor: the matrix products of one RPF population step ({floor['gflop'] * 1e3:.0f} MFLOP) alone take "
          f"{floor['ms']:.2f} ms ({floor['gflops']:.0f} GFLOP/s at their shapes); the step {step:.2f} ms = "
          f"{step / floor['ms']:.2f}x the floor (target <= 2.5x: {'ok' if step / floor['ms'] <= 2.5 else 'MISSED'})")
    hours = {}
    for agent in ("rpf", "dqn"):
        rate = a.seeds / res[(agent, a.seeds, "now")]["total"] * 1e3  # env steps per second, all seeds
        hours[agent] = (a.seeds * PAPER_STEPS / rate + a.seeds * PAPER_EVALUATIONS * evaluation_seconds(agent)) / 3600
    sweep = max(hours.values())
    print(f"projected paper sweep ({a.seeds} seeds x rpf, dqn x 3M steps; rpf on one core, dqn on the other): "
          f"rpf {hours['rpf']:.1f} h, dqn {hours['dqn']:.1f} h -> {sweep:.1f} h (target <= 4 h: "
          f"{'ok' if sweep <= 4 else 'MISSED'})")
    print("changes, each measured both ways in this process (ms):")
    for what, before, after in change_effects(a.seeds):
        print(f"   {what}: {before:.3f} -> {after:.3f}")
    if a.compile:
        print("torch.compile, each measured both ways in this process (thread ms):")
        for what, before, after, note in compile_effects(a.seeds):
            print(f"   {what}: {before:.3f} -> {after:.3f} ({note})")
    return {"steps": {f"{k[0]}_{k[1]}_{k[2]}": v for k, v in res.items()}, "floor": floor, "projected_hours": hours}


if __name__ == "__main__":
    main()
