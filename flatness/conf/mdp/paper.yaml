# Paper (Deng et al. 2023): observation = 4 flatness values, action = 4 actuator
# setpoints, reward = -mean |flatness - target| of the next state (Eq. 9 at zero target).
defaults:
  - /schema/mdp@_here_
  - _self_

name: paper
# mdp.target (every mdp): [I] at the 4 sensors, the one target of the reward and of the
# simulated factory PI; zero by default (flatness.schema.DEFAULT_TARGET), the paper's goal
# (Eq. 9). A target curve sets reward and PI alike, e.g. the one the paper's Table 1 implies
# (flatness.schema.TABLE1_TARGET):
#   mdp.target=[-1.506612,0.5032,0.5032,-1.506612]
