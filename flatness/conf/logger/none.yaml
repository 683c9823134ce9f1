# No TorchRL logger: metrics.csv only.
defaults:
  - /schema/logger@_here_
  - _self_
backend: none
