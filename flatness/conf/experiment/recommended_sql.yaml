# @package _global_
# The recommended pipeline with a controller trained by SQLLoss (algo=mpc_sql): the learned
# MPC of experiment=recommended distilled into SQL's actor network on the log and on the
# offset-free model's rollouts, every state labelled with the MPC's action, the N critics'
# value term on top. The MDP's action is the setpoint increment: the actor learns the MPC's
# move from the setpoints in force (scaled by its logged spread) and integrates it within the
# MPC's own setpoint range: it comes closer to the MPC than cloning the absolute setpoint
# (docs/results.md, "An offline-RL controller that reaches the learned MPC");
# `flatness-train experiment=recommended_sql` (mdp.action=absolute clones the setpoints).
defaults:
  - recommended         # the history MDP with the MPC's frames, the offset-free model
  - override /algo: mpc_sql
  - _self_

mdp:
  action: increment     # the actor clones the MPC's moves
train:
  steps: 10000
