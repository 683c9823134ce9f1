# TorchRL's WandbLogger (pip install -e ".[wandb]"); offline by default, `wandb sync` later.
defaults:
  - /schema/logger@_here_
  - _self_
backend: wandb
kwargs:
  mode: offline
