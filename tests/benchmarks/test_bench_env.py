from rpf_torchrl.benchmarks.env import main


def test_env_benchmark_smoke(capsys):
    res = main(["--seconds", "0.05", "--batch-sizes", "1", "4", "--no-highway"])
    assert set(res) == {1, 4} and all(v > 0 for v in res.values())
    assert "IntersectionEnv B=4" in capsys.readouterr().out
