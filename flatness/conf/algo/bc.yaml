# Behaviour cloning with TorchRL's BCLoss: the deterministic actor regresses on the logged
# actions (mean squared error in the scaled action space). A copy of the PI controller.
defaults:
  - /schema/algo@_here_
  - _self_

name: bc
loss:
  _target_: torchrl.objectives.BCLoss
  loss_function: l2
policy_delay: 1   # BC has no delayed group (flatness.objectives.recipes): every update trains all
