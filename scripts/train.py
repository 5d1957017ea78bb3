"""Train an agent with Hydra.

    python scripts/train.py                              # RPF, seed 0, the paper's numbers
    python scripts/train.py agent=dqn seed=3             # the DQN baseline
    python scripts/train.py experiment=quick             # the README's short run
    python scripts/train.py -m seed=0,1,2,3,4 agent=rpf,dqn                       # a sequential sweep
    python scripts/train.py -m seed=0,1 agent=rpf,dqn hydra/launcher=joblib       # parallel processes
    python scripts/train.py -m training.seeds=[0,1,2,3,4] agent=rpf,dqn           # a population per agent
"""

import hydra
from omegaconf import DictConfig, OmegaConf

import rpf_torchrl.config  # noqa: F401  (registers the schemas in the ConfigStore)
from rpf_torchrl.train import train


@hydra.main(version_base="1.3", config_path="../conf", config_name="config")
def main(cfg: DictConfig) -> list[float]:
    print(OmegaConf.to_yaml(cfg, resolve=True))
    finals = train(cfg)
    finals = finals if isinstance(finals, list) else [finals]  # a population: one per seed
    for f in finals:
        print({k: v for k, v in f.items() if k.startswith("eval/") or k in ("steps", "run_dir")})
    return [f["eval/return"] for f in finals]


if __name__ == "__main__":
    main()
