"""The embedded default plant: simulated stand, factory PI controller, TorchRL env."""

from flatness.plant.env import MillEnv
from flatness.plant.mill import MillParams, MillPlant
from flatness.plant.pi import PIController, PIParams

__all__ = ["MillEnv", "MillParams", "MillPlant", "PIController", "PIParams"]
