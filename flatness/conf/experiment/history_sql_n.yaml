# @package _global_
# The paper's Table 2 / Fig. 4 axis (the number of critics N) where learning works: SQL on
# the history MDP at alpha 2.5, N in {2, 4, 10}, 5 seeds each (15 runs, 10k updates), beside
# TD3+BC at the same alpha (experiment=history_sql_alpha) and the baselines
# (experiment=history_fig4); docs/results.md:
#   flatness-train -m experiment=history_sql_n hydra/launcher=population \
#     hydra.launcher.n_jobs=2 hydra.launcher.threads=1
# A part of it: add e.g. algo.loss.num_qvalue_nets=2,10 (the command line wins over the
# sweep below); an interrupted sweep continues with resume=true and the same sweep dir.
defaults:
  - override /mdp: history
  - override /algo: sql

algo:
  loss:
    alpha: 2.5
train:
  steps: 10000
  eval_every: 2000
hydra:
  sweeper:
    params:
      algo.loss.num_qvalue_nets: 2,4,10
      seed: 0,1,2,3,4
