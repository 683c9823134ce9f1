# Behaviour cloning with TorchRL's BCLoss: the deterministic actor regresses on the logged
# actions (mean squared error in the scaled action space). A copy of the PI controller.
defaults:
  - /schema/algo@_here_
  - _self_

name: bc
loss:
  _target_: torchrl.objectives.BCLoss
  loss_function: l2
networks:
  hidden_sizes: [256, 256]
  activation: relu
optim:
  actor_lr: 3.0e-4
policy_delay: 1
batch_size: 256
