"""The CartPole example's pipeline (generic network, Thompson actor, bootstrap replay, loss) for a few
hundred steps on a non-27 observation; the learning curve itself is a benchmark (README), not a test."""

import importlib.util
from pathlib import Path

import pytest

pytest.importorskip("gymnasium")
EXAMPLE = Path(__file__).resolve().parents[2] / "examples" / "cartpole_rpf.py"


def test_cartpole_example_runs_and_evaluates():
    spec = importlib.util.spec_from_file_location("cartpole_rpf", EXAMPLE)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    rows = module.main(["--steps", "400", "--learning-starts", "100", "--eval-every", "200", "--members", "3"])
    assert [r["step"] for r in rows] == [200, 400]
    assert all(1 <= r["greedy_return"] <= 500 for r in rows)
