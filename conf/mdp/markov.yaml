# The observation also holds the 4 actual actuator positions (Markov under actuator lag).
defaults:
  - /schema/mdp@_here_
  - _self_

name: markov
target: [-1.506612, 0.5032, 0.5032, -1.506612]  # [I] at the 4 sensors (see paper.yaml)
