# @package _global_
# The paper's full scale: 3M steps, every number of Table II, evaluation every 50k steps.
defaults:
  - override /training: default
  - override /evaluation: default

experiment_name: paper     # runs go to outputs/paper_runs/<agent>_seed<seed>
training:
  total_steps: 3000000     # 3M training steps (paper Sect. IV)
  num_envs: 1              # one environment per agent (Algorithm 1)
  steps_per_collect: 1     # one environment step, then one update of every member (Algorithm 1)
  learning_starts: 50000   # N_start
  replay_capacity: 500000  # M_replay
evaluation:
  interval: 50000          # evaluate every 50k steps
  num_episodes: 100        # on 100 fixed test episodes
hydra:
  run:
    dir: outputs/paper_runs/${rpf_run_name:${agent.name},${seed},${training.seeds}}   # keeps outputs/paper/ for the committed results
  sweep:
    dir: outputs/paper_runs                             # all seeds and agents side by side
    subdir: ${rpf_run_name:${agent.name},${seed},${training.seeds}}  # each job's folder (a population's holds one per seed)
