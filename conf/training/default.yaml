# The training loop at the paper's scale (Algorithm 1, Table II).
defaults:
  - base_training          # the schema (rpf_torchrl.config.TrainingConfig)
  - _self_

total_steps: 3000000       # environment steps (decisions) of the run (a multiple of num_envs*steps_per_collect)
num_envs: 1                # environments stepped together by the collector (the paper: 1)
steps_per_collect: 1       # steps per environment in one collector batch (Algorithm 1: 1 step, then 1 update)
learning_starts: 50000     # no update before this many steps (N_start)
replay_capacity: 500000    # replay memory size (M_replay)
updates_per_step: 1.0      # updates of every member per environment step (Algorithm 1: 1)
checkpoint_interval: 100000  # steps between checkpoints (multiple of num_envs*steps_per_collect)
resume: true               # continue from the run folder's checkpoint if there is one
stop_after_steps: null     # stop (as if killed) after this many steps, without a final checkpoint; for tests
num_threads: 1             # torch intra-op threads per run (a multirun of 2 jobs uses both cores)
seeds: null                # a population: train these seeds in lockstep in one process (overrides seed), e.g. [0,1,2,3,4]
snapshot_steps: []         # keep a networks-only agent.pt at these steps in <run>/snapshots/<step>/, e.g. [500000,1000000,2000000]
timeouts: drop             # a time-out's end in replay: drop (paper III-G), bootstrap (kept, not terminal), keras_rl (kept + a reward-0 link to the next episode, the authors' highway code), terminal (kept as terminal, the authors' later intersection code)
fused_adam: true           # Adam's fused CPU kernel where bit-safe; false: the single-tensor kernel, bit for bit the commits before it (787d046)
fork_from: null            # a run folder whose newest checkpoints this run starts from when it has none of its own (keys may differ, logged in fork.json)
