# TorchRL's MLFlowLogger (pip install -e ".[mlflow]"): a file store under <run dir>/logs by
# default; logger.kwargs.tracking_uri=http://host:5000 logs to a tracking server instead.
defaults:
  - /schema/logger@_here_
  - _self_
backend: mlflow
