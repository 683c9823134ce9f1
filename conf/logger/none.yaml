# No TorchRL logger: metrics.csv only.
defaults:
  - logger_schema
  - _self_
backend: none
