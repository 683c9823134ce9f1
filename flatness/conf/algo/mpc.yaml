# The learned-model predictive controller (flatness.controllers.mpc): designed, not trained, from
# the offset-free model of the train coils (model.offset_free.*, its bootstrap seeded by
# `seed`). Needs mdp=history with mdp.history >= model.offset_free.lags + ar_order (28):
# experiment=recommended sets both. Its move penalty and horizon were chosen in the learned
# model, not on the plant (docs/algorithms.md and docs/results-archive.md, "A controller learned from the log").
defaults:
  - /schema/algo_mpc@_here_
  - _self_

name: mpc
mpc:
  horizon: 20           # [samples] prediction horizon (4 s)
  move_penalty: 1.0     # a full-range setpoint move weighs as 1 I² of mean squared error
  members: ensemble     # ensemble: expected cost over the elites (robust); mean: their mean model
  sweeps: 10            # projected coordinate-descent sweeps of the bounded QP
