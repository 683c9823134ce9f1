# TorchRL's TensorboardLogger under <run dir>/logs (pip install -e ".[tensorboard]").
defaults:
  - logger_schema
  - _self_
backend: tensorboard
