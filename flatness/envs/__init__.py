"""Learned environments: :class:`PNNEnv` (the PNN ensemble as a TorchRL ``EnvBase``)."""

from flatness.envs.pnn_env import PNNEnv, initial_states

__all__ = ["PNNEnv", "initial_states"]
