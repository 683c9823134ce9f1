# SQL distilling the learned MPC (flatness/controllers/teacher.py): the actor network of SQL,
# trained on the log and on short rollouts of the run's offset-free model (as mopo_sql),
# with every batch labelled by the learned MPC of the same train coils. The behaviour-
# cloning term pulls the actor towards the MPC's action (loss.bc_anchor: teacher), on the
# logged rows and on the model's, instead of towards the logged PI's; the value term
# (α, the N critics' mean) may improve on it. The deployed policy is the network alone.
# α is 0 by default: with the value term on, the actor gains in the middle of the strip and
# loses more at the edges on the plant, falling behind the MPC there (docs/results.md, "An
# offline-RL controller that reaches the learned MPC").
# Needs mdp=history with mdp.history >= 28 and model=offset_free, as
# `flatness-train experiment=recommended_sql` sets them (with mdp.action=increment: the
# actor learns the MPC's moves; absolute: its setpoints).
defaults:
  - mopo_sql
  - _self_

name: mpc_sql
loss:
  alpha: 0.0            # the value term against the pull towards the MPC (0: cloning alone)
  bc_anchor: teacher
model_based:
  rollout_length: 20    # [steps]: long enough to leave the PI's states for the actor's own
  rollout_starts: 256   # logged train states per refresh
  retain: 20            # refreshes the model buffer holds (102,400 model transitions)
  noise: 0.05           # exploration noise on the scaled action in the rollouts
# algo.teacher.*: the learned MPC of the train coils (algo.teacher.mpc.* as algo=mpc designs
# it), the model's rollouts following the actor, refreshed with the current actor every
# algo.model_based.refresh_every updates (as DAgger; rollouts=teacher: the MPC's own closed
# loop): the defaults of flatness.controllers.teacher.TeacherParams
teacher: {}
