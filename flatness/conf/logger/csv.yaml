# TorchRL's CSVLogger (one CSV per scalar under <run dir>/logs); metrics.csv is always written.
defaults:
  - /schema/logger@_here_
  - _self_
backend: csv
