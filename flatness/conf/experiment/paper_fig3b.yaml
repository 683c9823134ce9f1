# @package _global_
# Paper Fig. 3(b): alpha in {1.5, 2.5, 3.5, 5, 10, 20, 30} with N = 4, 5 seeds each (35 runs):
#   flatness-train -m experiment=paper_fig3b hydra/launcher=joblib
defaults:
  - override /algo: sql

algo:
  loss:
    num_qvalue_nets: 4
hydra:
  sweeper:
    params:
      algo.loss.alpha: 1.5,2.5,3.5,5,10,20,30
      seed: 0,1,2,3,4
