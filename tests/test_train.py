"""Debug-sized runs of the training pipeline: metrics written, determinism, exact resume."""

import csv
import math
import re
import shutil

import pytest
import torch

from rpf_torchrl.checkpoint import ResumeError, RunFolderBusy
from rpf_torchrl.config import compose, to_config
from rpf_torchrl.train import Trainer, flush_denormal_enabled, train

from .tiny_runs import TRAIN

TINY = TRAIN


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


@pytest.mark.parametrize("widths", [[], ["agent.network.joint_hidden=24", "agent.network.prior_joint_hidden=8"]])
def test_training_changes_the_networks_but_never_the_priors(widths, tmp_path):
    cfg = to_config(compose(TINY + widths))
    trainer = Trainer(cfg, tmp_path)
    before = {k: v.clone() for k, v in trainer.net.state_dict().items()}
    trainer.run()
    after = trainer.net.state_dict()
    params = {n for n, _ in trainer.net.named_parameters()}
    buffers = [k for k in before if k not in params]
    assert buffers, "the RPF network must hold its priors as buffers"
    assert all(torch.equal(before[k], after[k]) for k in buffers)
    assert any(not torch.equal(before[k], after[k]) for k in params)
    if widths:  # a prior of its own width, kept in the saved agent
        from rpf_torchrl.evaluation import load_agent

        net, _ = load_agent(tmp_path / "agent.pt")
        assert net.f.joint_layer.weight.shape[-1] == 24 and net.prior.joint_layer.weight.shape[-1] == 8
        assert all(torch.equal(v, after[k]) for k, v in net.state_dict().items())


@pytest.mark.parametrize("before", [False, True])
def test_training_flushes_subnormals_and_restores_the_setting(before, tmp_path):
    assert torch.set_flush_denormal(True), "this CPU cannot flush subnormals"
    assert flush_denormal_enabled() and torch.tensor(1e-40).mul(1.0).item() == 0.0
    torch.set_flush_denormal(before)
    assert flush_denormal_enabled() is before
    trainer = Trainer(to_config(compose(TINY)), tmp_path)
    seen = []
    update = trainer._update

    def recording_update(n):
        seen.append(flush_denormal_enabled())
        return update(n)

    trainer._update = recording_update
    try:
        trainer.run()
        assert seen and all(seen)  # every update ran with subnormals flushed
        assert flush_denormal_enabled() is before  # and the caller's setting is back
    finally:
        torch.set_flush_denormal(False)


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
    assert (tmp_path / "full" / "metrics.csv").read_bytes() == (tmp_path / "resumed" / "metrics.csv").read_bytes()
    assert _same_networks(tmp_path / "full", tmp_path / "resumed")
    # the logger's files: the rows logged after the checkpoint by the killed run are not duplicated
    full_logs, res_logs = _scalar_logs(tmp_path / "full"), _scalar_logs(tmp_path / "resumed")
    assert set(full_logs) == set(res_logs) and "train/loss" in full_logs
    for name in full_logs:
        if not name.startswith("time/"):  # wall-clock values differ
            assert res_logs[name] == full_logs[name], name
        assert len(res_logs[name].splitlines()) == len(full_logs[name].splitlines()), name


def _scalar_logs(run_dir):
    root = run_dir / "logs" / "scalars"
    return {p.relative_to(root).with_suffix("").as_posix(): p.read_text() for p in root.rglob("*.csv")}


@pytest.fixture(scope="module")
def stopped_run(tmp_path_factory):
    """A run of TINY with seed 3 stopped at step 400 (checkpoints at 200 and 400), kept read-only."""
    run = tmp_path_factory.mktemp("stopped") / "rpf_seed3"
    train(compose(TINY + ["seed=3", "training.stop_after_steps=400"]), run_dir=run)
    return run


@pytest.fixture(scope="module")
def uninterrupted_run(tmp_path_factory):
    """The same run of TINY with seed 3, not stopped: what every resume of ``stopped_run`` must end as."""
    run = tmp_path_factory.mktemp("full") / "rpf_seed3"
    train(compose(TINY + ["seed=3"]), run_dir=run)
    return run


def _same_networks(a, b) -> bool:
    """Whether the ``agent.pt`` files in run folders ``a`` and ``b`` hold equal tensors."""
    net_a = torch.load(a / "agent.pt", weights_only=True)["net"]
    net_b = torch.load(b / "agent.pt", weights_only=True)["net"]
    return set(net_a) == set(net_b) and all(torch.equal(net_a[k], net_b[k]) for k in net_a)


@pytest.mark.parametrize("override, key", [
    ("seed=4", "seed=4 differs from the checkpoint's 3"),
    ("evaluation.num_episodes=7", "evaluation.num_episodes=7 differs"),
    ("evaluation.seed=11", "evaluation.seed=11 differs"),
    ("training.num_envs=4", "training.num_envs=4 differs"),
    ("training.replay_capacity=3000", "training.replay_capacity=3000 differs"),
    ("training.steps_per_collect=50", "training.steps_per_collect=50 differs"),
    ("agent.lr=1e-3", "agent.lr=0.001 differs"),
    ("env.stop_probability=0.5", "env.stop_probability=0.5 differs"),
    ("training.total_steps=200", "training.total_steps=200 is below the step of the checkpoint"),
])
def test_resume_refuses_any_config_change_but_the_documented_ones(stopped_run, tmp_path, override, key):
    run = tmp_path / "rpf_seed3"
    shutil.copytree(stopped_run, run)
    before = (run / "metrics.csv").read_bytes()
    with pytest.raises(ResumeError, match=re.escape(key)):
        train(compose(TINY + ["seed=3", override]), run_dir=run)
    assert (run / "metrics.csv").read_bytes() == before  # nothing was written


