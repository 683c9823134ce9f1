# SQL, "stable Q-learning" (Deng et al. 2023): TD3+BC with N critics, the actor maximising
# their mean. Defaults = the paper's Table 2. Table 2's "exploration noise 0.1" is for
# online data collection and has no role offline. Options: flatness.objectives.SQLLoss.
defaults:
  - /schema/algo@_here_
  - _self_

name: sql
loss:
  _target_: flatness.objectives.SQLLoss
  num_qvalue_nets: 4          # N
  alpha: 20.0                 # α of Eq. 8
  policy_noise: 0.2           # target smoothing noise (actions scaled to [-1, 1])
  noise_clip: 0.5
  loss_function: l2
  actor_q_aggregation: mean   # mean = SQL; min; first = TD3+BC
networks:
  hidden_sizes: [256, 256]
  activation: relu
optim:                        # Adam
  actor_lr: 3.0e-4
  critic_lr: 3.0e-4
gamma: 0.99
tau: 0.005                    # soft target update rate
policy_delay: 2               # actor and targets update every 2nd critic update (TD3)
batch_size: 256
