"""Smoke tests of `scripts/bench.py update` and `train` at tiny sizes (figures are not asserted)."""

from rpf_torchrl.benchmarks import train as bench_train
from rpf_torchrl.benchmarks import update as bench_update


def test_update_benchmark_smoke(capsys):
    bench_update.main(["--capacity", "2000", "--repeats", "3", "--warmup", "1", "--threads", "1"])
    out = capsys.readouterr().out
    assert "batched K=10" in out and "prior run K=10" in out and "ensemble target K=10" in out and "loop 10" in out and "sample [10,32]" in out
    assert "30% subnormal moments" in out and "flushing is" in out


def test_train_benchmark_smoke(capsys):
    out = bench_train.main(["--steps", "100", "--warmup", "100", "--steps-per-collect", "25"])
    assert set(out) == {"rpf", "dqn"} and all(v > 0 for v in out.values())
    assert "3M steps in" in capsys.readouterr().out


def test_sweep_benchmark_smoke(capsys):
    from rpf_torchrl.benchmarks import sweep as bench_sweep

    out = bench_sweep.main(["--seeds", "2", "--steps", "100", "--warmup", "100", "--eval-episodes", "2"])
    assert set(out["rpf"]) == {"population", "separate", "eval_s"} and out["rpf"]["population"] > 0
    text = capsys.readouterr().out
    assert "population / separate" in text and "projected paper sweep" in text


def test_train_benchmark_compares_the_same_replay_reads(capsys):
    # the whole-TensorDict read the benchmark compares against returns exactly the gather read's batch
    import torch
    from tensordict import TensorDict

    from rpf_torchrl.data import PopulationReplayBuffer

    def make():
        rb = PopulationReplayBuffer(seeds=[0, 1], capacity=50, num_members=3, batch_size=4,
                                    sample_keys=["observation", ("next", "reward"), "bootstrap_mask"])
        g = torch.Generator().manual_seed(0)
        rb.extend(TensorDict({"observation": torch.randn(2, 30, 5, generator=g),
                              ("next", "reward"): torch.randn(2, 30, 1, generator=g)}, [2, 30]))
        return rb

    a, b = make(), make()
    with bench_train.torchrl_replay_read():
        x = b.sample()
    y = a.sample()
    assert x.batch_size == y.batch_size == torch.Size([6, 4])
    assert all(torch.equal(x[k], y[k]) for k in y.keys(True, True))
    out = bench_train.main(["--steps", "100", "--warmup", "100", "--compare-replay-read", "--prefill", "1000"])
    assert {"rpf", "rpf_torchrl_read", "dqn", "dqn_torchrl_read"} == set(out)
    assert "whole-TensorDict read" in capsys.readouterr().out


def test_train_benchmark_prefills_a_population_with_a_prior():
    # the prefill's prior values come from one row of each seed (a population's prior needs S-divisible rows)
    sps = bench_train.measure("rpf", steps=100, warmup=100, num_envs=1, steps_per_collect=1, seeds=[0, 1], prefill=50)
    assert sps > 0


def test_speed_bench_acting_member_pass_is_the_acting_members_q():
    """The pass ``bench.py speed`` times against the actor's is the same Q (to rounding), so the ratio compares
    like with like; and a population's rows use their own agent's member."""
    import torch

    from rpf_torchrl.benchmarks.speed import acting_member_effect, acting_member_q
    from rpf_torchrl.modules.ensemble import EnsembleQNetwork

    torch.manual_seed(0)
    net = EnsembleQNetwork(num_members=4, prior_scale=3.0, population_size=3)
    obs = torch.rand(6, 27)
    member = torch.tensor([0, 3, 1, 2, 3, 0])
    full = net(obs)  # [6, 4, 6]
    want = full[torch.arange(6), member]
    got = acting_member_q(net, obs, member)
    assert got.shape == want.shape
    torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-6)
    # another agent's member gives other values: the index is population-wide, not per agent
    assert not torch.allclose(acting_member_q(net, obs, torch.zeros(6, dtype=torch.long)), want)
    before, after = acting_member_effect(net, obs, member)
    assert before > 0 and after > 0
