# @package _global_
# SQL with the paper's Table 2 hyperparameters (flatness/conf/algo/sql.yaml as shipped), 5 seeds:
#   flatness-train -m experiment=paper_table2 hydra/launcher=joblib
defaults:
  - override /algo: sql

hydra:
  sweeper:
    params:
      seed: 0,1,2,3,4
