# @package _global_
# Fig. 4's comparison on the history MDP (mdp=history: 8 samples of memory, setpoint
# increments scaled by their logged spread), beside the paper's MDP (experiment=paper_fig4):
# SQL against BC, CQL, IQL and TD3+BC, 5 seeds each (25 runs), on the footing of the N and
# alpha sweeps (experiment=history_sql_n, history_sql_alpha: 10k updates); docs/results.md:
#   flatness-train -m experiment=history_fig4 hydra/launcher=population \
#     hydra.launcher.n_jobs=2 hydra.launcher.threads=1
# SQL and TD3+BC join populations; BC, CQL and IQL train alone, one process each.
defaults:
  - override /mdp: history

train:
  steps: 10000
  eval_every: 2000
hydra:
  sweeper:
    params:
      algo: bc,cql,iql,td3bc,sql
      seed: 0,1,2,3,4
