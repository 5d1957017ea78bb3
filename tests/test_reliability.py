"""Issue 33 (reliability, second pass): run folders that cannot write outside themselves, folders of another
layout refused, sizes refused before building, one-line errors for missing packages, read-only or full
disks, NaN, unevaluated sweeps and tampered checkpoints, checkpoints sized by what the memory holds.

Each test fails on the code before the fix (commit 673eed2) and passes after it. The kill test of a
population's first checkpoints is in tests/scripts/test_fault_injection.py."""

import json
import os
import resource
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from rpf_torchrl.checkpoint import (
    CheckpointError,
    CheckpointStore,
    NoSpaceError,
    ResumeError,
    RunFolderError,
    RunLock,
    restore_csv_scalars,
    write_manifest,
)
from rpf_torchrl.config import check_memory, compose, memory_estimate, to_config
from rpf_torchrl.train import check_finite_loss, train

ROOT = Path(__file__).resolve().parents[1]
TINY = ["training=debug", "training.total_steps=100", "training.checkpoint_interval=100", "evaluation.interval=100",
        "evaluation.num_episodes=2", "evaluation.ood_speeds=[15]", "logger.log_interval=50",
        "logger.progress_bar=false"]
PRECIOUS = "precious data that is not the run's\n"


@pytest.fixture
def victim(tmp_path):
    """A file outside every run folder that a link in a crafted run folder points at."""
    path = tmp_path / "outside" / "victim.txt"
    path.parent.mkdir()
    path.write_text(PRECIOUS)
    return path


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """A tiny trained RPF run (100 steps), evaluated (evaluation.json beside it), in a sweep folder."""
    from rpf_torchrl.reproduce import evaluate_runs

    sweep = tmp_path_factory.mktemp("sweep")
    train(compose(TINY), run_dir=sweep / "rpf_seed0")
    evaluate_runs(sweep, episodes=2)
    return sweep / "rpf_seed0"


