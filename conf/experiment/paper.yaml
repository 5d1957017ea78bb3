# @package _global_
# The paper's full scale: 3M steps, every number of Table II, evaluation every 50k steps.
defaults:
  - override /training: default
  - override /evaluation: default

experiment_name: paper     # runs go to outputs/paper_runs/<agent>_seed<seed>
training:
  total_steps: 3000000     # 3M training steps (paper Sect. IV)
  learning_starts: 50000   # N_start
  replay_capacity: 500000  # M_replay
evaluation:
  interval: 50000          # evaluate every 50k steps
  num_episodes: 100        # on 100 fixed test episodes
hydra:
  run:
    dir: outputs/paper_runs/${agent.name}_seed${seed}   # keeps outputs/paper/ for the committed results
  sweep:
    dir: outputs/paper_runs                             # all seeds and agents side by side
    subdir: ${agent.name}_seed${seed}                   # each job's folder
