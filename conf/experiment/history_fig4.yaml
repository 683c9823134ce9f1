# @package _global_
# Fig. 4's comparison on the history MDP (mdp=history: 8 samples of memory, setpoint
# increments scaled by their logged spread), beside the paper's MDP (experiment=paper_fig4):
# SQL against BC, CQL, IQL and TD3+BC, 5 seeds each (25 runs):
#   flatness-train -m experiment=history_fig4 hydra/launcher=joblib
defaults:
  - override /mdp: history

hydra:
  sweeper:
    params:
      algo: bc,cql,iql,td3bc,sql
      seed: 0,1,2,3,4