def _load_script(name):
    """``scripts/<name>.py`` as a module (its ``main`` callable in-process)."""
    import importlib.util

    spec = importlib.util.spec_from_file_location(f"_reliability_{name}", ROOT / "scripts" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _script(name, *args, timeout=300):
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    return subprocess.run([sys.executable, str(ROOT / "scripts" / name), *map(str, args)], cwd=ROOT,
                          capture_output=True, text=True, timeout=timeout, env=env)


# ------------------------------------------------------------------------------ 2. links are never followed
def test_a_lock_file_that_is_a_link_is_refused_and_never_written(tmp_path, victim):
    folder = tmp_path / "run"
    folder.mkdir()
    (folder / ".lock").symlink_to(victim)
    with pytest.raises(RunFolderError, match=r"lock file .*\.lock is a symbolic link"):
        RunLock(folder).acquire()
    (folder / ".lock").unlink()
    os.link(victim, folder / ".lock")  # a hard link: the same file under another name
    with pytest.raises(RunFolderError, match="hard link"):
        RunLock(folder).acquire()
    assert victim.read_text() == PRECIOUS


def test_training_refuses_a_lock_file_that_is_a_link(tmp_path, victim):
    (tmp_path / "run").mkdir()
    (tmp_path / "run" / ".lock").symlink_to(victim)
    with pytest.raises(RunFolderError, match="symbolic link"):
        train(compose(TINY), run_dir=tmp_path / "run")
    assert victim.read_text() == PRECIOUS and not (tmp_path / "run" / "metrics.csv").exists()


# the temporary names the trainer wrote through (it now writes a fresh .<file>.<random>.tmp, created exclusively)
@pytest.mark.parametrize("name", ["agent.tmp", "metrics.csv.tmp", "train_log.csv.tmp"])
def test_training_follows_no_link_at_a_temporary_name(tmp_path, victim, name):
    folder = tmp_path / "run"
    folder.mkdir()
    (folder / name).symlink_to(victim)
    train(compose(TINY), run_dir=folder)
    assert victim.read_text() == PRECIOUS
    for written in ("metrics.csv", "train_log.csv", "agent.pt"):
        assert (folder / written).is_file() and not (folder / written).is_symlink()


def test_a_resumed_run_follows_no_link_at_its_logs_temporary_names(tmp_path, victim):
    base = TINY + ["training.total_steps=200"]
    folder = tmp_path / "run"
    train(compose(base + ["training.stop_after_steps=100"]), run_dir=folder)
    scalars = sorted((folder / "logs" / "scalars").rglob("*.csv"))
    assert scalars
    for csv_file in scalars:  # restore_csv_scalars used <name>.csv.tmp
        csv_file.with_name(csv_file.name + ".tmp").symlink_to(victim)
        csv_file.with_name(f".{csv_file.name}.tmp").symlink_to(victim)
    train(compose(base), run_dir=folder)
    assert victim.read_text() == PRECIOUS
    assert not [p for p in (folder / "logs").rglob("*") if p.is_symlink()]  # the temporaries were removed


def test_restore_csv_scalars_follows_no_link(tmp_path, victim):
    (tmp_path / "logs" / "scalars" / "eval").mkdir(parents=True)
    (tmp_path / "logs" / "scalars" / "eval" / "return.csv.tmp").symlink_to(victim)
    restore_csv_scalars(tmp_path / "logs", {"eval/return": [(0, 0.5)]})
    assert victim.read_text() == PRECIOUS
    assert (tmp_path / "logs" / "scalars" / "eval" / "return.csv").read_text() == "0,0.5\n"


@pytest.mark.parametrize("where", ["logs/texts/hparams0.txt", "logs/scalars/eval", "logs", "checkpoint"])
def test_a_link_where_the_run_writes_is_refused(tmp_path, victim, where):
    # the logger opens its files (and the store its folders) through links: such a folder is refused
    folder = tmp_path / "run"
    (folder / where).parent.mkdir(parents=True, exist_ok=True)
    (folder / where).symlink_to(victim if where.endswith(".txt") else victim.parent, target_is_directory=True)
    with pytest.raises(RunFolderError, match="symbolic link"):
        train(compose(TINY), run_dir=folder)
    assert victim.read_text() == PRECIOUS and sorted(p.name for p in victim.parent.iterdir()) == ["victim.txt"]


def test_a_population_refuses_a_seed_folder_that_is_a_link(tmp_path, victim):
    (tmp_path / "pop").mkdir()
    (tmp_path / "pop" / "rpf_seed1").symlink_to(victim.parent, target_is_directory=True)
    with pytest.raises(RunFolderError, match=r"rpf_seed1 is a symbolic link"):
        train(compose(TINY + ["training.seeds=[0,1]"]), run_dir=tmp_path / "pop")
    assert sorted(p.name for p in victim.parent.iterdir()) == ["victim.txt"]


def test_the_checkpoint_pointer_follows_no_link(tmp_path, victim):
    root = tmp_path / "checkpoint"
    root.mkdir()
    (root / f".LATEST.{os.getpid()}.tmp").symlink_to(victim)  # the name the pointer was written through
    store = CheckpointStore(root)
    store.save(100, lambda d: (d / "x.txt").write_text("1"))
    assert victim.read_text() == PRECIOUS and (root / "LATEST").read_text() == "step_000000000100\n"


def test_evaluate_follows_no_link_at_its_temporary_names(run, tmp_path, victim):
    # the repro: ln -s /some/victim RUN/.evaluation.csv.tmp; python scripts/evaluate.py RUN --episodes 2
    folder = tmp_path / "run"
    shutil.copytree(run, folder)
    for name in (".evaluation.csv.tmp", ".evaluation.json.tmp", "evaluation.json"):
        (folder / name).unlink(missing_ok=True)
        (folder / name).symlink_to(victim)
    _load_script("evaluate").main([str(folder), "--episodes", "2", "--speeds", "15"])
    assert victim.read_text() == PRECIOUS
    assert json.loads((folder / "evaluation.json").read_text())["num_episodes"] == 2


def test_plots_and_the_summary_follow_no_link(run, tmp_path, victim):
    from rpf_torchrl.reproduce import summarize

    out = tmp_path / "out"
    (out / "figures").mkdir(parents=True)
    for name in ("summary.json", "per_seed.csv", "metrics_rpf_seed0.csv", "figures/fig5_return_success.png"):
        (out / name).symlink_to(victim)
    summarize(run.parent, out)
    assert victim.read_text() == PRECIOUS
    assert json.loads((out / "summary.json").read_text())["scale"]["steps"] == 100
    assert (out / "figures" / "fig5_return_success.png").read_bytes()[:4] == b"\x89PNG"


# ------------------------------------------------------------------------------ 3. folders of another layout
def test_a_folder_of_another_layout_is_refused_like_a_changed_key(tmp_path):
    pop = tmp_path / "pop"
    train(compose(TINY + ["training.seeds=[0,1]"]), run_dir=pop)
    with pytest.raises(ResumeError, match=r"rpf_seed0, rpf_seed1 of another agent: agent.name='dqn'"):
        train(compose(TINY + ["training.seeds=[0,1]", "agent=dqn"]), run_dir=pop)
    with pytest.raises(ResumeError, match=r"holds a population's runs \(rpf_seed0, rpf_seed1\): a single run"):
        train(compose(TINY + ["seed=0"]), run_dir=pop)
    assert sorted(p.name for p in pop.iterdir() if not p.name.startswith(".")) == ["rpf_seed0", "rpf_seed1"]
    single = tmp_path / "single"
    train(compose(TINY), run_dir=single)
    with pytest.raises(ResumeError, match=r"holds a single run \(its checkpoint\)"):
        train(compose(TINY + ["training.seeds=[0,1]"]), run_dir=single)
    assert not (single / "rpf_seed0").exists()
    # a part of the population in its own folder (regrouped at a checkpoint) is not another layout
    train(compose(TINY + ["training.seeds=[1]"]), run_dir=pop)
    # and training.resume=false starts a fresh run there, as it does for a changed key
    train(compose(TINY + ["seed=0", "training.resume=false"]), run_dir=pop)


# ------------------------------------------------------------------------------ 4. sizes refused before building
@pytest.mark.parametrize("override, key", [
    ("training.replay_capacity=1000000000000", "training.replay_capacity=1000000000000"),
    ("agent.num_members=1000000", "agent.num_members=1000000"),
    ("evaluation.num_episodes=1000000000", "evaluation.num_episodes=1000000000"),
    ("agent.network.joint_hidden=100000000", "agent.network.joint_hidden=100000000"),
])
def test_sizes_that_cannot_be_allocated_are_refused_with_the_estimate(override, key):
    with pytest.raises(ValueError, match=rf"{key}.* needs about [0-9.]+ [kMGTPE]B of memory .*this machine's"):
        to_config(compose([override]))


def test_the_memory_estimate_passes_the_papers_population_and_names_the_largest_part():
    paper = to_config(compose(["experiment=paper", "training.seeds=[0,1,2,3,4]"]))
    parts = memory_estimate(paper)
    assert 1e9 < sum(parts.values()) < 8e9 and max(parts, key=parts.get) == "training.replay_capacity"
    with pytest.raises(ValueError, match=r"training.replay_capacity=500000 \(with agent.num_members=10\), x 5 seeds,"):
        check_memory(paper, available=10**9)


def test_updates_per_step_is_bounded():
    with pytest.raises(ValueError, match=r"training.updates_per_step=1000000000.0 is outside \(0, 100\]"):
        to_config(compose(["training.updates_per_step=1000000000"]))
    to_config(compose(["training.updates_per_step=100"]))


# ------------------------------------------------------------------------------ 5. a logger without its package
def test_tensorboard_without_the_package_is_refused_before_anything_is_built(tmp_path, monkeypatch):
    import importlib.util

    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "tensorboard" else real(name, *a))
    with pytest.raises(ValueError, match=r"logger.backend='tensorboard'.*needs the tensorboard package"):
        to_config(compose(["logger=tensorboard"]))
    if real("tensorboard") is None:  # the script too: one line, and no run folder left behind
        proc = _script("train.py", "training=debug", "logger=tensorboard", f"hydra.run.dir={tmp_path / 'tb'}")
        assert proc.returncode == 1 and "Traceback" not in proc.stderr
        assert proc.stderr.strip().splitlines()[-1].startswith("error: logger.backend='tensorboard'")
        assert not (tmp_path / "tb").exists()


