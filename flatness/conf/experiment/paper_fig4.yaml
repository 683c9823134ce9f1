# @package _global_
# Paper Fig. 4: SQL against BC, CQL, IQL and TD3+BC, 5 seeds each (25 runs):
#   flatness-train -m experiment=paper_fig4 hydra/launcher=joblib
hydra:
  sweeper:
    params:
      algo: bc,cql,iql,td3bc,sql
      seed: 0,1,2,3,4
