# How policies are evaluated (flatness.evaluate.EvalParams). During training: `episodes`
# PNNEnv episodes of `horizon` steps every train.eval_every updates, always from the same
# initial states and noise (seed fixed). At the end: `final_episodes` episodes of the policy
# and of the factory PI from the same states, in PNNEnv and, for the simulated mill, on the
# true plant (MillEnv).
defaults:
  - /schema/eval@_here_
  - _self_

episodes: 32
horizon: 50          # the paper's evaluation episodes (its final rewards -60 ... -92)
final_episodes: 128
mode: ts1            # PNNEnv: ts1 (a random elite per step, sampled) or mean
split: test
start: coil_start    # or any
plant: true
seed: 1000
