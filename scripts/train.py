"""Train an agent with Hydra.

    python scripts/train.py                              # RPF, seed 0, the paper's numbers
    python scripts/train.py agent=dqn seed=3             # the DQN baseline
    python scripts/train.py experiment=quick             # the README's short run
    python scripts/train.py -m seed=0,1,2,3,4 agent=rpf,dqn                       # a sequential sweep
    python scripts/train.py -m seed=0,1 agent=rpf,dqn hydra/launcher=joblib       # parallel processes
    python scripts/train.py -m training.seeds=[0,1,2,3,4] agent=rpf,dqn           # a population per agent

A refused config (a value out of range, an unknown key) stops before anything is built, with a one-line
error naming the key, and removes the run folder Hydra made for it if it holds nothing else.
"""

import os
import shutil
import sys
from pathlib import Path

import hydra
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig, OmegaConf

from rpf_torchrl.checkpoint import NO_SPACE, CheckpointError, ResumeError, RunFolderError, no_space
from rpf_torchrl.config import to_config
from rpf_torchrl.train import train


def _remove_if_only_hydra(run_dir: Path, job_name: str) -> None:
    """Delete ``run_dir`` if it holds only what Hydra wrote for this job (``.hydra/``, ``<job>.log``)."""
    if run_dir.is_dir() and {p.name for p in run_dir.iterdir()} <= {".hydra", f"{job_name}.log"}:
        shutil.rmtree(run_dir, ignore_errors=True)


@hydra.main(version_base="1.3", config_path="../conf", config_name="config")
def main(cfg: DictConfig) -> list[float]:
    print(OmegaConf.to_yaml(cfg, resolve=True))
    try:
        config = to_config(cfg)
    except ValueError as e:
        hc = HydraConfig.get()
        _remove_if_only_hydra(Path(hc.runtime.output_dir), hc.job.name)
        raise SystemExit(f"error: {e}") from None
    try:
        finals = train(config, Path(HydraConfig.get().runtime.output_dir))
    except (CheckpointError, ResumeError, RunFolderError, FloatingPointError) as e:  # RunFolderBusy, NoSpaceError too
        raise SystemExit(f"error: {e}") from None
    except OSError as e:  # a write of a library (Hydra's log, the logger's files) that found the disk full
        if e.errno in NO_SPACE:
            folder = Path(e.filename).parent if e.filename else Path(HydraConfig.get().runtime.output_dir)
            raise SystemExit(f"error: {no_space(folder, e)}") from None
        raise
    finals = finals if isinstance(finals, list) else [finals]  # a population: one per seed
    for f in finals:
        print({k: v for k, v in f.items() if k.startswith("eval/") or k in ("steps", "run_dir")})
    return [f["eval/return"] for f in finals]


def _check_writable_run_dir(argv: list[str]) -> None:
    """Before Hydra creates the run folder (where a failure is a traceback): refuse, in one line, a
    ``hydra.run.dir`` / ``hydra.sweep.dir`` (else ``outputs/``) that cannot be created or written, and a
    resumed run's ``train.log`` that Hydra cannot append to. Interpolated folders are left to Hydra."""
    key = "hydra.sweep.dir=" if any(a in ("-m", "--multirun") for a in argv) else "hydra.run.dir="
    given = [a.split("=", 1)[1] for a in argv if a.startswith(key)]
    folder = Path(given[-1] if given else "outputs")
    if "${" in str(folder):
        return
    if folder.exists() and not folder.is_dir():
        raise SystemExit(f"error: cannot create the run folder {folder}: it is a file ({key[:-1]})")
    existing = next((p for p in (folder, *folder.parents) if p.exists()), Path("."))
    if not existing.is_dir() or not os.access(existing, os.W_OK | os.X_OK):
        why = "is a file" if not existing.is_dir() else "is read-only"
        raise SystemExit(f"error: cannot create the run folder {folder}: {existing} {why}; give a writable "
                         f"{key[:-1]}=...")
    log = folder / "train.log"
    # Hydra writes these through any link (appending to the log, rewriting .hydra/*.yaml): a crafted folder
    # with a link there would have it write outside the run folder
    for path in (log, folder / ".hydra", *sorted((folder / ".hydra").glob("*"))):
        if path.is_symlink():
            raise SystemExit(f"error: {path} is a symbolic link: Hydra would write through it; remove it or use "
                             "another run folder")
    if log.exists() and not os.access(log, os.W_OK):
        raise SystemExit(f"error: cannot resume in {folder}: its log {log} is read-only")


if __name__ == "__main__":
    _check_writable_run_dir(sys.argv[1:])
    main()
