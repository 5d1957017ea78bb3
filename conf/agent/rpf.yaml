# The ensemble RPF agent (paper Sect. II, Table II).
defaults:
  - base_agent             # the schema (rpf_torchrl.config.AgentConfig)
  - _self_

name: rpf                  # run-folder and metric label
num_members: 10            # K, ensemble members
prior_scale: 1.0           # beta, weight of the frozen randomized prior network
p_add: 0.5                 # probability that a transition enters a member's bootstrap subset
bootstrap_masks: transition  # a mask per transition (Algorithm 1) or per position from the oldest (position: the authors' Keras memory)
exploration: thompson      # greedy with member nu, drawn uniformly per episode (Algorithm 1)
gamma: 0.99                # discount factor
lr: 5.0e-4                 # Adam learning rate
batch_size: 32             # minibatch per member
huber_delta: 10.0          # Huber loss threshold delta
double_dqn: true           # Double DQN target (online argmax, target evaluation)
target_action: member      # who picks the Double DQN action at s': member (its own online net, the paper) or ensemble (the members' mean online Q)
target_update_interval: 20000  # hard target update every N updates
cv_safe: 0.2               # confidence threshold c_v^safe of the gated evaluation policy
network:
  slot_hidden: [32, 16]    # shared per-vehicle layers (the two 1-D convolutions: 32 then 16 filters)
  ego_hidden: 16           # ego dense layer
  joint_hidden: 64         # joint dense layer after concatenating ego and the 4 slots
  prior_joint_hidden: null # the prior's joint dense layer; null = joint_hidden (the authors' code: one architecture)
  dueling: true            # dueling V + A head (mean advantage)
  init: torch              # weight init of f and the prior: torch (nn.Linear's; the measured default, README Assumptions), keras (the authors' Keras 2.3.1 code, exactly) or xavier_normal (untruncated, dense fans; the pre-round-3 default)