# ------------------------------------------------------------------------------ 6. evaluate.py --out, before the work
def test_evaluate_refuses_an_out_that_is_a_file_before_the_evaluation(run, monkeypatch):
    scripts_evaluate = _load_script("evaluate")
    monkeypatch.setattr(scripts_evaluate, "evaluate_agent", lambda *a, **k: pytest.fail("evaluated first"))
    before = (run / "metrics.csv").read_bytes()
    with pytest.raises(SystemExit, match=r"--out .*metrics.csv is a file, not a folder"):
        scripts_evaluate.main([str(run), "--out", str(run / "metrics.csv")])
    assert (run / "metrics.csv").read_bytes() == before


def test_evaluate_and_plot_refuse_a_read_only_folder_before_the_work(run, tmp_path, monkeypatch):
    scripts_evaluate, scripts_plot = _load_script("evaluate"), _load_script("plot")
    monkeypatch.setattr(scripts_evaluate, "evaluate_agent", lambda *a, **k: pytest.fail("evaluated first"))
    monkeypatch.setattr(scripts_plot, "plot_all", lambda *a, **k: pytest.fail("plotted first"))
    real = os.access
    monkeypatch.setattr(os, "access", lambda p, mode, **k: False if Path(p) == tmp_path else real(p, mode, **k))
    with pytest.raises(SystemExit, match=rf"cannot write in {tmp_path} \(read-only"):
        scripts_evaluate.main([str(run), "--out", str(tmp_path / "eval")])
    with pytest.raises(SystemExit, match=rf"cannot write in {tmp_path} \(read-only"):
        scripts_plot.main([str(run.parent), "--out", str(tmp_path / "figs")])


