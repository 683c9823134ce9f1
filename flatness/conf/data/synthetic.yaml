# The embedded default: a simulated final stand of a cold tandem mill under factory PI
# control (flatness/plant). Every physics and controller parameter can be overridden,
# e.g. data.mill.sensor_noise_sd=0.3 or data.controller.deadband=[0.3,0.4,0.3,1.0];
# `flatness-data --cfg job` prints them all, their meaning is in the docstrings of
# flatness.plant.mill and flatness.controllers.pi. data.seed (the coil split and the
# simulation, independent of the training seed) and data.split.* (train / val / test by
# coil) are the defaults of flatness.cli.config.SyntheticDataConfig, as data=historian's.
defaults:
  - /schema/synthetic@_here_
  - _self_

source: synthetic
num_coils: 100        # C: coils rolled
coil_length: 1000     # T: samples per coil (0.2 s each)
batch_coils: null     # coils simulated in parallel; null = all at once
validation:
  min_coil_length: 2  # the simulator's coils are as long as asked; all other checks apply
