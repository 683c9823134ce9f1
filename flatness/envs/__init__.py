"""Environments with one set of specs and keys (:mod:`.specs`): :class:`MillEnv` (the
simulated mill, the ground truth), :class:`PNNEnv` (the learned PNN ensemble) and
:class:`~flatness.envs.offset_free_env.OffsetFreeEnv` (the offset-free ensemble), all
TorchRL ``EnvBase``, which evaluation code cannot tell apart.

May import: the ground floor, ``plant``, ``data`` and ``models`` (the same floor); never
``objectives`` or above.
"""

from flatness.envs.mill_env import MDPS, MillEnv
from flatness.envs.pnn_env import PNNEnv, initial_states, steady_states, steady_windows

__all__ = ["MDPS", "MillEnv", "PNNEnv", "initial_states", "steady_states", "steady_windows"]
