"""Sweeps through Hydra's submitit and Ray launchers: run folders, metrics, kills, requeue, resume.

Marked ``distributed``: ``make test`` deselects them; ``make test-distributed`` installs the extras
(``.[slurm,ray]``) and runs them. Without the extras every test here skips.

Every test runs the same 2-seed debug sweep (``training=debug`` with 1000 steps, so that a job can be
stopped between its first checkpoint at step 200 and its end) and compares each run's ``metrics.csv``
byte for byte with the one of an uninterrupted sweep (the ``uninterrupted`` fixture: the same sweep under
``submitit_local``): the same config and seed give the same numbers whatever launched the job and
however often it was killed, preempted or relaunched. A test signals a job only while it is provably
still training (``signal_mid_run``: held by SIGSTOP while checked) and runs the scenario again when the job
had finished first (``interrupted_sweep``).

Populations (``training.seeds=[0,1]``, one population per job: ``-m agent=rpf,dqn training.seeds=[0,1]``,
2 jobs) are tested the same way against an uninterrupted population sweep, itself compared with the seeds
trained alone: the folder layout, a SIGKILLed job resumed by a relaunch, a preempted (USR2) job requeued,
a killed Ray worker retried; and a job killed while writing its seeds' checkpoints (a known failure).

Jobs import the package from this checkout: the sweep's environment carries ``PYTHONPATH=<repo root>``
and both launchers pass the environment on (submitit's local jobs are subprocesses, a local Ray
cluster's workers are started by a raylet that inherits it); ``ray start`` for the existing-cluster test
gets the same environment, as a cluster node with the package installed would.
"""

from __future__ import annotations

import contextlib
import os
import re
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import pytest

pytestmark = pytest.mark.distributed

ROOT = Path(__file__).resolve().parents[2]
SEEDS = (0, 1)
RUNS = tuple(f"rpf_seed{s}" for s in SEEDS)  # hydra.sweep.subdir: <agent>_seed<seed>
TOTAL = 1000
STEPS = [0, 500, 1000]  # the rows of metrics.csv: step 0, every evaluation.interval, the end
COMMON = ["scripts/train.py", "-m", "training=debug", f"training.total_steps={TOTAL}", "evaluation.interval=500",
          "evaluation.num_episodes=4", "logger.progress_bar=false"]
SWEEP = [*COMMON, "seed=" + ",".join(map(str, SEEDS))]
# Populations (training.seeds): one population per job, 2 jobs. A job's folder is <agent>_seeds0-1/ (its
# .hydra/ and train.log); it holds one ordinary run folder per seed, <agent>_seeds0-1/<agent>_seed<s>/.
AGENTS = ("dqn", "rpf")
POP_SWEEP = [*COMMON, "agent=" + ",".join(AGENTS), "training.seeds=[" + ",".join(map(str, SEEDS)) + "]"]
POPS = {f"{a}_seeds" + "-".join(map(str, SEEDS)): tuple(f"{a}_seed{s}" for s in SEEDS) for a in AGENTS}
MEMBERS = tuple(f"{pop}/{m}" for pop, members in POPS.items() for m in members)  # relative to the sweep dir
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


def sweep(sweep_dir: Path, *args: str, ok: bool = True, timeout: float = 600,
          base: list[str] = SWEEP) -> subprocess.CompletedProcess:
    proc = subprocess.run([sys.executable, *base, f"hydra.sweep.dir={sweep_dir}", *args], cwd=ROOT, env=_env(),
                          capture_output=True, text=True, timeout=timeout)
    if ok:
        assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    return proc


