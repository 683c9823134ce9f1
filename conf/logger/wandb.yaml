# TorchRL's WandbLogger (pip install -e ".[wandb]"); offline by default, `wandb sync` later.
defaults:
  - logger_schema
  - _self_
backend: wandb
project: flatness
kwargs:
  mode: offline
