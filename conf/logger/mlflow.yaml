# TorchRL's MLFlowLogger (pip install -e ".[mlflow]"); a local file store by default.
defaults:
  - logger_schema
  - _self_
backend: mlflow
project: flatness
kwargs:
  tracking_uri: file:./outputs/mlruns
