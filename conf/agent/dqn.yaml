# The Double DQN baseline: the same code with K=1, no prior, every transition kept, epsilon-greedy.
defaults:
  - base_agent             # the schema (rpf_torchrl.config.AgentConfig)
  - _self_

name: dqn                  # run-folder and metric label
num_members: 1             # a single network
prior_scale: 0.0           # no prior network
p_add: 1.0                 # every transition is used
bootstrap_masks: transition  # masks all True either way (p_add = 1)
exploration: egreedy       # epsilon-greedy on the masked greedy action
eps_init: 1.0              # initial exploration constant (Table II)
eps_end: 0.05              # final exploration constant (Table II)
eps_annealing_steps: 1000000  # final exploration iteration (Table II)
gamma: 0.99                # discount factor
lr: 5.0e-4                 # Adam learning rate
batch_size: 32             # minibatch
huber_delta: 10.0          # Huber loss threshold delta
double_dqn: true           # Double DQN target
target_action: member      # the Double DQN action at s': member (the paper); ensemble = the same with one member
target_update_interval: 20000  # hard target update every N updates
cv_safe: .inf              # no confidence criterion: a single network has no spread
network:
  slot_hidden: [32, 16]    # shared per-vehicle layers (32 then 16 filters)
  ego_hidden: 16           # ego dense layer
  joint_hidden: 64         # joint dense layer
  dueling: true            # dueling V + A head
  init: torch              # weight init: torch (nn.Linear's; the measured default, README Assumptions), keras (the authors' Keras 2.3.1 code, exactly) or xavier_normal (untruncated, dense fans; the pre-round-3 default)
