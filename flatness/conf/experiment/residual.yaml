# @package _global_
# A residual on the learned MPC (algo=residual_sql): the recommended controller of
# experiment=recommended plus a bounded correction learned by model-based SQL. The residual's
# critics score setpoints, so the MDP's action is the absolute setpoint (the MPC's own output);
# `flatness-train experiment=residual`.
defaults:
  - recommended         # the history MDP with the MPC's frames, the offset-free model
  - override /algo: residual_sql
  - _self_

mdp:
  action: absolute      # the residual adds to the MPC's setpoints
train:
  steps: 10000          # as the model-based rows of docs/results-archive.md
