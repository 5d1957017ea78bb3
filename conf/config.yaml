# The main config: composed from the groups below; every value is checked against
# the dataclass schemas in rpf_torchrl/config.py (types at compose time, ranges before training).
defaults:
  - base_config            # the schema (rpf_torchrl.config.Config)
  - env: intersection      # the simulator (paper Sect. III-A, Table I)
  - agent: rpf             # rpf (ensemble RPF, K=10) or dqn (Double DQN baseline)
  - training: default      # the training loop (Algorithm 1, Table II)
  - evaluation: default    # the fixed test set and the out-of-distribution sweep
  - logger: csv            # csv (default) or tensorboard
  - _self_                 # this file's values; the experiment preset below may override them
  - experiment: null       # presets: paper (full scale), quick (README main job); a misspelt one fails

seed: 0                    # seeds every RNG of the run (torch, numpy, random, env, buffer, member sampler)
experiment_name: default   # names the folder under outputs/ that holds the runs

hydra:
  run:
    dir: outputs/${experiment_name}/${rpf_run_name:${agent.name},${seed},${training.seeds}}   # <agent>_seed<seed>, or <agent>_seeds0-1-.. for a population
  sweep:
    dir: outputs/${experiment_name}/multirun                    # a multirun's folder
    subdir: ${rpf_run_name:${agent.name},${seed},${training.seeds}}  # each job's folder, by agent and seed(s)
  job:
    chdir: false           # keep the working directory; the run folder is passed explicitly
