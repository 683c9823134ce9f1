# The learned-model predictive controller (flatness.controllers.mpc): designed, not trained, from
# the offset-free model of the train coils (model.offset_free.*, its bootstrap seeded by
# `seed`). Needs mdp=history with mdp.history >= model.offset_free.lags + ar_order (28):
# experiment=recommended sets both. Its move penalty and horizon were chosen in the learned
# model, not on the plant (docs/algorithms.md and docs/results-archive.md, "A controller learned from the log").
defaults:
  - /schema/algo_mpc@_here_
  - _self_

name: mpc
# algo.mpc.*: the design (horizon, move penalty, members, sweeps, bounds), its defaults and
# their meaning in flatness.controllers.mpc.MPCParams; the residual's base (algo=residual_sql)
# and the teacher (algo=mpc_sql) are designed from the same defaults
