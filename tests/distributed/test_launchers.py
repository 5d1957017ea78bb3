"""Sweeps through Hydra's submitit and Ray launchers: run folders, metrics, kills, requeue, resume.

Marked ``distributed``: ``make test`` deselects them; ``make test-distributed`` installs the extras
(``.[slurm,ray]``) and runs them. Without the extras every test here skips.

Every test runs the same 2-seed debug sweep (``training=debug`` with 1000 steps, so that a job can be
stopped between its first checkpoint at step 200 and its end) and compares each run's ``metrics.csv``
byte for byte with the one of an uninterrupted sweep (the ``uninterrupted`` fixture: the same sweep under
``submitit_local``): the same config and seed give the same numbers whatever launched the job and
however often it was killed, preempted or relaunched.

Jobs import the package from this checkout: the sweep's environment carries ``PYTHONPATH=<repo root>``
and both launchers pass the environment on (submitit's local jobs are subprocesses, a local Ray
cluster's workers are started by a raylet that inherits it); ``ray start`` for the existing-cluster test
gets the same environment, as a cluster node with the package installed would.
"""

from __future__ import annotations

import os
import re
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

pytestmark = pytest.mark.distributed

ROOT = Path(__file__).resolve().parents[2]
SEEDS = (0, 1)
RUNS = tuple(f"rpf_seed{s}" for s in SEEDS)  # hydra.sweep.subdir: <agent>_seed<seed>
TOTAL = 1000
STEPS = [0, 500, 1000]  # the rows of metrics.csv: step 0, every evaluation.interval, the end
SWEEP = ["scripts/train.py", "-m", "training=debug", f"training.total_steps={TOTAL}", "evaluation.interval=500",
         "evaluation.num_episodes=4", "logger.progress_bar=false", "seed=" + ",".join(map(str, SEEDS))]
SUBMITIT = ["hydra/launcher=submitit_local", "hydra.launcher.timeout_min=30"]


def ray_local(num_cpus: int = 2) -> list[str]:
    """A local Ray cluster started by the launcher itself: small, no dashboard, 1 CPU per job.

    ``address=local``: a private cluster even where ``ray start`` ran on this machine (with no address,
    ``ray.init`` joins the cluster named in /tmp/ray/ray_current_cluster, and then refuses ``num_cpus``).
    """
    return ["hydra/launcher=ray", "hydra.launcher.ray.init.address=local",
            f"+hydra.launcher.ray.init.num_cpus={num_cpus}",
            "+hydra.launcher.ray.init.include_dashboard=false", "+hydra.launcher.ray.remote.num_cpus=1"]


RESUMED = re.compile(r"resumed from the checkpoint at step (\d+) of (\d+)")


def _env() -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(ROOT), env.get("PYTHONPATH")) if p)
    env["OMP_NUM_THREADS"] = "1"
    env["RAY_USAGE_STATS_ENABLED"] = "0"
    return env


def sweep(sweep_dir: Path, *args: str, ok: bool = True, timeout: float = 600) -> subprocess.CompletedProcess:
    proc = subprocess.run([sys.executable, *SWEEP, f"hydra.sweep.dir={sweep_dir}", *args], cwd=ROOT, env=_env(),
                          capture_output=True, text=True, timeout=timeout)
    if ok:
        assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    return proc


def start_sweep(sweep_dir: Path, *args: str) -> subprocess.Popen:
    log = open(sweep_dir.parent / f"{sweep_dir.name}.driver.log", "w")
    return subprocess.Popen([sys.executable, *SWEEP, f"hydra.sweep.dir={sweep_dir}", *args], cwd=ROOT, env=_env(),
                            stdout=log, stderr=subprocess.STDOUT, start_new_session=True)


def steps_of(run: Path) -> list[int]:
    lines = (run / "metrics.csv").read_text().splitlines()
    assert lines[0].startswith("step,eval/return,")
    return [int(line.split(",")[0]) for line in lines[1:]]


