# CQL (Kumar et al. 2020) with TorchRL's CQLLoss: a tanh-normal actor with SAC's entropy
# tuning and 2 critics penalised for valuing actions outside the data. The paper gives no
# settings for its baselines; these follow the CQL paper / CORL for continuous control.
defaults:
  - /schema/algo@_here_
  - _self_

name: cql
loss:
  _target_: torchrl.objectives.CQLLoss
  min_q_weight: 5.0           # weight of the conservative penalty
  temperature: 1.0
  num_random: 10              # random actions per state in the penalty
  with_lagrange: false
  deterministic_backup: true
  max_q_backup: false
  loss_function: l2
optim:
  actor_lr: 1.0e-4            # the CQL paper's actor rate (the critics' is the default)
policy_delay: 1