def test_a_run_folder_that_cannot_be_created_is_one_line(tmp_path):
    (tmp_path / "file").write_text("")
    with pytest.raises(RunFolderError, match=r"cannot create the run folder .*file/run"):
        train(compose(TINY), run_dir=tmp_path / "file" / "run")


# ------------------------------------------------------------------------------ 7. NaN
def test_an_agent_with_nan_weights_is_named_as_such(run, tmp_path):
    from rpf_torchrl.evaluation import AgentFileError, load_agent

    blob = torch.load(run / "agent.pt", weights_only=True)
    key = next(k for k, v in blob["net"].items() if v.is_floating_point() and "prior" not in k)
    blob["net"][key] = torch.full_like(blob["net"][key], float("nan"))
    torch.save(blob, tmp_path / "agent.pt")
    with pytest.raises(AgentFileError, match=rf"non-finite weights .* of {key.replace('.', '[.]')}"):
        load_agent(tmp_path / "agent.pt")


def test_nan_observations_in_part_of_the_test_set_are_counted_and_refused(run):
    from rpf_torchrl.evaluation import TestSet, load_agent

    net, cfg = load_agent(run)
    cfg.evaluation.num_episodes = 4

    def poison(module, args):  # episode 1's observation is NaN at every decision
        obs = args[0].clone()
        if obs.dim() == 2 and obs.shape[0] == 4:
            obs[1] = float("nan")
        return (obs, *args[1:])

    handle = net.register_forward_pre_hook(poison)
    try:
        with pytest.raises(FloatingPointError, match=r"1 of 4 test episodes reached decisions with non-finite Q-values"):
            TestSet(cfg.env, cfg.evaluation).run(net)
    finally:
        handle.remove()


def test_a_nan_loss_names_where_the_nan_came_from():
    from tensordict import TensorDict

    batch = TensorDict({"observation": torch.zeros(2, 3, 27), ("next", "reward"): torch.zeros(2, 3, 1)}, [2, 3])
    batch["next", "reward"][0, 1] = float("nan")
    with pytest.raises(FloatingPointError, match=r"step 7 \(update 3\).*non-finite values in next/reward \(1 of 6"):
        check_finite_loss(torch.tensor(float("nan")), step=7, update=3, batch=batch)
    batch["next", "reward"].zero_()
    batch["td_error"] = torch.full((2, 3), float("nan"))  # derived by the update, not stored: not a source
    with pytest.raises(FloatingPointError, match="every sampled observation and reward finite: training diverged"):
        check_finite_loss(torch.tensor(float("nan")), step=7, update=3, batch=batch)


