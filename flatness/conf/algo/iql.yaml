# IQL (Kostrikov et al. 2021) with TorchRL's IQLLoss: expectile regression of V on Q,
# advantage-weighted regression of a tanh-normal actor. Settings of the IQL paper (MuJoCo).
defaults:
  - /schema/algo@_here_
  - _self_

name: iql
loss:
  _target_: torchrl.objectives.IQLLoss
  num_qvalue_nets: 2
  expectile: 0.7
  temperature: 3.0            # β of the advantage weights exp(β A)
  loss_function: l2
policy_delay: 1
