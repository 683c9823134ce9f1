# The observation also holds the 4 actual actuator positions (Markov under actuator lag).
defaults:
  - /schema/mdp@_here_
  - _self_

name: markov
target: [0.0, 0.0, 0.0, 0.0]  # [I] at the 4 sensors (see paper.yaml)
