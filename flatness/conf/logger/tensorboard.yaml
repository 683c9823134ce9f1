# TorchRL's TensorboardLogger under <run dir>/logs (pip install -e ".[tensorboard]").
defaults:
  - /schema/logger@_here_
  - _self_
backend: tensorboard
