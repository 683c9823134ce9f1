# @package _global_
# The paper's Fig. 3 axis (alpha) where learning works: SQL (N = 4, the mean actor) against
# TD3+BC (N = 2, the first critic) on the history MDP, alpha in {1, 2.5, 5, 10}, 5 seeds
# each (40 runs, 10k updates); docs/results.md:
#   flatness-train -m experiment=history_sql_alpha hydra/launcher=population \
#     hydra.launcher.n_jobs=2 hydra.launcher.threads=1
# The population launcher trains each algorithm's 20 runs as populations (alpha and the seed
# may differ within one).
defaults:
  - override /mdp: history

train:
  steps: 10000
  eval_every: 2000
hydra:
  sweeper:
    params:
      algo: sql,td3bc
      algo.loss.alpha: 1,2.5,5,10
      seed: 0,1,2,3,4