def resumed_at(run: Path) -> list[int]:
    """The steps at which the run's jobs resumed from a checkpoint (from the job log Hydra writes there)."""
    return [int(m.group(1)) for m in RESUMED.finditer((run / "train.log").read_text())]


def wait_for(predicate, timeout: float = 300, what: str = "") -> None:
    deadline = time.time() + timeout
    while not predicate():
        assert time.time() < deadline, f"timed out waiting for {what}"
        time.sleep(0.05)


def has_checkpoint(run: Path) -> bool:
    return (run / "checkpoint" / "state.pt").exists()


def processes() -> dict[int, str]:
    """pid -> command line of every process of this user."""
    out = {}
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                if d.stat().st_uid == os.getuid():
                    out[int(d.name)] = (d / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
            except OSError:
                pass
    return out


def assert_nothing_left(pattern: str, before: set[int] = frozenset(), timeout: float = 30) -> None:
    """No process (other than ``before``) whose command line contains ``pattern`` outlives the test."""
    def left():
        return {p: c for p, c in processes().items() if pattern in c and p not in before and p != os.getpid()}
    deadline = time.time() + timeout
    while left() and time.time() < deadline:
        time.sleep(0.2)
    assert not left(), f"processes left behind: {left()}"


def ray_processes() -> set[int]:
    return {p for p, c in processes().items() if "ray::" in c or "/ray/" in c or "raylet" in c}


@pytest.fixture
def no_ray_left():
    """Every Ray process a test starts is gone a little after it ends."""
    before = ray_processes()
    yield
    deadline = time.time() + 60
    while ray_processes() - before and time.time() < deadline:
        time.sleep(0.5)
    left = ray_processes() - before
    assert not left, f"Ray processes left behind: {left}"


# ---------------------------------------------------------------------------------------------- submitit


@pytest.fixture(scope="module")
def uninterrupted_sweep(tmp_path_factory) -> Path:
    """The sweep, uninterrupted, under submitit_local."""
    pytest.importorskip("hydra_plugins.hydra_submitit_launcher")
    sweep_dir = tmp_path_factory.mktemp("uninterrupted") / "multirun"
    sweep(sweep_dir, *SUBMITIT)
    return sweep_dir


@pytest.fixture(scope="module")
def uninterrupted(uninterrupted_sweep) -> dict[str, bytes]:
    """The reference: every run's metrics.csv after the uninterrupted sweep."""
    return {run: (uninterrupted_sweep / run / "metrics.csv").read_bytes() for run in RUNS}


def test_submitit_local_sweep_writes_one_run_folder_per_agent_and_seed(uninterrupted_sweep, uninterrupted):
    sweep_dir = uninterrupted_sweep
    assert sorted(p.name for p in sweep_dir.iterdir() if p.is_dir() and not p.name.startswith(".")) == list(RUNS)
    for run in RUNS:
        assert steps_of(sweep_dir / run) == STEPS
        assert (sweep_dir / run / "agent.pt").is_file() and has_checkpoint(sweep_dir / run)
        assert (sweep_dir / run / ".hydra" / "overrides.yaml").is_file()
    assert uninterrupted[RUNS[0]] != uninterrupted[RUNS[1]]  # the seed matters
    # submitit's own files: one folder per job under <sweep dir>/.submitit/<job id>/ (stdout, stderr, pickles)
    jobs = sorted(p for p in (sweep_dir / ".submitit").iterdir() if p.name.isdigit())  # (and an empty %j/)
    assert len(jobs) == len(SEEDS)
    assert all((job / f"{job.name}_0_result.pkl").is_file() for job in jobs)
    # relaunched, a finished sweep resumes at its end and changes nothing
    for run in RUNS:
        assert resumed_at(sweep_dir / run) == []  # so far every job trained from scratch
    sweep(sweep_dir, *SUBMITIT)
    for run in RUNS:
        assert resumed_at(sweep_dir / run) == [TOTAL]
        assert (sweep_dir / run / "metrics.csv").read_bytes() == uninterrupted[run]


def test_submitit_local_stopped_sweep_resumes_when_launched_again(uninterrupted, tmp_path):
    sweep_dir = tmp_path / "multirun"
    sweep(sweep_dir, *SUBMITIT, "training.stop_after_steps=600")  # every job stops as if killed at step 600
    for run in RUNS:
        assert steps_of(sweep_dir / run) == [0, 500]
    sweep(sweep_dir, *SUBMITIT)  # the same sweep again
    for run in RUNS:
        assert resumed_at(sweep_dir / run) == [600]  # its last checkpoint (every 200 steps)
        assert (sweep_dir / run / "metrics.csv").read_bytes() == uninterrupted[run]


def _submitit_task(sweep_dir: Path, seed: int) -> int:
    """The pid of the process running the job of ``seed`` (submitit's task, a child of its controller)."""
    for pid, cmd in processes().items():
        if "submitit.core._submit" in cmd and str(sweep_dir) in cmd:
            job_id = (Path(f"/proc/{pid}/environ").read_bytes().split(b"SUBMITIT_LOCAL_JOB_ID=")[1]
                      .split(b"\0")[0].decode())
            out = sweep_dir / ".submitit" / job_id / f"{job_id}_0_log.out"
            if out.exists() and re.search(rf"^seed: {seed}$", out.read_text(), re.M):
                return pid
    raise LookupError(f"no running job for seed {seed}")


def _start_and_wait_for_a_checkpoint(sweep_dir: Path, *args: str) -> subprocess.Popen:
    driver = start_sweep(sweep_dir, *args)
    wait_for(lambda: has_checkpoint(sweep_dir / RUNS[0]) or driver.poll() is not None, what="a first checkpoint")
    assert driver.poll() is None, "the sweep ended before its first checkpoint"
    return driver


def test_submitit_local_job_killed_mid_run_resumes_when_the_sweep_is_launched_again(uninterrupted, tmp_path):
    sweep_dir = tmp_path / "multirun"
    driver = _start_and_wait_for_a_checkpoint(sweep_dir, *SUBMITIT)
    try:
        # the job of seed 0 dies (OOM killer, node loss)
        os.kill(_submitit_task(sweep_dir, SEEDS[0]), signal.SIGKILL)
        assert driver.wait(timeout=300) != 0  # the sweep reports the lost job ...
    finally:
        if driver.poll() is None:
            os.killpg(driver.pid, signal.SIGKILL)
    assert_nothing_left(str(sweep_dir), timeout=300)  # ... and the other job finishes by itself
    killed, other = sweep_dir / RUNS[0], sweep_dir / RUNS[1]
    assert TOTAL not in steps_of(killed)  # killed mid-run
    assert steps_of(other) == STEPS  # the other job was not disturbed
    sweep(sweep_dir, *SUBMITIT)  # the same sweep again
    assert 0 < resumed_at(killed)[0] < TOTAL  # from the checkpoint it had, not from scratch
    assert resumed_at(other) == [TOTAL]  # nothing left to do
    for run in RUNS:
        assert (sweep_dir / run / "metrics.csv").read_bytes() == uninterrupted[run]


def test_submitit_local_preempted_job_is_requeued_and_resumes(uninterrupted, tmp_path):
    """Preemption as submitit sees it: the preemption signal (USR2) reaches the running job.

    The Hydra launcher's ``checkpoint`` method resubmits the same job (a ``DelayedSubmission`` of the
    launcher with the same overrides); submitit requeues it (``scontrol requeue`` on Slurm; here the local
    controller starts it again) and, with ``training.resume=true``, the new job continues from the run
    folder's last checkpoint. The sweep itself never notices: it ends normally with every run complete.
    """
    sweep_dir = tmp_path / "multirun"
    driver = _start_and_wait_for_a_checkpoint(sweep_dir, *SUBMITIT)
    try:
        task = _submitit_task(sweep_dir, SEEDS[0])
        os.kill(task, signal.SIGUSR2)
        proc_rc = driver.wait(timeout=300)
    finally:
        if driver.poll() is None:
            os.killpg(driver.pid, signal.SIGKILL)
    assert proc_rc == 0, (sweep_dir.parent / "multirun.driver.log").read_text()[-3000:]
    preempted = sweep_dir / RUNS[0]
    [at] = resumed_at(preempted)  # one requeue, which resumed from the checkpoint
    assert 0 < at < TOTAL
    assert resumed_at(sweep_dir / RUNS[1]) == []
    job_log = next(p for p in (sweep_dir / ".submitit").glob("*/*_0_log.out") if "Requeued job" in p.read_text())
    log = job_log.read_text()
    assert "this job is preempted" in log and log.count("Starting with JobEnvironment") == 2
    assert not Path(f"/proc/{task}").exists()
    for run in RUNS:
        assert (sweep_dir / run / "metrics.csv").read_bytes() == uninterrupted[run]
    assert_nothing_left(str(sweep_dir))


# --------------------------------------------------------------------------------------------------- Ray


@pytest.fixture
def ray_installed():
    pytest.importorskip("hydra_plugins.hydra_ray_launcher")
    pytest.importorskip("ray")


def test_ray_sweep_on_a_local_cluster_stops_and_resumes(ray_installed, uninterrupted, no_ray_left, tmp_path):
    sweep_dir = tmp_path / "multirun"
    sweep(sweep_dir, *ray_local(), "training.stop_after_steps=600")
    assert sorted(p.name for p in sweep_dir.iterdir() if p.is_dir()) == list(RUNS)
    for run in RUNS:
        assert steps_of(sweep_dir / run) == [0, 500]
    sweep(sweep_dir, *ray_local())  # the same sweep again
    for run in RUNS:
        assert resumed_at(sweep_dir / run) == [600]
        assert (sweep_dir / run / "metrics.csv").read_bytes() == uninterrupted[run]  # same numbers as submitit


def test_ray_job_whose_worker_is_killed_is_retried_and_resumes(ray_installed, uninterrupted, no_ray_left,
                                                                tmp_path):
    """A Ray worker killed mid-run: Ray runs the task again (``max_retries``), which resumes from the checkpoint.

    One CPU for the whole cluster, so the jobs run one after the other and the one running when the
    first run folder gets its checkpoint is that run's.
    """
    sweep_dir = tmp_path / "multirun"
    args = [*ray_local(num_cpus=1), "+hydra.launcher.ray.remote.max_retries=1"]
    driver = start_sweep(sweep_dir, *args)
    try:
        wait_for(lambda: any(has_checkpoint(sweep_dir / r) for r in RUNS) or driver.poll() is not None,
                 what="a first checkpoint")
        assert driver.poll() is None
        [killed] = [sweep_dir / r for r in RUNS if has_checkpoint(sweep_dir / r)]
        [worker] = [p for p, c in processes().items() if c.startswith("ray::_run_job")]
        os.kill(worker, signal.SIGKILL)
        rc = driver.wait(timeout=300)
    finally:
        if driver.poll() is None:
            os.killpg(driver.pid, signal.SIGTERM)
            driver.wait(60)
    assert rc == 0, (sweep_dir.parent / "multirun.driver.log").read_text()[-3000:]
    [at] = resumed_at(killed)
    assert 0 < at < TOTAL
    for run in RUNS:
        assert (sweep_dir / run / "metrics.csv").read_bytes() == uninterrupted[run]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_ray_sweep_on_an_existing_cluster(ray_installed, uninterrupted, no_ray_left, tmp_path):
    """``ray start --head`` then the sweep with ``hydra/launcher=ray_cluster`` and the head's address."""
    port = _free_port()
    ray_bin = Path(sys.executable).parent / "ray"
    head = subprocess.Popen([str(ray_bin), "start", "--head", "--block", f"--port={port}", "--num-cpus=2",
                             "--include-dashboard=false", "--object-store-memory=78643200",
                             "--disable-usage-stats"],
                            env=_env(), cwd=tmp_path, stdout=open(tmp_path / "head.log", "w"),
                            stderr=subprocess.STDOUT, start_new_session=True)
    address = None
    try:
        sweep_dir = tmp_path / "multirun"
        found = re.compile(rf"(\d+\.\d+\.\d+\.\d+):{port}")  # `ray start` prints the address to connect to
        wait_for(lambda: found.search((tmp_path / "head.log").read_text()) or head.poll() is not None,
                 what="the Ray head")
        assert head.poll() is None, (tmp_path / "head.log").read_text()
        address = found.search((tmp_path / "head.log").read_text()).group(0)
        sweep(sweep_dir, "hydra/launcher=ray_cluster", f"hydra.launcher.ray.init.address={address}",
              "training.stop_after_steps=600")
        sweep(sweep_dir, "hydra/launcher=ray_cluster", f"hydra.launcher.ray.init.address={address}")
    finally:
        os.killpg(head.pid, signal.SIGTERM)  # `ray start --block` takes its processes down with it
        try:
            head.wait(60)
        except subprocess.TimeoutExpired:
            os.killpg(head.pid, signal.SIGKILL)
            head.wait(60)
        # `ray stop` would also forget the cluster `ray start` recorded as this machine's latest: do that much
        current = Path("/tmp/ray/ray_current_cluster")
        if address and current.exists() and current.read_text().strip() == address:
            current.unlink()
    for run in RUNS:
        assert resumed_at(sweep_dir / run) == [600]
        assert (sweep_dir / run / "metrics.csv").read_bytes() == uninterrupted[run]


# ------------------------------------------------------------------------------------------------- Slurm


def test_slurm_launcher_config_asks_sbatch_for_what_the_readme_says(tmp_path):
    """``hydra/launcher=slurm`` all the way to the sbatch script, with a stand-in ``sbatch`` that keeps it.

    No Slurm here, so the stand-in (with an ``srun`` that only exists) refuses the job after saving its
    script; the script shows what a real cluster would get: the partition, the time limit, one CPU per
    torch thread, the memory, the preemption/timeout signal submitit handles, --requeue, and one array
    task per run of the sweep.
    """
    pytest.importorskip("hydra_plugins.hydra_submitit_launcher")
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    script = tmp_path / "job.sh"
    (bin_dir / "sbatch").write_text(f'#!/bin/sh\ncp "$1" {script}\necho "no Slurm here" >&2\nexit 1\n')
    (bin_dir / "srun").write_text("#!/bin/sh\nexit 1\n")  # submitit looks for srun before it submits
    for tool in ("sbatch", "srun"):
        (bin_dir / tool).chmod(0o755)
    env = _env()
    env["PATH"] = f"{bin_dir}{os.pathsep}{env['PATH']}"
    sweep_dir = tmp_path / "multirun"
    proc = subprocess.run([sys.executable, *SWEEP, f"hydra.sweep.dir={sweep_dir}", "hydra/launcher=slurm",
                           "hydra.launcher.partition=rl"], cwd=ROOT, env=env, capture_output=True, text=True,
                          timeout=300)
    assert proc.returncode != 0 and "no Slurm here" in proc.stdout + proc.stderr
    sbatch = {line for line in script.read_text().splitlines() if line.startswith("#SBATCH")}
    for flag in ("--partition=rl", "--time=720", "--cpus-per-task=1", "--mem=8GB", "--signal=USR2@120",
                 "--requeue", f"--array=0-{len(SEEDS) - 1}%{len(SEEDS)}", "--ntasks-per-node=1", "--nodes=1"):
        assert f"#SBATCH {flag}" in sbatch, (flag, sorted(sbatch))
    assert any(line.startswith(f"#SBATCH --output={sweep_dir}/.submitit/") for line in sbatch)
    # one CPU per torch thread: raising training.num_threads raises cpus_per_task with it
    proc = subprocess.run([sys.executable, *SWEEP, f"hydra.sweep.dir={sweep_dir}", "hydra/launcher=slurm",
                           "training.num_threads=4"], cwd=ROOT, env=env, capture_output=True, text=True,
                          timeout=300)
    assert "#SBATCH --cpus-per-task=4" in script.read_text().splitlines()
    assert not any(line.startswith("#SBATCH --partition") for line in script.read_text().splitlines())
