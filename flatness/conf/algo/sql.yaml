# SQL, "stable Q-learning" (Deng et al. 2023): TD3+BC with N critics, the actor maximising
# their mean, with the paper's Table 2: the loss's settings below; the rest of Table 2 is the
# code's defaults, which every algo shares (the layers algo.networks, Adam's rates
# algo.optim.*, algo.gamma, algo.tau, algo.policy_delay, algo.batch_size: NETWORK_DEFAULTS,
# OptimSettings and UpdateParams of flatness.objectives; `flatness-train --cfg job` prints them).
# Table 2's "exploration noise 0.1" is for online data collection and has no role offline.
# Options: flatness.objectives.SQLLoss.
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
