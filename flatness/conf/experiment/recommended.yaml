# @package _global_
# The recommended configuration (README command 1): the learned MPC (algo=mpc) on the history
# MDP, evaluated in the offset-free model, which ranks controllers like the plant, and on the
# simulated plant. The paper's configuration stays the default of plain `flatness-train`.
defaults:
  - override /mdp: history
  - override /model: offset_free
  - override /algo: mpc

mdp:
  history: 28           # model.offset_free.lags + ar_order: what the MPC's observer reads

model:
  offset_free:
    coils: odd          # the judge: a model of every other train coil; the MPC is designed on
                        # the others (docs/evaluation.md, "A judge that is not the designer")
