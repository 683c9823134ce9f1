# TorchRL's CSVLogger (one CSV per scalar under <run dir>/logs); metrics.csv is always written.
defaults:
  - logger_schema
  - _self_
backend: csv
