"""Debug-sized runs of the training pipeline: metrics written, determinism, exact resume."""

import csv
import math

import pytest
import torch

from rpf_torchrl.config import compose, to_config
from rpf_torchrl.train import Trainer, train

TINY = [
    "training=debug",
    "evaluation.interval=200",
    "evaluation.num_episodes=6",
    "logger.progress_bar=false",
    "agent.target_update_interval=100",
    "logger.log_interval=100",
]


def _rows(path):
    with open(path) as f:
        return list(csv.DictReader(f))


@pytest.mark.parametrize("agent", ["rpf", "dqn"])
def test_debug_run_finishes_and_writes_metrics(agent, tmp_path):
    final = train(compose(TINY + [f"agent={agent}"]), run_dir=tmp_path)
    assert final["steps"] == 600
    assert final["updates"] == 500  # one update per step after learning_starts=100
    rows = _rows(tmp_path / "metrics.csv")
    assert [int(r["step"]) for r in rows] == [0, 200, 400, 600]
    for key in ("eval/return", "eval/success_rate", "eval/collision_rate", "eval/timeout_rate",
                "eval/cv_mean", "eval/cv_p1", "eval/cv_p10", "eval/cv_p90", "eval/cv_p99"):
        assert key in rows[0]
        assert all(math.isfinite(float(r[key])) for r in rows)
    for r in rows:
        total = float(r["eval/success_rate"]) + float(r["eval/collision_rate"]) + float(r["eval/timeout_rate"])
        assert total == pytest.approx(1.0)
    train_rows = _rows(tmp_path / "train_log.csv")
    assert train_rows and "time/steps_per_second" in train_rows[0] and "train/loss" in train_rows[-1]
    if agent == "dqn":
        eps = [float(r["train/epsilon"]) for r in train_rows]
        assert eps[-1] < eps[0] <= 1.0
    else:
        assert float(rows[0]["eval/cv_p99"]) > 0  # an untrained ensemble disagrees
    assert (tmp_path / "agent.pt").exists() and (tmp_path / "checkpoint" / "LATEST").exists()
    assert (tmp_path / "logs").exists()  # the TorchRL CSV logger's folder


def test_training_changes_the_networks_but_never_the_priors(tmp_path):
    cfg = to_config(compose(TINY))
    trainer = Trainer(cfg, tmp_path)
    before = {k: v.clone() for k, v in trainer.net.state_dict().items()}
    trainer.run()
    after = trainer.net.state_dict()
    params = {n for n, _ in trainer.net.named_parameters()}
    buffers = [k for k in before if k not in params]
    assert buffers, "the RPF network must hold its priors as buffers"
    assert all(torch.equal(before[k], after[k]) for k in buffers)
    assert any(not torch.equal(before[k], after[k]) for k in params)


def test_same_seed_same_metrics_other_seed_other_metrics(tmp_path):
    a = train(compose(TINY + ["seed=3"]), run_dir=tmp_path / "a")
    b = train(compose(TINY + ["seed=3"]), run_dir=tmp_path / "b")
    c = train(compose(TINY + ["seed=4"]), run_dir=tmp_path / "c")
    ra, rb, rc = (_rows(tmp_path / x / "metrics.csv") for x in "abc")
    assert ra == rb
    assert ra != rc
    assert a["eval/return"] == b["eval/return"]


@pytest.mark.parametrize("agent", ["rpf", "dqn"])
def test_interrupted_and_resumed_run_matches_uninterrupted(agent, tmp_path):
    base = TINY + [f"agent={agent}", "seed=5"]
    train(compose(base), run_dir=tmp_path / "full")
    # killed 100 steps after the checkpoint at 400: the work since is lost, as in a real kill
    part = train(compose(base + ["training.stop_after_steps=500"]), run_dir=tmp_path / "resumed")
    assert part["steps"] == 500
    resumed = train(compose(base), run_dir=tmp_path / "resumed")
    assert resumed["steps"] == 600
    assert _rows(tmp_path / "full" / "metrics.csv") == _rows(tmp_path / "resumed" / "metrics.csv")
    full_net = torch.load(tmp_path / "full" / "agent.pt", weights_only=False)["net"]
    res_net = torch.load(tmp_path / "resumed" / "agent.pt", weights_only=False)["net"]
    assert all(torch.equal(full_net[k], res_net[k]) for k in full_net)


def test_resume_refuses_a_checkpoint_of_another_agent(tmp_path):
    train(compose(TINY + ["training.stop_after_steps=200"]), run_dir=tmp_path)
    with pytest.raises(ValueError, match=r"agent\.prior_scale=3\.0 differs"):
        train(compose(TINY + ["agent.prior_scale=3.0"]), run_dir=tmp_path)


def test_tensorboard_logger_without_the_package_fails_before_training(tmp_path, monkeypatch):
    import importlib.util

    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "tensorboard" else real(name, *a))
    with pytest.raises(ImportError, match="tensorboard"):
        train(compose(TINY + ["logger=tensorboard"]), run_dir=tmp_path)
    assert not (tmp_path / "metrics.csv").exists()
