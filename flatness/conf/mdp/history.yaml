# A policy with memory: each sample gives one frame (4 flatness values, the 4 setpoints in
# force when they were measured, the 4 actual actuator positions where the log has them);
# the policy observes the last `history` frames side by side, oldest first, as TorchRL's
# CatFrames stacks them (the dataset stores each frame once and stacks on sampling).
# With action=increment the policy moves the setpoints by at most the logged spread of
# their changes per sample (meta.json: mdp.increment.spread) from the setpoints in force.
defaults:
  - /schema/mdp@_here_
  - _self_

name: history
# mdp.history: the frames of memory; its default was chosen against shorter and longer
# memories (docs/results-archive.md, "A policy with memory")
action: increment
