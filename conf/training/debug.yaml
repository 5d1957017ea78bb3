# A tiny run for the tests: seconds, not hours.
defaults:
  - base_training          # the schema (rpf_torchrl.config.TrainingConfig)
  - _self_

total_steps: 600           # environment steps of the run
num_envs: 2                # environments stepped together
steps_per_collect: 25      # steps per environment in one collector batch
learning_starts: 100       # updates begin after this many steps
replay_capacity: 2000      # replay memory size
updates_per_step: 1.0      # updates per environment step
checkpoint_interval: 200   # steps between checkpoints
resume: true               # continue from an existing checkpoint
stop_after_steps: null     # stop early as if killed (tests)
num_threads: 1             # torch threads
seeds: null                # a population's seeds (null: the single seed `seed`)
snapshot_steps: []         # networks-only agent files kept at these steps, <run>/snapshots/<step>/agent.pt
timeouts: drop             # a time-out's end in replay: drop (paper III-G), bootstrap, keras_rl (the authors' code)
fused_adam: true           # Adam's fused CPU kernel (false: single-tensor, the older commits' numbers)
