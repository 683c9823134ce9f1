# Paper (Deng et al. 2023): observation = 4 flatness values, action = 4 actuator
# setpoints, reward = -mean |flatness - target| of the next state (Eq. 9 at zero target).
defaults:
  - /schema/mdp@_here_
  - _self_

name: paper
# [I] at the 4 sensors: the one target of the reward and of the simulated factory PI.
# The default is the target curve the embedded mill's PI runs (tight edges, loose quarters;
# flatness.schema.DEFAULT_TARGET); mdp.target=[0,0,0,0] is the paper's goal of zero flatness.
target: [-1.506612, 0.5032, 0.5032, -1.506612]
