# A residual on the learned MPC (flatness/controllers/residual.py): the MPC of algo.residual.mpc,
# designed from the offset-free model of the train coils, plus a correction of at most
# algo.residual.bound of each setpoint's range, learned by SQL on the log and on short
# rollouts of the run's learned model (as mopo_sql). The behaviour-cloning term pulls the
# policy towards the MPC's action (loss.bc_anchor: base), not towards the logged PI's, and
# measures the correction in units of its bound (loss.bc_scale, 2 x bound by default).
# Needs mdp=history with mdp.history >= 28, mdp.action=absolute and model=offset_free, as
# `flatness-train experiment=residual` sets them.
defaults:
  - mopo_sql
  - _self_

name: residual_sql
loss:
  alpha: 2.5            # the value term against the pull towards the MPC
  bc_anchor: base
# algo.residual.*: its base (the learned MPC of the same log, algo.residual.mpc.* as
# algo=mpc designs it) and its bound, the largest correction per actuator (a share of its
# range, docs/results-archive.md, "A residual on the learned MPC"): the defaults of
# flatness.controllers.residual.ResidualParams
residual: {}