# ------------------------------------------------------------------------------ 8. summarize, one line per missing stage
def test_summarize_names_the_missing_stage(run, tmp_path):
    scripts_reproduce = _load_script("reproduce")

    (tmp_path / "empty").mkdir()
    with pytest.raises(SystemExit, match=r"no runs .* under .*empty: run the 'train' stage first"):
        scripts_reproduce.main(["summarize", "--sweep-dir", str(tmp_path / "empty"), "--out", str(tmp_path / "o1")])
    unevaluated = tmp_path / "unevaluated" / "rpf_seed0"
    shutil.copytree(run, unevaluated)
    (unevaluated / "evaluation.json").unlink()
    with pytest.raises(SystemExit, match=r"evaluation.json is missing: run the 'evaluate' stage first"):
        scripts_reproduce.main(["summarize", "--sweep-dir", str(unevaluated.parent), "--out", str(tmp_path / "o2")])
    for broken in ("{", '{"step": 100}'):
        (unevaluated / "evaluation.json").write_text(broken)
        with pytest.raises(SystemExit, match=r"evaluation.json is (unreadable|not a complete evaluation).*'evaluate' stage again"):
            scripts_reproduce.main(["summarize", "--sweep-dir", str(unevaluated.parent), "--out", str(tmp_path / "o3")])
    assert not (tmp_path / "o1").exists() and not (tmp_path / "o2").exists() and not (tmp_path / "o3").exists()


# ------------------------------------------------------------------------------ 9. a full disk
def test_a_full_disk_stops_training_with_one_line(tmp_path):
    # RLIMIT_FSIZE (ulimit -f) as a full disk: the first large write fails (EFBIG; Python ignores SIGXFSZ)
    def limit():
        resource.setrlimit(resource.RLIMIT_FSIZE, (200_000, 200_000))

    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    proc = subprocess.run([sys.executable, str(ROOT / "scripts" / "train.py"), *TINY, f"hydra.run.dir={tmp_path / 'r'}"],
                          cwd=ROOT, capture_output=True, text=True, timeout=300, env=env, preexec_fn=limit)
    assert proc.returncode == 1, proc.stderr[-2000:]
    assert "Traceback" not in proc.stderr and "unexpected pos" not in proc.stderr
    assert proc.stderr.strip().splitlines()[-1].startswith(f"error: no space left in {tmp_path / 'r'}")
    assert not [p for p in (tmp_path / "r").rglob("*") if p.name.endswith(".tmp") or p.name.startswith(".tmp-")]


def test_a_checkpoint_larger_than_the_free_space_is_refused_before_it_is_written(tmp_path, monkeypatch):
    import rpf_torchrl.checkpoint as checkpoint

    store = CheckpointStore(tmp_path / "checkpoint")
    store.save(100, lambda d: (d / "x.txt").write_text("1"))
    usage = shutil.disk_usage(tmp_path)
    monkeypatch.setattr(checkpoint.shutil, "disk_usage", lambda p: usage._replace(free=1000))
    with pytest.raises(NoSpaceError, match=r"no space left in .*checkpoint: the checkpoint at step 200 needs about 2.0 MB"):
        store.save(200, lambda d: pytest.fail("written"), need_bytes=2_000_000)
    assert sorted(p.name for p in store.root.iterdir()) == ["LATEST", "step_000000000100"]


# ------------------------------------------------------------------------------ 10. checkpoints sized by fill
def test_a_checkpoint_is_sized_by_what_the_memory_holds(tmp_path):
    big = TINY + ["training.replay_capacity=200000", "training.total_steps=200", "training.checkpoint_interval=100"]
    train(compose(big + ["training.stop_after_steps=100"]), run_dir=tmp_path / "r")
    replay = next((tmp_path / "r" / "checkpoint").glob("step_*")) / "replay"
    size = sum(p.stat().st_size for p in replay.rglob("*") if p.is_file())
    assert size < 1_000_000, size  # 100 transitions, not 200000 slots (~150 MB)
    train(compose(big), run_dir=tmp_path / "r")  # and it resumes exactly
    train(compose(big), run_dir=tmp_path / "ref")
    assert (tmp_path / "r" / "metrics.csv").read_bytes() == (tmp_path / "ref" / "metrics.csv").read_bytes()


