"""Smoke tests of `scripts/bench.py update` and `train` at tiny sizes (figures are not asserted)."""

from rpf_torchrl.benchmarks import train as bench_train
from rpf_torchrl.benchmarks import update as bench_update


def test_update_benchmark_smoke(capsys):
    bench_update.main(["--capacity", "2000", "--repeats", "3", "--warmup", "1", "--threads", "1"])
    out = capsys.readouterr().out
    assert "batched K=10" in out and "prior run K=10" in out and "loop 10" in out and "sample [10,32]" in out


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