def test_resume_accepts_the_documented_changes(stopped_run, tmp_path):
    run = tmp_path / "rpf_seed3"
    shutil.copytree(stopped_run, run)
    final = train(compose(TINY + ["seed=3", "training.total_steps=800", "logger.log_interval=200",
                                  "training.stop_after_steps=600"]), run_dir=run)
    assert final["steps"] == 600


def test_a_resume_under_another_checkpoint_interval_ends_as_the_uninterrupted_run(stopped_run, uninterrupted_run,
                                                                                   tmp_path):
    # the stopped run checkpointed every 200 steps to 400; resumed, it checkpoints every 100 to 600
    run = tmp_path / "rpf_seed3"
    shutil.copytree(stopped_run, run)
    train(compose(TINY + ["seed=3", "training.checkpoint_interval=100", "training.stop_after_steps=550"]), run_dir=run)
    assert (run / "checkpoint" / "LATEST").read_text().strip() == "step_000000000500"  # the new interval's
    final = train(compose(TINY + ["seed=3", "training.checkpoint_interval=100"]), run_dir=run)
    assert final["steps"] == 600
    assert (run / "metrics.csv").read_bytes() == (uninterrupted_run / "metrics.csv").read_bytes()
    assert _same_networks(uninterrupted_run, run)


def test_a_moved_run_folder_resumes_its_logs_in_place(stopped_run, uninterrupted_run, tmp_path):
    moved = tmp_path / "moved" / "rpf_seed3"
    shutil.copytree(stopped_run, moved)  # the original stays where it was: nothing may be written there
    before = {p: p.stat().st_mtime_ns for p in stopped_run.rglob("*")}
    train(compose(TINY + ["seed=3"]), run_dir=moved)
    assert {p: p.stat().st_mtime_ns for p in stopped_run.rglob("*")} == before
    assert (moved / "metrics.csv").read_bytes() == (uninterrupted_run / "metrics.csv").read_bytes()
    assert _scalar_logs(moved)["eval/return"] == _scalar_logs(uninterrupted_run)["eval/return"]


def test_a_corrupt_newest_checkpoint_falls_back_to_the_previous_one(stopped_run, uninterrupted_run, tmp_path):
    run = tmp_path / "rpf_seed3"
    shutil.copytree(stopped_run, run)
    obs = run / "checkpoint" / "step_000000000400" / "replay" / "storage" / "observation.memmap"
    obs.write_bytes(b"\0" * obs.stat().st_size)  # zeroed: same size, wrong content
    with pytest.warns(RuntimeWarning, match=r"observation\.memmap has changed.*resuming from .*step_000000000200"):
        train(compose(TINY + ["seed=3"]), run_dir=run)
    assert (run / "metrics.csv").read_bytes() == (uninterrupted_run / "metrics.csv").read_bytes()


def test_a_second_run_in_a_busy_folder_refuses_at_once(tmp_path):
    first = Trainer(to_config(compose(TINY)), tmp_path)
    with pytest.raises(RunFolderBusy, match="in use by process"):
        Trainer(to_config(compose(TINY)), tmp_path)
    first._release_locks()
    Trainer(to_config(compose(TINY)), tmp_path)._release_locks()


def test_a_diverging_run_stops_naming_the_step(tmp_path):
    with pytest.raises(FloatingPointError, match=r"non-finite loss nan at step \d+"):
        train(compose(TINY + ["agent.lr=1e30"]), run_dir=tmp_path)


def test_resume_refuses_a_checkpoint_of_another_agent(tmp_path):
    train(compose(TINY + ["training.stop_after_steps=200"]), run_dir=tmp_path)
    with pytest.raises(ResumeError, match=r"agent\.prior_scale=3\.0 differs"):
        train(compose(TINY + ["agent.prior_scale=3.0"]), run_dir=tmp_path)


def test_tensorboard_logger_without_the_package_fails_before_training(tmp_path, monkeypatch):
    import importlib.util

    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "tensorboard" else real(name, *a))
    with pytest.raises(ValueError, match="needs the tensorboard package"):  # refused by the config check (issue 33)
        train(compose(TINY + ["logger=tensorboard"]), run_dir=tmp_path / "run")
    assert not (tmp_path / "run").exists()  # nothing built: no folder, no .lock


@pytest.mark.parametrize("content", [b"", b"\x8a\x0b" * 500])
def test_corrupt_state_files_in_every_version_name_the_file(stopped_run, tmp_path, content):
    from rpf_torchrl.checkpoint import CheckpointError

    run = tmp_path / "rpf_seed3"
    shutil.copytree(stopped_run, run)
    for version in (run / "checkpoint").glob("step_*"):
        (version / "tensors.pt").write_bytes(content)
    with pytest.raises(CheckpointError, match=r"no usable checkpoint in .*step_000000000400/tensors\.pt has"):
        train(compose(TINY + ["seed=3"]), run_dir=run)


def test_non_finite_weights_or_loss_are_named_with_the_step():
    from rpf_torchrl.train import check_finite_loss, check_finite_network, make_network

    net = make_network(to_config(compose(TINY)).agent)
    check_finite_network(net, step=3)
    name, p = next(iter(net.named_parameters()))
    with torch.no_grad():
        p.view(-1)[0] = float("inf")
    with pytest.raises(FloatingPointError, match=rf"non-finite weights \({re.escape(name)}\) at step 3"):
        check_finite_network(net, step=3)
    check_finite_loss(torch.tensor(1.5), step=4, update=2)
    with pytest.raises(FloatingPointError, match=r"non-finite loss inf at step 4 \(update 2\)"):
        check_finite_loss(torch.tensor(float("inf")), step=4, update=2)
