# How policies are evaluated (flatness.evaluation.EvalParams). During training: `episodes`
# PNNEnv episodes of `horizon` steps from coil starts every train.eval_every updates, always
# from the same initial states and noise (seed fixed). At the end, with the same random
# numbers for every controller, in PNNEnv and, for the simulated mill, on the true plant
# (MillEnv), two protocols:
# - steady (the headline, `protocol`): episodes of `steady_horizon` samples from sample
#   `steady_start` of a coil, after the head end, every controller warm-started from the
#   setpoints in force (PNNEnv: logged test-coil states and their setpoints; MillEnv: all
#   controllers take over from the same factory-PI head end), with the yardsticks on the
#   plant (PI without operators, re-tuned PI, oracle, holding the setpoints);
# - paper: `final_episodes` episodes of `horizon` steps from coil starts (the paper's).
# A mill's own data has no factory PI to compare with (the tool's generic PI is not the
# mill's controller): its steady baselines are the logged behaviour over the same windows and
# a behaviour clone of the logged controller (config `clone`, BC) in the same learned model.
defaults:
  - /schema/eval@_here_
  - _self_

episodes: 32
horizon: 50          # the paper's evaluation episodes
final_episodes: 128
mode: ts1            # PNNEnv: ts1 (a random elite per step, sampled) or mean
split: test
start: coil_start    # or any
plant: true
seed: 1000
protocol: steady     # the headline of the summary and the report: steady or paper
steady_start: 50     # [samples] after the head end (the PI holds its presets for 20)
steady_horizon: 250  # [samples] steady rolling scored over this many samples
clone_steps: 3000    # updates of the behaviour clone (a mill's own data; 0: none)
fqe: false          # mdp=history: FQE of the policy and the PI on the log; off: it ranks the
                    # ranking zoo's controllers unlike the plant (docs/evaluation.md, "FQE:
                    # why it is not a second opinion")
fqe_steps: 1000     # Adam updates of each FQE critic (batch 2048)
# eval.verdict.*: the verdict from the log and its logging plan (docs/evaluation.md, "The
# verdict"); its thresholds are flatness.evaluation.verdict.VerdictParams's
