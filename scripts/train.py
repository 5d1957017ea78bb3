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

import shutil
from pathlib import Path

import hydra
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig, OmegaConf

from rpf_torchrl.checkpoint import CheckpointError, ResumeError, RunFolderBusy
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
    except (CheckpointError, ResumeError, RunFolderBusy, FloatingPointError) as e:
        raise SystemExit(f"error: {e}") from None
    finals = finals if isinstance(finals, list) else [finals]  # a population: one per seed
    for f in finals:
        print({k: v for k, v in f.items() if k.startswith("eval/") or k in ("steps", "run_dir")})
    return [f["eval/return"] for f in finals]


if __name__ == "__main__":
    main()
