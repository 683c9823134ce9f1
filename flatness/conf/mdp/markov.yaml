# The observation also holds the 4 actual actuator positions (Markov under actuator lag).
defaults:
  - /schema/mdp@_here_
  - _self_

name: markov
