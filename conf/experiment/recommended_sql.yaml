# @package _global_
# The recommended pipeline with a controller trained by SQLLoss (algo=mpc_sql): the learned
# MPC of experiment=recommended distilled into SQL's actor network on the log and on the
# offset-free model's rollouts, every state labelled with the MPC's action, the N critics'
# value term on top. The MDP's action is the absolute setpoint (the MPC's own output);
# `flatness-train experiment=recommended_sql`.
defaults:
  - override /mdp: history
  - override /model: offset_free
  - override /algo: mpc_sql

mdp:
  history: 28           # model.offset_free.lags + ar_order: what the MPC's observer reads
  action: absolute      # the actor clones the MPC's setpoints
train:
  steps: 10000
