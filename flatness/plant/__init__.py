"""The embedded default plant: the simulated stand (:mod:`.mill`), the factory PI controller
(:mod:`.pi`), the oracle that reads the true state (:mod:`.reference`) and the PI-controlled
mill's per-step log (:mod:`.simulate`). Its TorchRL environment is
:class:`flatness.envs.MillEnv`, one floor up.

May import: the ground floor only (``schema``, ``params``, ``cache``, ``runs``).
"""

from flatness.plant.mill import MillParams, MillPlant
from flatness.plant.pi import PIController, PIParams

__all__ = ["MillParams", "MillPlant", "PIController", "PIParams"]
