# Paper (Deng et al. 2023): observation = 4 flatness values, action = 4 actuator
# setpoints, reward = -mean |flatness| of the next state (Eq. 9).
defaults:
  - /schema/mdp@_here_
  - _self_

name: paper
