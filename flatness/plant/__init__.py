"""The embedded default plant: the simulated stand (:mod:`.mill`), the family of mills
the benchmarks score (:mod:`.family`) and the PI-controlled mill's per-step log
(:mod:`.simulate`). The controllers that run it — the factory PI that writes the log, the
oracle that reads the true state — are in :mod:`flatness.controllers`, on this floor; its
TorchRL environment is :class:`flatness.envs.MillEnv`, one floor up.

May import: the ground floor and the plant's controllers (:mod:`flatness.controllers.pi`).
"""

from flatness.plant.mill import MillParams, MillPlant

__all__ = ["MillParams", "MillPlant"]
