# TD3+BC (Fujimoto & Gu 2021) with TorchRL's TD3BCLoss: 2 critics, the actor uses the first.
# The paper's Fig. 4 baseline; α = 2.5 as recommended there. Other settings as sql.yaml.
defaults:
  - /schema/algo@_here_
  - _self_

name: td3bc
loss:
  _target_: torchrl.objectives.TD3BCLoss
  num_qvalue_nets: 2
  alpha: 2.5
  policy_noise: 0.2
  noise_clip: 0.5
  loss_function: l2
