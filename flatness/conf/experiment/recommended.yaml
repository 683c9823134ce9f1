# @package _global_
# The recommended configuration (README command 1): the learned MPC (algo=mpc) on the history
# MDP, evaluated in the offset-free model, which ranks controllers like the plant, and on the
# simulated plant, on the embedded stand as a mill runs it: the rolling force owned by gauge
# control, a measured disturbance the controller feeds forward and never moves (stand=agc;
# stand=paper gives the paper's stand, the force moved by the flatness controller). The
# paper's configuration stays the default of plain `flatness-train`.
defaults:
  - override /stand: agc
  - override /mdp: history
  - override /model: offset_free
  - override /algo: mpc

mdp:
  history: 28           # model.offset_free.lags + ar_order: what the MPC's observer reads

model:
  offset_free:
    coils: odd          # the judge: a model of every other train coil; the MPC is designed on
                        # the others (docs/evaluation.md, "A judge that is not the designer")
