# @package _global_
# The README's main job: a short run that trains and evaluates in a few minutes on two cores and
# visibly learns. Scaled down from the paper: fewer steps, an earlier learning start, a faster
# target update, a smaller replay memory, DQN's epsilon annealed over the first third (as the paper's 1M of
# 3M); every other number as in Table II. Chosen by measurement: outputs/paper/README.md, "The quick run".
defaults:
  - override /training: default
  - override /evaluation: default

experiment_name: quick     # runs go to outputs/quick/<agent>_seed<seed>
training:
  total_steps: 60000       # environment steps (the paper: 3M)
  num_envs: 4              # environments stepped together
  steps_per_collect: 25    # steps per environment per collector batch
  learning_starts: 2000    # updates begin after this many steps (the paper: 50k)
  replay_capacity: 60000   # replay memory (the paper: 500k): every transition of the run
  checkpoint_interval: 10000  # steps between checkpoints
agent:
  target_update_interval: 2500  # hard target update every N updates (the paper: 20k; torch init: 3000 left RPF seed 0 at 0.84, 2000 ran DQN seed 1 away)
  eps_annealing_steps: 20000    # DQN: epsilon 1 -> 0.05 over the first third of the run (the paper: 1M of 3M)
evaluation:
  interval: 10000          # steps between evaluations (the paper: 50k)
  num_episodes: 100        # the fixed test set
  ood_speeds: [10, 12, 14, 16, 18, 20]  # a coarser OOD sweep for the quick evaluation
logger:
  log_interval: 2000       # steps between train/ and time/ metrics
