"""The shipped Hydra configs (``config.yaml`` and its groups), package data that Hydra finds
as ``pkg://flatness.conf``; a user's own config directory is added with ``--config-dir``."""
