# @package _global_
# Paper Fig. 3(a): the number of critics N in {2, 4, 6, 8, 10} with alpha = 2.5, 5 seeds each
# (25 runs): flatness-train -m experiment=paper_fig3a hydra/launcher=joblib
defaults:
  - override /algo: sql

algo:
  loss:
    alpha: 2.5
hydra:
  sweeper:
    params:
      algo.loss.num_qvalue_nets: 2,4,6,8,10
      seed: 0,1,2,3,4