def start_sweep(sweep_dir: Path, *args: str, base: list[str] = SWEEP) -> subprocess.Popen:
    log = open(sweep_dir.parent / f"{sweep_dir.name}.driver.log", "w")
    return subprocess.Popen([sys.executable, *base, f"hydra.sweep.dir={sweep_dir}", *args], cwd=ROOT, env=_env(),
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
    return (run / "checkpoint" / "LATEST").exists()


def writing_checkpoint(run: Path) -> bool:
    """A checkpoint version is being built (``checkpoint/.tmp-step_*``, see rpf_torchrl.checkpoint)."""
    return any((run / "checkpoint").glob(".tmp-*"))


def checkpointed(run: Path) -> bool:
    """The run has a checkpoint and is not writing another."""
    return has_checkpoint(run) and not writing_checkpoint(run)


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


def driver_log(sweep_dir: Path) -> str:
    """The end of what the sweep's driver (``start_sweep``) printed."""
    return (sweep_dir.parent / f"{sweep_dir.name}.driver.log").read_text()[-3000:]


def _state(pid: int) -> str:
    """The process's state letter (``T``: held by SIGSTOP; ``Z``: ended, not yet reaped); ``X`` once gone."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (OSError, IndexError):
        return "X"


def signal_mid_run(signals: dict[int, int], runs: list[Path]) -> bool:
    """Send each process its signal (``{pid: signal}``) at one instant when every run in ``runs`` has a
    checkpoint, none is writing one and none has finished training; False, sending nothing, if one had
    finished.

    A signal that reaches a job after its training loop has ended tests nothing: submitit's USR2 handler
    no longer runs once the job is exiting (the job then ends as if it had never been preempted), and a
    kill there leaves a complete run. So the processes are held still (SIGSTOP) while the runs are
    checked, then signalled and continued (SIGCONT): a signal is handled where the job was held. A run's
    last ``metrics.csv`` row (step ``TOTAL``) is written before its last checkpoint, so "no such row"
    means "still training".

    A population writes its seeds' checkpoints one after the other; a job killed between two of them
    leaves the seeds at different steps (see ``test_population_killed_while_writing_its_checkpoints_resumes``).
    The launcher tests signal outside that window: while one is being written, the jobs go on and are
    checked again.
    """
    deadline = time.time() + 300
    while True:
        assert time.time() < deadline, f"no moment when every run of {runs} had a checkpoint, none writing one"
        for pid in signals:
            os.kill(pid, signal.SIGSTOP)
        try:
            wait_for(lambda: all(_state(p) in "TtZX" for p in signals), timeout=30, what="the jobs to stop")
            if any(_state(p) in "ZX" for p in signals) or any(TOTAL in steps_of(r) for r in runs):
                return False
            if all(checkpointed(r) for r in runs):
                for pid, sig in signals.items():
                    os.kill(pid, sig)
                return True
        finally:
            for pid in signals:
                with contextlib.suppress(ProcessLookupError):
                    os.kill(pid, signal.SIGCONT)
        time.sleep(0.05)


@dataclass
class Interrupted:
    """A sweep whose jobs were signalled mid-run (``interrupted_sweep``)."""

    sweep_dir: Path
    rc: int  # the sweep driver's exit code
    pids: list[int]  # the processes signalled
    runs: list[Path]  # the run folders that were mid-run when the signals were sent


def interrupted_sweep(tmp_path: Path, *args: str, base: list[str] = SWEEP, ready: Callable[[Path], bool],
                      targets: Callable[[Path], tuple[dict[int, int], list[Path]]],
                      stop: int = signal.SIGKILL, tries: int = 3) -> Interrupted:
    """Launch the sweep (``start_sweep``); once ``ready(sweep_dir)``, send ``targets(sweep_dir)`` — a
    ``({pid: signal}, runs)`` pair — through ``signal_mid_run``, and wait for the sweep to end. Runs it again
    in a new folder (``tries`` in all) when the jobs had finished training before they could be signalled,
    e.g. on a stalled machine; fails the test if they always had.

    If anything fails, the driver's process group gets ``stop``; nothing of the sweep outlives it.
    """
    for k in range(tries):
        sweep_dir = tmp_path / f"multirun{k}"
        driver = start_sweep(sweep_dir, *args, base=base)
        try:
            wait_for(lambda: ready(sweep_dir) or driver.poll() is not None, what="the jobs' first checkpoints")
            assert driver.poll() is None, "the sweep ended before its jobs' first checkpoints"
            signals, runs = targets(sweep_dir)
            mid_run = signal_mid_run(signals, runs)
            rc = driver.wait(timeout=300)
        finally:
            if driver.poll() is None:
                os.killpg(driver.pid, stop)
                driver.wait(60)
        assert_nothing_left(str(sweep_dir), timeout=300)  # e.g. a requeued job finishes by itself
        if mid_run:
            return Interrupted(sweep_dir, rc, list(signals), runs)
    pytest.fail(f"in {tries} tries, the jobs finished training before they could be interrupted")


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


def _submitit_task(sweep_dir: Path, seed: int | None = None, agent: str | None = None) -> int:
    """The pid of the process running the job of ``seed`` (or, in a population sweep, of ``agent``):
    submitit's task, a child of its controller, found through the config the job printed."""
    key = rf"^seed: {seed}$" if agent is None else rf"^agent:\n  name: {agent}$"
    for pid, cmd in processes().items():
        if "submitit.core._submit" in cmd and str(sweep_dir) in cmd:
            job_id = (Path(f"/proc/{pid}/environ").read_bytes().split(b"SUBMITIT_LOCAL_JOB_ID=")[1]
                      .split(b"\0")[0].decode())
            out = sweep_dir / ".submitit" / job_id / f"{job_id}_0_log.out"
            if out.exists() and re.search(key, out.read_text(), re.M):
                return pid
    raise LookupError(f"no running job for {key}")


def test_submitit_local_job_killed_mid_run_resumes_when_the_sweep_is_launched_again(uninterrupted, tmp_path):
    # the job of seed 0 dies (OOM killer, node loss); the other job finishes by itself
    run = interrupted_sweep(tmp_path, *SUBMITIT, ready=lambda d: has_checkpoint(d / RUNS[0]),
                            targets=lambda d: ({_submitit_task(d, SEEDS[0]): signal.SIGKILL}, [d / RUNS[0]]))
    sweep_dir = run.sweep_dir
    assert run.rc != 0  # the sweep reports the lost job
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
    run = interrupted_sweep(tmp_path, *SUBMITIT, ready=lambda d: has_checkpoint(d / RUNS[0]),
                            targets=lambda d: ({_submitit_task(d, SEEDS[0]): signal.SIGUSR2}, [d / RUNS[0]]))
    sweep_dir, [task] = run.sweep_dir, run.pids
    assert run.rc == 0, driver_log(sweep_dir)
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
    def worker_and_its_run(d: Path):
        [killed] = [d / r for r in RUNS if has_checkpoint(d / r)]
        [worker] = [p for p, c in processes().items() if c.startswith("ray::_run_job")]
        return {worker: signal.SIGKILL}, [killed]

    run = interrupted_sweep(tmp_path, *ray_local(num_cpus=1), "+hydra.launcher.ray.remote.max_retries=1",
                            ready=lambda d: any(has_checkpoint(d / r) for r in RUNS), targets=worker_and_its_run,
                            stop=signal.SIGTERM)
    sweep_dir, [killed] = run.sweep_dir, run.runs
    assert run.rc == 0, driver_log(sweep_dir)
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


# ------------------------------------------------------------------------------------------- Populations
# ``training.seeds=[0,1]``: one population per job (its seeds trained in lockstep in one process), 2 jobs
# (rpf, dqn). Every seed's metrics.csv is compared byte for byte with an uninterrupted population sweep's
# (``pop_uninterrupted``), which is itself compared with the seeds trained alone.


def subdirs(path: Path) -> list[str]:
    return sorted(p.name for p in path.iterdir() if p.is_dir() and not p.name.startswith("."))


def population_checkpointed(pop: Path) -> bool:
    """Every seed of the population has a checkpoint, and none is being written."""
    return all(checkpointed(pop / m) for m in POPS[pop.name])


@pytest.fixture(scope="module")
def pop_uninterrupted_sweep(tmp_path_factory) -> Path:
    """The population sweep, uninterrupted, under submitit_local."""
    pytest.importorskip("hydra_plugins.hydra_submitit_launcher")
    sweep_dir = tmp_path_factory.mktemp("pop_uninterrupted") / "multirun"
    sweep(sweep_dir, *SUBMITIT, base=POP_SWEEP)
    return sweep_dir


@pytest.fixture(scope="module")
def pop_uninterrupted(pop_uninterrupted_sweep) -> dict[str, bytes]:
    """The reference: every seed's metrics.csv after the uninterrupted population sweep."""
    return {m: (pop_uninterrupted_sweep / m / "metrics.csv").read_bytes() for m in MEMBERS}


def test_submitit_local_population_sweep_runs_one_population_per_job(pop_uninterrupted_sweep,
                                                                     pop_uninterrupted, uninterrupted, tmp_path):
    sweep_dir = pop_uninterrupted_sweep
    assert subdirs(sweep_dir) == sorted(POPS)  # one folder per job: <agent>_seeds0-1
    for pop, members in POPS.items():
        assert subdirs(sweep_dir / pop) == sorted(members)  # one ordinary run folder per seed
        assert (sweep_dir / pop / ".hydra" / "overrides.yaml").is_file()  # Hydra's files: the job's folder
        assert resumed_at(sweep_dir / pop) == []  # the job's train.log: every population trained from scratch
        for m in members:
            run = sweep_dir / pop / m
            assert steps_of(run) == STEPS
            assert (run / "agent.pt").is_file() and has_checkpoint(run) and (run / "logs").is_dir()
    jobs = sorted(p for p in (sweep_dir / ".submitit").iterdir() if p.name.isdigit())
    assert len(jobs) == len(POPS)  # one submitit job per population, not per seed
    assert all((job / f"{job.name}_0_result.pkl").is_file() for job in jobs)
    assert len(set(pop_uninterrupted.values())) == len(MEMBERS)  # the agent and the seed matter
    # each seed of a population is the seed trained alone in its own job: rpf's are the single-seed sweep's
    # (the `uninterrupted` fixture), dqn's come from the same single-seed sweep with agent=dqn
    alone = tmp_path / "alone"
    sweep(alone, *SUBMITIT, "agent=dqn")
    for s in SEEDS:
        assert pop_uninterrupted[f"rpf_seeds0-1/rpf_seed{s}"] == uninterrupted[f"rpf_seed{s}"]
        dqn_alone = (alone / f"dqn_seed{s}" / "metrics.csv").read_bytes()
        assert pop_uninterrupted[f"dqn_seeds0-1/dqn_seed{s}"] == dqn_alone


def test_submitit_local_population_jobs_killed_or_preempted_resume(pop_uninterrupted, tmp_path):
    """Both population jobs interrupted after their first checkpoint: the rpf one SIGKILLed, the dqn one
    preempted (USR2).

    The preempted job is requeued by submitit and resumes from its seeds' checkpoints while the sweep goes
    on; the killed one makes the sweep fail, and the same sweep launched again resumes it.
    """
    def both_jobs(d: Path):
        kill, preempt = _submitit_task(d, agent="rpf"), _submitit_task(d, agent="dqn")
        return {kill: signal.SIGKILL, preempt: signal.SIGUSR2}, [d / m for m in MEMBERS]

    run = interrupted_sweep(tmp_path, *SUBMITIT, base=POP_SWEEP, targets=both_jobs,
                            ready=lambda d: all(population_checkpointed(d / p) for p in POPS))
    sweep_dir = run.sweep_dir
    killed, preempted = sweep_dir / "rpf_seeds0-1", sweep_dir / "dqn_seeds0-1"
    assert run.rc != 0  # the sweep reports the lost job (the requeued one finished by itself)
    [at] = resumed_at(preempted)  # one requeue, from the population's checkpoints
    assert 0 < at < TOTAL
    job_log = next(p for p in (sweep_dir / ".submitit").glob("*/*_0_log.out") if "Requeued job" in p.read_text())
    log = job_log.read_text()
    assert "this job is preempted" in log and log.count("Starting with JobEnvironment") == 2
    assert re.search(r"^agent:\n  name: dqn$", log, re.M)
    for m in POPS[preempted.name]:
        assert steps_of(preempted / m) == STEPS
    for m in POPS[killed.name]:
        assert TOTAL not in steps_of(killed / m)  # killed mid-run
    assert resumed_at(killed) == []
    sweep(sweep_dir, *SUBMITIT, base=POP_SWEEP)  # the same sweep again
    [resumed] = resumed_at(killed)
    assert 0 < resumed < TOTAL  # from its seeds' checkpoints, not from scratch
    assert resumed_at(preempted) == [at, TOTAL]  # nothing left to do
    for m in MEMBERS:
        assert (sweep_dir / m / "metrics.csv").read_bytes() == pop_uninterrupted[m], m


def test_ray_population_job_whose_worker_is_killed_is_retried_and_resumes(ray_installed, pop_uninterrupted,
                                                                          no_ray_left, tmp_path):
    """A Ray worker running a population killed mid-run: Ray retries the task, which resumes every seed from
    its checkpoint. One CPU for the cluster, so the populations run one after the other."""
    def worker_and_its_population(d: Path):
        [killed] = [d / p for p in POPS if population_checkpointed(d / p)]
        [worker] = [p for p, c in processes().items() if c.startswith("ray::_run_job")]
        return {worker: signal.SIGKILL}, [killed / m for m in POPS[killed.name]]

    run = interrupted_sweep(tmp_path, *ray_local(num_cpus=1), "+hydra.launcher.ray.remote.max_retries=1",
                            base=POP_SWEEP, targets=worker_and_its_population, stop=signal.SIGTERM,
                            ready=lambda d: any(population_checkpointed(d / p) for p in POPS))
    sweep_dir, killed = run.sweep_dir, run.runs[0].parent
    assert run.rc == 0, driver_log(sweep_dir)
    assert subdirs(sweep_dir) == sorted(POPS)
    [at] = resumed_at(killed)
    assert 0 < at < TOTAL
    [other] = [sweep_dir / p for p in POPS if sweep_dir / p != killed]
    assert resumed_at(other) == []
    for m in MEMBERS:
        assert (sweep_dir / m / "metrics.csv").read_bytes() == pop_uninterrupted[m], m


def test_population_killed_while_writing_its_checkpoints_resumes(pop_uninterrupted, tmp_path):
    """What any launcher's kill (SIGKILL, node loss, a Ray worker killed, submitit's USR2 exit) can do to a
    population job: land after seed 0's new checkpoint is in place and before seed 1's is.

    The job (the rpf population of the sweep, run on its own) is killed as soon as seed 1's next
    checkpoint version is being built next to its previous one; then it is launched again, and resumes
    every seed from the step they all have (each seed's store keeps its previous version).
    """
    pytest.importorskip("hydra_plugins.hydra_submitit_launcher")  # the distributed extras, like the others
    pop = tmp_path / "rpf_seeds0-1"
    seeds = POP_SWEEP[-1]  # training.seeds=[0,1]
    job = [sys.executable, "scripts/train.py", *COMMON[2:], "agent=rpf", seeds, f"hydra.run.dir={pop}"]
    first, last = (pop / m for m in (POPS[pop.name][0], POPS[pop.name][-1]))
    proc = subprocess.Popen(job, cwd=ROOT, env=_env(), stdout=subprocess.DEVNULL, stderr=subprocess.STDOUT)
    try:
        while proc.poll() is None and not (has_checkpoint(last) and writing_checkpoint(last)):
            time.sleep(0.002)  # the window lasts as long as one seed's checkpoint takes to write
        if proc.poll() is not None:
            pytest.skip("the job ended before the window was caught")
        proc.kill()
    finally:
        proc.kill()
        proc.wait(60)
    assert TOTAL not in steps_of(first)
    again = subprocess.run(job, cwd=ROOT, env=_env(), capture_output=True, text=True, timeout=600)
    assert again.returncode == 0, again.stderr[-2000:]
    [at] = resumed_at(pop)
    assert 0 < at < TOTAL
    for m in POPS[pop.name]:
        assert (pop / m / "metrics.csv").read_bytes() == pop_uninterrupted[f"{pop.name}/{m}"], m