# ------------------------------------------------------------------------------ 11. tampered checkpoints
def _tampered(tmp_path, change):
    base = TINY + ["training.total_steps=300", "training.learning_starts=50"]  # with updates (Adam's moments)
    folder = tmp_path / "r"
    train(compose(base + ["training.stop_after_steps=100"]), run_dir=folder)
    version = next((folder / "checkpoint").glob("step_*"))
    change(version)
    (version / "MANIFEST.json").unlink()
    write_manifest(version)  # resealed: the manifest cannot tell
    return base, folder


def _wrong_weight_shape(version):
    from rpf_torchrl.checkpoint import load_state, save_state

    state = load_state(version)
    key = max(state["net"], key=lambda k: state["net"][k].numel())
    state["net"][key] = state["net"][key].flatten()[:-1]
    save_state(state, version)


def _wrong_carrier_shape(version):
    from rpf_torchrl.checkpoint import load_state, save_state

    state = load_state(version)
    state["carrier"]["observation"] = state["carrier"]["observation"][:, :26].clone()
    save_state(state, version)


def _wrong_adam_moment(version):
    from rpf_torchrl.checkpoint import load_state, save_state

    state = load_state(version)
    j = next(iter(state["optim"]["state"]))
    state["optim"]["state"][j]["exp_avg"] = state["optim"]["state"][j]["exp_avg"][:1].clone()
    save_state(state, version)


def _pickled_sampler(version):
    torch.save({"num_members": 10, "p_add": 0.5, "mask_rng_state": [object()]}, version / "replay" / "sampler" / "bootstrap_sampler.pt")


def _deeply_nested_state(version):
    text = (version / "state.json").read_text()
    assert text.endswith("}}")
    (version / "state.json").write_text(text[:-2] + ', "deep": ' + "[" * 100_000 + "]" * 100_000 + "}}")


def _wrong_feature_count(version):
    storage = version / "replay" / "storage"
    meta = json.loads((storage / "meta.json").read_text())
    rows = meta["observation"]["shape"][0]
    meta["observation"]["shape"] = [rows, 26]
    (storage / "meta.json").write_text(json.dumps(meta))
    data = (storage / "observation.memmap").read_bytes()
    (storage / "observation.memmap").write_bytes(data[: rows * 26 * 4])


@pytest.mark.parametrize("change, message", [
    (_wrong_weight_shape, r"tensors.pt: net/\S+ is \[\d+\] torch.float32, this run has \[\d+, "),
    (_wrong_carrier_shape, r"tensors.pt: carrier/observation is \[2, 26\] torch.float32, this run has \[2, 27\]"),
    (_wrong_adam_moment, r"tensors.pt: optim/state/\d+/exp_avg is \[1"),
    (_pickled_sampler, r"replay memory in .* cannot be loaded \(UnpicklingError"),
    (_deeply_nested_state, r"state.json is not a checkpoint state: nested too deeply"),
    (_wrong_feature_count, r"'observation' is stored as \[26\] torch.float32 per transition; this run stores \[27\]"),
])
def test_a_tampered_checkpoint_is_one_line_naming_it(tmp_path, change, message):
    base, folder = _tampered(tmp_path, change)
    with pytest.raises(CheckpointError, match=message) as info:
        train(compose(base), run_dir=folder)
    assert "\n" not in str(info.value) and str(folder) in str(info.value)


