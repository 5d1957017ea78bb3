"""``training.fork_from``: a run that starts from another run's newest checkpoints, with changed keys."""

import csv
import json

import pytest
import torch
from omegaconf.errors import ValidationError

from rpf_torchrl.checkpoint import CheckpointError, ResumeError
from rpf_torchrl.config import compose, to_config
from rpf_torchrl.train import train

from .tiny_runs import TRAIN

TINY = TRAIN + ["training.total_steps=400"]
POP = TINY + ["training.seeds=[0,1]"]


def _rows(path):
    with open(path) as f:
        return [{k: v for k, v in r.items() if not k.startswith("time/")} for r in csv.DictReader(f)]


def _net(folder):
    return torch.load(folder / "agent.pt", weights_only=False)["net"]


@pytest.fixture(scope="module")
def parent(tmp_path_factory):
    """A population (seeds 0, 1) stopped at its checkpoint at step 200, kept read-only."""
    run = tmp_path_factory.mktemp("parent")
    train(compose(POP + ["training.stop_after_steps=200"]), run_dir=run)
    return run


def test_a_fork_without_changes_is_the_parents_own_resume(parent, tmp_path):
    import shutil

    shutil.copytree(parent, tmp_path / "resumed")
    train(compose(POP), run_dir=tmp_path / "resumed")
    train(compose(POP + [f"training.fork_from={parent}"]), run_dir=tmp_path / "fork")
    for s in (0, 1):
        a, b = tmp_path / "resumed" / f"rpf_seed{s}", tmp_path / "fork" / f"rpf_seed{s}"
        assert (a / "metrics.csv").read_bytes() == (b / "metrics.csv").read_bytes()
        na, nb = _net(a), _net(b)
        assert all(torch.equal(na[k], nb[k]) for k in na)
        record = json.loads((b / "fork.json").read_text())
        assert record["step"] == 200 and record["changed"] == {}
        assert record["forked_from"].endswith(f"rpf_seed{s}/checkpoint/step_000000000200")
    assert not (parent / "rpf_seed0" / "checkpoint" / "step_000000000400").exists()  # the parent is untouched
    # the fork has its own checkpoints now: running it again resumes them, not the parent's
    train(compose(POP + ["training.total_steps=600", f"training.fork_from={parent}"]), run_dir=tmp_path / "fork")
    rows = _rows(tmp_path / "fork" / "rpf_seed0" / "metrics.csv")
    assert [int(r["step"]) for r in rows] == [0, 200, 400, 600]


def test_a_fork_with_a_changed_key_keeps_the_history_and_records_the_change(parent, tmp_path):
    train(compose(POP + [f"training.fork_from={parent}"]), run_dir=tmp_path / "same")
    train(compose(POP + [f"training.fork_from={parent}", "training.timeouts=terminal", "agent.lr=1e-3"]),
          run_dir=tmp_path / "changed")
    parent_rows = _rows(parent / "rpf_seed0" / "metrics.csv")
    same, changed = (_rows(tmp_path / x / "rpf_seed0" / "metrics.csv") for x in ("same", "changed"))
    assert changed[:2] == parent_rows[:2] == same[:2]  # steps 0 and 200: the parent's
    assert changed[2] != same[2]  # step 400: learned under the new keys
    record = json.loads((tmp_path / "changed" / "rpf_seed1" / "fork.json").read_text())
    assert record["changed"] == {"agent.lr": [0.0005, 0.001], "training.timeouts": ["drop", "terminal"]}
    cfg = torch.load(tmp_path / "changed" / "rpf_seed1" / "agent.pt", weights_only=False)["config"]
    assert cfg["agent"]["lr"] == 1e-3 and cfg["training"]["fork_from"] == str(parent)


def test_a_fork_trains_at_its_own_learning_rate_with_the_parents_moments(parent, tmp_path):
    # torch's Optimizer.load_state_dict restores the saved lr too: the fork's config must win over it
    from rpf_torchrl.train import Trainer

    trainer = Trainer(to_config(compose(POP + [f"training.fork_from={parent}", "agent.lr=1e-3"])), tmp_path / "f")
    try:
        assert trainer.load_checkpoint()
        assert [g["lr"] for g in trainer.optim.param_groups] == [1e-3] * len(trainer.optim.param_groups)
        moments = [trainer.optim.state[p]["exp_avg"] for p in trainer.optim.param_groups[0]["params"]]
        assert moments and any(bool(m.abs().sum() > 0) for m in moments)  # the parent's, not fresh zeros
    finally:
        for lock in trainer.locks:
            lock.release()


def test_a_single_run_forks_one_seed_of_a_population(parent, tmp_path):
    train(compose(TINY + ["seed=1", f"training.fork_from={parent}"]), run_dir=tmp_path / "alone")
    pop = tmp_path / "pop"
    train(compose(POP + [f"training.fork_from={parent}"]), run_dir=pop)
    assert (tmp_path / "alone" / "metrics.csv").read_bytes() == (pop / "rpf_seed1" / "metrics.csv").read_bytes()


def test_a_fork_refuses_other_shapes_a_missing_source_and_resume_false(parent, tmp_path):
    with pytest.raises(CheckpointError, match="does not fit this run|cannot be loaded|is .* this run has"):
        train(compose(POP + [f"training.fork_from={parent}", "agent.network.joint_hidden=8"]), run_dir=tmp_path / "a")
    with pytest.raises(ResumeError, match="training.fork_from=.*no checkpoint in .*rpf_seed7"):
        train(compose(TINY + ["training.seeds=[0,7]", f"training.fork_from={parent}"]), run_dir=tmp_path / "b")
    with pytest.raises((ValueError, ValidationError), match="training.fork_from"):
        to_config(compose(TINY + [f"training.fork_from={parent}", "training.resume=false"]))
    with pytest.raises(ResumeError, match="own folder"):
        train(compose(POP + [f"training.fork_from={tmp_path / 'c'}"]), run_dir=tmp_path / "c")
