# The observation also holds the 4 actual actuator positions (Markov under actuator lag).
defaults:
  - mdp_schema
  - _self_

name: markov
