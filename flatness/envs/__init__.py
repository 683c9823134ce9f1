"""Environments with one set of specs and keys: :class:`MillEnv` (the simulated mill, the
ground truth) and :class:`PNNEnv` (the learned PNN ensemble), both TorchRL ``EnvBase``."""

from flatness.envs.mill_env import MDPS, MillEnv
from flatness.envs.pnn_env import PNNEnv, initial_states, steady_states, steady_windows

__all__ = ["MDPS", "MillEnv", "PNNEnv", "initial_states", "steady_states", "steady_windows"]
