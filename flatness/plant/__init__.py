"""The embedded default plant: the simulated stand and the factory PI controller (its
TorchRL environment is :class:`flatness.envs.MillEnv`)."""

from flatness.plant.mill import MillParams, MillPlant
from flatness.plant.pi import PIController, PIParams

__all__ = ["MillParams", "MillPlant", "PIController", "PIParams"]
