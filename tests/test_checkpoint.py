"""The run-folder mechanics: safe state files, versioned checkpoints, the run lock, the resume config check."""

import os
import pickle
import random
import shutil
import signal
import subprocess
import sys
import time
from collections import OrderedDict
from pathlib import Path

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from rpf_torchrl.checkpoint import (
    RESUMABLE_KEYS,
    CheckpointError,
    CheckpointStore,
    ResumeError,
    RunFolderBusy,
    RunLock,
    check_resume_config,
    config_differences,
    load_state,
    restore_csv_scalars,
    save_state,
    verify_manifest,
    write_manifest,
)


class _RunsCode:
    """Unpickling this object creates a marker file (what a crafted checkpoint would do)."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (Path.touch, (Path(self.marker),))


# ------------------------------------------------------------------------------------------ state files
def test_state_round_trips_tensors_rngs_and_odd_keys(tmp_path):
    np.random.seed(3)
    random.seed(4)
    state = {
        "net": OrderedDict(w=torch.randn(3, 2), b=torch.arange(3)),
        "optim": {"state": {0: {"step": torch.tensor(5.0)}, 1: {}}, "param_groups": [{"betas": (0.9, 0.999)}]},
        "carrier": TensorDict({"obs": torch.rand(2, 4), ("next", "done"): torch.zeros(2, 1, dtype=torch.bool)}, [2]),
        "rng": {"numpy": np.random.get_state(), "python": random.getstate(), "torch": torch.get_rng_state()},
        "floats": [math_inf := float("inf"), -math_inf, 0.1, 1e-300],
        "nan": float("nan"),
        "marker_like": {"__tensor__": "not a tensor", "other": 1},
        "tag_like": {"__ndarray__": [1], "dtype": "int64"},
        "tag_like_2": {"__tuple__": [1, 2]},
        "rows": [{"step": 0, "eval/return": 0.25}],
        "none": None,
        "flag": True,
    }
    save_state(state, tmp_path)
    got = load_state(tmp_path)
    assert torch.equal(got["net"]["w"], state["net"]["w"]) and torch.equal(got["net"]["b"], state["net"]["b"])
    assert set(got["optim"]["state"]) == {0, 1} and got["optim"]["param_groups"][0]["betas"] == (0.9, 0.999)
    assert torch.equal(got["carrier"]["next", "done"], state["carrier"]["next", "done"])
    assert got["carrier"].batch_size == torch.Size([2])
    assert got["floats"] == state["floats"] and got["nan"] != got["nan"]
    assert got["marker_like"] == state["marker_like"] and got["rows"] == state["rows"]
    assert got["tag_like"] == state["tag_like"] and got["tag_like_2"] == state["tag_like_2"]
    assert got["none"] is None and got["flag"] is True
    # the RNG states restore exactly
    expected_np, expected_py = np.random.rand(3), random.random()
    np.random.set_state(got["rng"]["numpy"])
    random.setstate(got["rng"]["python"])
    assert np.array_equal(np.random.rand(3), expected_np) and random.random() == expected_py


def test_state_refuses_objects_that_are_not_tensors_or_json(tmp_path):
    with pytest.raises(TypeError, match="at /x/y"):
        save_state({"x": {"y": object()}}, tmp_path)


def test_a_crafted_tensor_file_is_refused_without_running_code(tmp_path):
    save_state({"a": torch.ones(2)}, tmp_path)
    marker = tmp_path / "ran"
    torch.save({"0": _RunsCode(marker)}, tmp_path / "tensors.pt")  # a pickle that runs code when loaded
    with pytest.raises(CheckpointError, match="tensors.pt"):
        load_state(tmp_path)
    assert not marker.exists()


@pytest.mark.parametrize("content", [b"", b"\x00" * 64, os.urandom(256), b'{"format": 99}'])
def test_a_broken_state_json_names_the_file(tmp_path, content):
    save_state({"a": 1}, tmp_path)
    (tmp_path / "state.json").write_bytes(content)
    with pytest.raises(CheckpointError, match="state.json"):
        load_state(tmp_path)


# ------------------------------------------------------------------------------------------ manifests
def test_manifest_detects_truncated_zeroed_extra_and_missing_files(tmp_path):
    (tmp_path / "replay").mkdir()
    (tmp_path / "replay" / "obs.memmap").write_bytes(os.urandom(4096))
    (tmp_path / "state.json").write_text("{}")
    write_manifest(tmp_path)
    verify_manifest(tmp_path)
    data = (tmp_path / "replay" / "obs.memmap").read_bytes()

    (tmp_path / "replay" / "obs.memmap").write_bytes(data[:100])
    with pytest.raises(CheckpointError, match=r"obs\.memmap has 100 bytes"):
        verify_manifest(tmp_path)
    (tmp_path / "replay" / "obs.memmap").write_bytes(b"\x00" * len(data))
    with pytest.raises(CheckpointError, match=r"obs\.memmap has changed"):
        verify_manifest(tmp_path)
    (tmp_path / "replay" / "obs.memmap").write_bytes(data)
    pickle.dump(1, open(tmp_path / "replay" / "prefetch.pkl", "wb"))
    with pytest.raises(CheckpointError, match="prefetch.pkl: a pickle file"):
        verify_manifest(tmp_path)
    (tmp_path / "replay" / "prefetch.pkl").unlink()
    (tmp_path / "replay" / "new.memmap").write_bytes(b"1")
    with pytest.raises(CheckpointError, match="new.memmap is not listed"):
        verify_manifest(tmp_path)
    (tmp_path / "replay" / "new.memmap").unlink()
    shutil.rmtree(tmp_path / "replay")
    with pytest.raises(CheckpointError, match="obs.memmap is missing"):
        verify_manifest(tmp_path)


# ------------------------------------------------------------------------------------------ the store
def _writer(value):
    def write(folder):
        (folder / "sub").mkdir()
        (folder / "sub" / "data.bin").write_bytes(bytes([value]) * 1000)
        (folder / "value.txt").write_text(str(value))
    return write


def _read(folder):
    return int((folder / "value.txt").read_text())


def test_store_keeps_the_newest_two_versions_and_a_pointer(tmp_path):
    store = CheckpointStore(tmp_path / "checkpoint")
    for step in (100, 200, 300):
        store.save(step, _writer(step // 100))
    assert [p.name for p in store.versions()] == ["step_000000000300", "step_000000000200"]
    assert (tmp_path / "checkpoint" / "LATEST").read_text().strip() == "step_000000000300"
    assert sorted(p.name for p in (tmp_path / "checkpoint").iterdir()) == \
        ["LATEST", "step_000000000200", "step_000000000300"]
    assert CheckpointStore(tmp_path / "checkpoint").load(_read)[0] == 3


def test_store_falls_back_past_a_corrupt_newest_version_and_says_so(tmp_path):
    store = CheckpointStore(tmp_path / "checkpoint")
    store.save(100, _writer(1))
    newest = store.save(200, _writer(2))
    data = newest / "sub" / "data.bin"
    data.write_bytes(b"\x00" * data.stat().st_size)  # zeroed in place
    with pytest.warns(RuntimeWarning, match=r"data\.bin has changed.*resuming from .*step_000000000100"):
        value, folder = CheckpointStore(tmp_path / "checkpoint").load(_read)
    assert value == 1 and folder.name == "step_000000000100"


def test_store_survives_a_half_deleted_version_and_interrupted_saves(tmp_path):
    # what a kill leaves behind at each instant: a half-built tmp, half-deleted trash, a stray pointer tmp,
    # and (the case) a version whose replay storage was half deleted
    root = tmp_path / "checkpoint"
    store = CheckpointStore(root)
    store.save(100, _writer(1))
    store.save(200, _writer(2))
    shutil.copytree(root / "step_000000000200", root / "step_000000000300")
    shutil.rmtree(root / "step_000000000300" / "sub")
    (root / ".tmp-step_000000000400-dead").mkdir()
    (root / ".tmp-step_000000000400-dead" / "value.txt").write_text("4")
    shutil.copytree(root / "step_000000000100", root / ".trash-step_000000000050-dead")
    (root / ".trash-step_000000000050-dead" / "value.txt").unlink()
    (root / ".LATEST.1.tmp").write_text("step_000000000400")
    (root / "LATEST").write_text("step_000000000300\n")  # points at the half-deleted one
    resumed = CheckpointStore(root)
    with pytest.warns(RuntimeWarning, match="step_000000000300.*missing"):
        value, folder = resumed.load(_read)
    assert value == 2
    resumed.save(300, _writer(3))  # replaces the broken 300 and cleans every leftover
    assert sorted(p.name for p in root.iterdir()) == ["LATEST", "step_000000000200", "step_000000000300"]
    assert CheckpointStore(root).load(_read)[0] == 3


def test_store_with_a_missing_pointer_uses_the_newest_complete_version(tmp_path):
    store = CheckpointStore(tmp_path / "checkpoint")
    store.save(100, _writer(1))
    store.save(200, _writer(2))
    (tmp_path / "checkpoint" / "LATEST").unlink()
    assert CheckpointStore(tmp_path / "checkpoint").load(_read)[0] == 2


def test_store_refuses_when_every_version_is_corrupt_and_the_old_pickled_layout(tmp_path):
    root = tmp_path / "checkpoint"
    store = CheckpointStore(root)
    assert store.load(_read) is None  # no checkpoint at all
    store.save(100, _writer(1))
    (root / "step_000000000100" / "value.txt").write_text("")
    with pytest.raises(CheckpointError, match="no usable checkpoint.*value.txt"):
        CheckpointStore(root).load(_read)
    old = tmp_path / "old" / "checkpoint"
    old.mkdir(parents=True)
    (old / "state.pt").write_bytes(b"x")
    with pytest.raises(CheckpointError, match="old pickled layout"):
        CheckpointStore(old).load(_read)


def test_a_fresh_run_removes_the_versions_it_did_not_write(tmp_path):
    CheckpointStore(tmp_path / "c").save(500, _writer(5))
    CheckpointStore(tmp_path / "c").save(100, _writer(1))  # training.resume=false in the same folder
    assert [p.name for p in CheckpointStore(tmp_path / "c").versions()] == ["step_000000000100"]


# ------------------------------------------------------------------------------------------ the lock
def test_run_lock_refuses_a_second_holder_and_frees_on_release(tmp_path):
    first = RunLock(tmp_path).acquire()
    with pytest.raises(RunFolderBusy, match=f"process {os.getpid()}"):
        RunLock(tmp_path).acquire()
    first.release()
    with RunLock(tmp_path):
        pass


def test_the_lock_of_a_killed_process_is_taken_over(tmp_path):
    code = ("import sys, time; from rpf_torchrl.checkpoint import RunLock; lock = RunLock(sys.argv[1]).acquire(); "
            "print('locked', flush=True); time.sleep(60)")
    proc = subprocess.Popen([sys.executable, "-c", code, str(tmp_path)], stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "locked"
        with pytest.raises(RunFolderBusy, match=f"process {proc.pid}"):
            RunLock(tmp_path).acquire()
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    deadline = time.time() + 10
    while True:
        try:
            RunLock(tmp_path).acquire().release()
            break
        except RunFolderBusy:
            assert time.time() < deadline
            time.sleep(0.05)


# ------------------------------------------------------------------------------------------ config diff
def test_config_differences_name_every_changed_key_but_the_resumable_ones():
    saved = {"seed": 3, "training": {"total_steps": 600, "num_envs": 2, "resume": True},
             "evaluation": {"num_episodes": 100, "ood_speeds": [10.0, 20.0]}, "logger": {"progress_bar": True}}
    same = {"seed": 3, "training": {"total_steps": 900, "num_envs": 2, "resume": False},
            "evaluation": {"num_episodes": 100, "ood_speeds": [10.0, 20.0]}, "logger": {"progress_bar": False}}
    assert config_differences(saved, same) == []
    other = {**same, "seed": 4, "evaluation": {"num_episodes": 10, "ood_speeds": [10.0]}}
    assert config_differences(saved, other) == ["evaluation.num_episodes", "evaluation.ood_speeds", "seed"]
    with pytest.raises(ResumeError, match=r"evaluation\.num_episodes=10 differs from the checkpoint's 100 in X"):
        check_resume_config(saved, other, source="X")
    assert {"training.total_steps", "training.resume", "logger.progress_bar"} <= RESUMABLE_KEYS
    assert config_differences({"a": True}, {"a": 1}) == ["a"]  # a bool is not an int


# ------------------------------------------------------------------------------------------ logs
def test_restore_csv_scalars_rewrites_the_logger_files_to_the_checkpointed_rows(tmp_path):
    scalars = tmp_path / "logs" / "scalars"
    (scalars / "eval").mkdir(parents=True)
    (scalars / "eval" / "return.csv").write_text("0,0.5\n200,0.25\n400,0.125\n400,0.125\n")  # a killed run's extra rows
    (scalars / "train").mkdir()
    (scalars / "train" / "late.csv").write_text("500,1.0\n")  # first logged after the checkpoint
    restore_csv_scalars(tmp_path / "logs", {"eval/return": [(0, 0.5), (200, 0.25)], "time/x": [(100, 3)]})
    assert (scalars / "eval" / "return.csv").read_text() == "0,0.5\n200,0.25\n"
    assert (scalars / "time" / "x.csv").read_text() == "100,3.0\n"
    assert not (scalars / "train" / "late.csv").exists()


def test_a_checkpoint_from_before_an_added_key_resumes_only_at_the_old_behaviour():
    from rpf_torchrl.checkpoint import ADDED_KEYS, config_differences

    assert ADDED_KEYS["training.timeouts"] == "drop" and ADDED_KEYS["training.fused_adam"] is False
    old = {"training": {"total_steps": 10}}  # written before training.timeouts existed
    assert config_differences(old, {"training": {"total_steps": 10, "timeouts": "drop"}}) == []
    assert config_differences(old, {"training": {"total_steps": 10, "timeouts": "keras_rl"}}) == ["training.timeouts"]
    # written by the single-tensor Adam: resumes only with it
    assert config_differences(old, {"training": {"total_steps": 10, "fused_adam": True}}) == ["training.fused_adam"]
    assert config_differences(old, {"training": {"total_steps": 10, "fused_adam": False}}) == []
    from rpf_torchrl.checkpoint import ResumeError, check_resume_config

    with pytest.raises(ResumeError, match=r"before training.fused_adam existed.*resume it with training.fused_adam=False"):
        check_resume_config(old, {"training": {"total_steps": 10, "fused_adam": True}}, source="ckpt")
    # the prior was f's architecture before agent.network.prior_joint_hidden
    net = {"agent": {"network": {"joint_hidden": 64}}}
    assert config_differences(net, {"agent": {"network": {"joint_hidden": 64, "prior_joint_hidden": None}}}) == []
    assert config_differences(net, {"agent": {"network": {"joint_hidden": 64, "prior_joint_hidden": 64}}}) == [
        "agent.network.prior_joint_hidden"]
    # every member picked its own Double DQN action before agent.target_action
    agent = {"agent": {"gamma": 0.99}}
    assert config_differences(agent, {"agent": {"gamma": 0.99, "target_action": "member"}}) == []
    assert config_differences(agent, {"agent": {"gamma": 0.99, "target_action": "ensemble"}}) == ["agent.target_action"]
    # a key that is not an added one is still a difference when absent
    assert config_differences(old, {"training": {"total_steps": 10, "num_envs": 1}}) == ["training.num_envs"]
