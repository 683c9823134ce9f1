# The offset-free dynamics ensemble (flatness.models.offset_free): identified in differences
# with a disturbance observer, ranks controllers like the plant (docs/evaluation.md, "An evaluation
# model that ranks like the plant"). Needs mdp=history. Meaning of every entry:
# flatness.models.offset_free.OffsetFreeParams.
defaults:
  - /schema/model@_here_
  - _self_

name: offset_free
offset_free:
  lags: 16           # input-change lags of the impulse response [samples]
  delay: 1           # input changes younger than this do not reach the shapemeter [samples]
  ar_order: 12       # lags of the disturbance change's autoregression
  skip_head: 50      # samples after a coil start left out of the fit (weld-seam transient)
  gls_iterations: 10
  ridge: 1.0e-6
  ensemble_size: 7   # members, each on a bootstrap resample of whole train coils
  num_elites: 5
  bootstrap: true
  seed: 0
  disturbance: vector  # the disturbance change's autoregression across the sensors: vector
                       # (coupled, correlated innovations) or diagonal (each sensor alone)
  coils: all        # the train coils fitted: all, or a half (even, odd); a designed controller
                     # is designed on the other half (docs/evaluation.md, "A judge that is not the designer")
