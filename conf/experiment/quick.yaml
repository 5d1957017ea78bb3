# @package _global_
# The README's main job: a short run that trains and evaluates in a few minutes on two cores and
# visibly learns. Scaled down from the paper: fewer steps, an earlier learning start, a faster
# target update, a smaller replay memory; every other number as in Table II.
defaults:
  - override /training: default
  - override /evaluation: default

experiment_name: quick     # runs go to outputs/quick/<agent>_seed<seed>
training:
  total_steps: 40000       # environment steps (the paper: 3M)
  num_envs: 4              # environments stepped together
  steps_per_collect: 25    # steps per environment per collector batch
  learning_starts: 2000    # updates begin after this many steps (the paper: 50k)
  replay_capacity: 40000   # replay memory (the paper: 500k)
  checkpoint_interval: 10000  # steps between checkpoints
agent:
  target_update_interval: 1000  # hard target update every N updates (the paper: 20k)
evaluation:
  interval: 10000          # steps between evaluations (the paper: 50k)
  num_episodes: 100        # the fixed test set
  ood_speeds: [10, 12, 14, 16, 18, 20]  # a coarser OOD sweep for the quick evaluation
logger:
  log_interval: 2000       # steps between train/ and time/ metrics