def test_a_run_folder_hydra_cannot_create_or_a_read_only_log_is_one_line(tmp_path, monkeypatch):
    (tmp_path / "file").write_text("")
    proc = _script("train.py", "training=debug", f"hydra.run.dir={tmp_path / 'file' / 'run'}")
    assert proc.returncode == 1 and "Traceback" not in proc.stderr, proc.stderr[-2000:]
    assert proc.stderr.strip().splitlines()[-1] == (f"error: cannot create the run folder {tmp_path / 'file' / 'run'}: "
                                                   f"{tmp_path / 'file'} is a file; give a writable hydra.run.dir=...")
    # read-only folders (os.access: root may write anywhere, so the check is shown with a read-only answer)
    script = _load_script("train")
    real = os.access
    (tmp_path / "run").mkdir()
    (tmp_path / "run" / "train.log").write_text("")
    monkeypatch.setattr(os, "access", lambda p, mode, **k: False if Path(p) == tmp_path / "ro" else real(p, mode, **k))
    (tmp_path / "ro").mkdir()
    with pytest.raises(SystemExit, match=rf"cannot create the run folder {tmp_path / 'ro' / 'x'}: .* is read-only"):
        script._check_writable_run_dir([f"hydra.run.dir={tmp_path / 'ro' / 'x'}"])
    monkeypatch.setattr(os, "access", lambda p, mode, **k: False if Path(p).name == "train.log" else real(p, mode, **k))
    with pytest.raises(SystemExit, match=r"cannot resume in .*run: its log .*train.log is read-only"):
        script._check_writable_run_dir(["-m", f"hydra.sweep.dir={tmp_path / 'run'}"])


@pytest.mark.parametrize("where", ["train.log", ".hydra", ".hydra/config.yaml"])
def test_a_link_where_hydra_writes_is_refused_before_hydra_runs(tmp_path, victim, where):
    folder = tmp_path / "run"
    (folder / where).parent.mkdir(parents=True, exist_ok=True)
    (folder / where).symlink_to(victim.parent if where == ".hydra" else victim)
    proc = _script("train.py", *TINY, f"hydra.run.dir={folder}")
    assert proc.returncode == 1 and "Traceback" not in proc.stderr, proc.stderr[-2000:]
    assert proc.stderr.strip().splitlines()[-1] == (f"error: {folder / where} is a symbolic link: Hydra would write "
                                                   "through it; remove it or use another run folder")
    assert victim.read_text() == PRECIOUS and sorted(p.name for p in victim.parent.iterdir()) == ["victim.txt"]


def test_a_snapshot_folder_that_is_a_link_is_refused(tmp_path, victim):
    (tmp_path / "run" / "snapshots").mkdir(parents=True)
    (tmp_path / "run" / "snapshots" / "100").symlink_to(victim.parent, target_is_directory=True)
    with pytest.raises(RunFolderError, match=r"snapshots/100 is a symbolic link"):
        train(compose(TINY + ["training.snapshot_steps=[100]"]), run_dir=tmp_path / "run")
    assert sorted(p.name for p in victim.parent.iterdir()) == ["victim.txt"]


def test_training_on_a_nan_reward_names_it(tmp_path, monkeypatch):
    # the trainer hands the sampled batch to check_finite_loss: the message names the stored key, not "lower lr"
    from rpf_torchrl.config import compose, to_config
    from rpf_torchrl.train import Trainer

    cfg = to_config(compose(["training=debug", "logger.backend=none", "logger.progress_bar=false"]))
    trainer = Trainer(cfg, tmp_path / "run")
    sample = trainer._sample

    def poisoned():
        batch = sample()
        batch["next", "reward"][0, 0] = float("nan")
        return batch

    monkeypatch.setattr(trainer, "_sample", poisoned)
    with pytest.raises(FloatingPointError, match=r"non-finite values in next/reward.*came from the environment"):
        trainer.run()


def test_the_analysis_outputs_never_follow_a_link(tmp_path):
    # reproduce.py's --json and claims.md, the milestone CSV copies and the ablation figure go through
    # write_replacing: a link placed at the target is replaced, its target untouched
    from rpf_torchrl.analysis import write_replacing as analysis_writer
    from rpf_torchrl.reproduce import _copy_rows_up_to

    victim = tmp_path / "victim"
    victim.write_text("keep")
    link = tmp_path / "out.csv"
    link.symlink_to(victim)
    src = tmp_path / "metrics.csv"
    src.write_text("step,x\n0,1\n10,2\n")
    _copy_rows_up_to(src, link, 5)
    assert victim.read_text() == "keep" and not link.is_symlink() and link.read_text() == "step,x\n0,1\n"
    link2 = tmp_path / "fig.png"
    link2.symlink_to(victim)
    analysis_writer(link2, b"png")
    assert victim.read_text() == "keep" and link2.read_bytes() == b"png"
