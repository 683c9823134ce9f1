"""A family of simulated mills: a mill drawn from stated ranges around the nominal one.

The embedded mill (:class:`~flatness.plant.mill.MillParams`,
:class:`~flatness.controllers.pi.PIParams`) is the one every setting of the project was
developed on. A real mill differs from it in every number the simulator has, and above all
in how much its logged PI and operators moved the actuators. ``data.family.seed`` draws one
mill of that variety: each physical and logging
parameter named below is the nominal value (``data.mill.*``, ``data.controller.*``, as given)
times a factor drawn from its range, or a value drawn from its range. The factory PI keeps
its tuning on its own nominal model (``data.controller.nominal_*``), so that its mismatch
grows with the draw, as a PI commissioned once and left alone would. ``seed=null`` (the
default) is the nominal mill itself, unchanged.

What is drawn, per mill (``FamilyParams``; the ranges, and why each is plausible for a cold
mill, are in ``docs/mills.md``):

* every non-zero entry of the efficiency matrix (``eff_force``, ``eff_wr``, ``eff_ir``,
  ``eff_tilt``: the cross terms too) times a factor in ``efficiency``, sign kept;
* each actuator's time constant times a factor in ``time_constant``;
* the shapemeter's dead time, an integer number of samples in ``delay_steps``;
* the thermal crown's amplitude and its time constant, each times a factor;
* the strip widths: the narrowest in ``width_low_mm``, the widest in ``width_high_mm``;
* the vibration's period and amplitude, the sensor noise and the incoming variability
  (coil-to-coil and drift), each times a factor;
* the logging: the PI's dither in ``dither_frac`` (a share of each setpoint's range) and
  the operators' intervention rate times a factor in ``operator_rate``.

Which PI runs the mill is the family's part, ``controller``:

* ``factory`` (the default): the PI above, tuned on its own nominal model;
* ``commissioned``: the same mill, its PI commissioned well on it (drawn from a stream of
  its own, so the mill and the logging are the factory part's draws of the same seed): the
  setup model near the truth (each of the drawn mill's efficiency entries times a factor in
  ``commissioned_efficiency``, each actuator's time constant times a factor in
  ``commissioned_time_constant``, the drawn dead time itself; its sensor model is the stand's),
  the deadbands times a factor in ``commissioned_deadband`` and the closed-loop time
  constants times a factor in ``commissioned_closed_loop`` (both below 1: narrower, faster).
  These are the mills on which a learned controller may have little room, where "do not
  deploy" may be the right answer.

Factors are drawn log-uniformly (×0.5 and ×2 equally likely), the dead time and the widths
uniformly. The same ``seed`` gives the same mill whatever else is configured; the draws are
recorded in the dataset's ``meta.json`` (``source.family``, ``controller`` naming the part).

Example:
    >>> from flatness.plant.mill import MillParams
    >>> from flatness.controllers.pi import PIParams
    >>> mill, pi, drawn = draw_mill(MillParams(), PIParams(), FamilyParams(seed=1000))
    >>> 1 <= mill.measurement_delay_steps <= 4, pi.dither_frac <= 0.01
    (True, True)
    >>> draw_mill(MillParams(), PIParams(), FamilyParams())[0] == MillParams()  # the nominal
    True
    >>> well = draw_mill(MillParams(), PIParams(), FamilyParams(seed=3, controller="commissioned"))
    >>> well[0] == draw_mill(MillParams(), PIParams(), FamilyParams(seed=3))[0]  # the same mill
    True
    >>> well[1].nominal_delay_steps == well[0].measurement_delay_steps, well[2]["controller"]
    (True, 'commissioned')
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from flatness.controllers.pi import PIParams
from flatness.params import Params
from flatness.plant.mill import MillParams

EFFICIENCIES = ("eff_force", "eff_wr", "eff_ir", "eff_tilt")
# family seeds >= this are scored by benchmarks/studies/bench_mills.py, never tuned on
SCORED_FROM = 1000
# data.family.controller: which PI runs the drawn mill (see the module doc)
CONTROLLERS = ("factory", "commissioned")


def _pair(lo: float, hi: float):
    return field(default_factory=lambda: [lo, hi])


@dataclass
class FamilyParams(Params):
    """``data.family.*``: which mill of the family (``seed``) and the ranges it is drawn from
    (``[low, high]``: factors on the nominal value, or values)."""

    seed: int | None = None  # null: the nominal mill; seeds < 1000 tune, >= 1000 score
    efficiency: list[float] = _pair(0.6, 1.6)  # factor on each non-zero efficiency entry
    time_constant: list[float] = _pair(0.5, 2.0)  # factor on each actuator's time constant
    delay_steps: list[int] = field(default_factory=lambda: [1, 4])  # [samples] dead time
    thermal_crown: list[float] = _pair(0.5, 2.0)  # factor on the thermal crown's amplitude
    thermal_time_constant: list[float] = _pair(0.5, 2.0)  # factor on its time constant
    width_low_mm: list[float] = _pair(800.0, 1100.0)  # [mm] the narrowest strip
    width_high_mm: list[float] = _pair(1250.0, 1700.0)  # [mm] the widest strip
    vibration_period: list[float] = _pair(0.6, 1.6)  # factor on the vibration's period
    vibration_sd: list[float] = _pair(0.5, 2.0)  # factor on its amplitude
    sensor_noise: list[float] = _pair(0.5, 2.0)  # factor on the shapemeter's noise
    incoming: list[float] = _pair(0.5, 2.0)  # factor on the incoming profile's variability
    dither_frac: list[float] = _pair(0.001, 0.01)  # [-] the PI's dither / setpoint range
    operator_rate: list[float] = _pair(0.25, 2.0)  # factor on the operators' rate
    controller: str = "factory"  # the PI's part: "factory" (nominal model) or "commissioned"
    # controller=commissioned only: the PI's setup model around the drawn mill's true one
    commissioned_efficiency: list[float] = _pair(0.9, 1.1)  # factor on each true efficiency
    commissioned_time_constant: list[float] = _pair(0.9, 1.1)  # factor on each true tau
    commissioned_deadband: list[float] = _pair(0.25, 0.5)  # factor on data.controller.deadband
    commissioned_closed_loop: list[float] = _pair(0.4, 0.7)  # factor on closed_loop_time_s

    def check_values(self, key: str) -> None:
        s = self.seed
        if s is not None and (isinstance(s, bool) or not isinstance(s, int) or s < 0):
            raise self.error(key, "seed", "must be an integer >= 0 or null (the nominal mill)")
        if self.controller not in CONTROLLERS:
            raise self.error(key, "controller", f"must be one of {list(CONTROLLERS)}")
        for f in dataclasses.fields(self):
            if f.name in ("seed", "controller"):
                continue
            lo, hi = getattr(self, f.name)
            if not 0 < lo <= hi:
                raise self.error(key, f.name, "must be [low, high] with 0 < low <= high")
        lo, hi = self.delay_steps
        if not all(isinstance(v, int) and not isinstance(v, bool) for v in (lo, hi)):
            raise self.error(key, "delay_steps", "must be two integers (samples)")
        if self.width_low_mm[1] > self.width_high_mm[0]:
            raise self.error(
                key, "width_low_mm", "must end below width_high_mm's start (narrow < wide)"
            )
        if self.dither_frac[1] >= 1:
            raise self.error(key, "dither_frac", "is a share of the range and must be < 1")
        for name, why in (
            ("commissioned_deadband", "narrower than the factory's"),
            ("commissioned_closed_loop", "faster than the factory's"),
        ):
            if getattr(self, name)[1] > 1:
                raise self.error(key, name, f"must end at or below 1 ({why})")
        for name in ("commissioned_efficiency", "commissioned_time_constant"):
            lo, hi = getattr(self, name)
            if not 0.5 <= lo <= 1 <= hi <= 2:
                raise self.error(key, name, "must hold 1 inside [0.5, 2] (near the truth)")


def log_uniform(rng: np.random.Generator, bounds: list[float], size: int | None = None):
    """A factor drawn log-uniformly from ``bounds`` (``[low, high]``: x0.5 and x2 alike)."""
    lo, hi = bounds
    return np.exp(rng.uniform(math.log(lo), math.log(hi), size))


def family_key(family: Mapping[str, Any] | None) -> dict[str, Any] | None:
    """What of the ``data.family.*`` config decides the mill, for the dataset's cache key:
    None for the nominal mill (``seed`` null), the ``factory`` part without the
    commissioning's keys (the key it had before that part existed), else all of it."""
    if (family or {}).get("seed") is None:
        return None
    family = dict(family)
    if family.get("controller", "factory") == "factory":
        family.pop("controller", None)
        for name in [k for k in family if k.startswith("commissioned_")]:
            family.pop(name)
    return family


def draw_mill(
    mill: MillParams, controller: PIParams, family: FamilyParams
) -> tuple[MillParams, PIParams, dict[str, Any] | None]:
    """The mill of ``family.seed`` around ``mill`` and ``controller`` (the nominal ones) and
    the draws (None for ``seed=None``: the nominal mill and PI themselves)."""
    if family.seed is None:
        return mill, controller, None
    rng = np.random.default_rng([family.seed, 0x6D696C6C])  # "mill": its own stream

    def factor(name: str, size: int | None = None):
        return log_uniform(rng, getattr(family, name), size)

    drawn: dict[str, Any] = {"seed": family.seed}
    changes: dict[str, Any] = {}
    for name in EFFICIENCIES:  # a zero stays zero: only the entries the nominal mill has
        f = factor("efficiency", 4)
        changes[name] = [float(v * k) for v, k in zip(getattr(mill, name), f, strict=True)]
        drawn[f"{name}_factor"] = f.round(4).tolist()
    f = factor("time_constant", 4)
    changes["actuator_time_constant_s"] = [
        float(v * k) for v, k in zip(mill.actuator_time_constant_s, f, strict=True)
    ]
    drawn["time_constant_factor"] = f.round(4).tolist()
    lo, hi = family.delay_steps
    changes["measurement_delay_steps"] = int(rng.integers(lo, hi + 1))
    for name, target, vector in (
        ("thermal_crown", "thermal_crown", True),
        ("thermal_time_constant", "thermal_time_constant_s", False),
        ("vibration_period", "vibration_period_s", False),
        ("vibration_sd", "vibration_sd", True),
        ("sensor_noise", "sensor_noise_sd", False),
    ):
        k = float(factor(name))
        value = getattr(mill, target)
        changes[target] = [v * k for v in value] if vector else value * k
        drawn[f"{name}_factor"] = round(k, 4)
    k = float(factor("incoming"))
    for target in ("incoming_coil_sd", "incoming_drift_sd"):
        changes[target] = [v * k for v in getattr(mill, target)]
    drawn["incoming_factor"] = round(k, 4)
    changes["width_range_mm"] = [
        float(rng.uniform(*family.width_low_mm)),
        float(rng.uniform(*family.width_high_mm)),
    ]
    lo, hi = family.dither_frac
    dither = float(log_uniform(rng, [lo, hi]))
    k = float(factor("operator_rate"))
    pi_changes = {"dither_frac": dither, "operator_rate_per_s": controller.operator_rate_per_s * k}
    drawn.update(operator_rate_factor=round(k, 4), dither_frac=round(dither, 6))
    drawn.update(
        delay_steps=changes["measurement_delay_steps"],
        width_range_mm=[round(v, 1) for v in changes["width_range_mm"]],
    )
    drawn["controller"] = family.controller
    new_mill = dataclasses.replace(mill, **changes)
    new_mill.check("data.mill (drawn by data.family)")
    if family.controller == "commissioned":
        pi_changes.update(_commissioned(new_mill, controller, family, drawn))
    new_pi = dataclasses.replace(controller, **pi_changes)
    new_pi.check("data.controller (drawn by data.family)")
    return new_mill, new_pi, drawn


def _commissioned(
    mill: MillParams, controller: PIParams, family: FamilyParams, drawn: dict[str, Any]
) -> dict[str, Any]:
    """The PI's changes for ``controller=commissioned`` on the drawn ``mill`` (its true
    values), from a stream of its own: the mill's draws, which come first, do not move."""
    rng = np.random.default_rng([family.seed, 0x636F6D6D])  # "comm": the commissioning's

    def factor(name: str, size: int | None = None):
        return log_uniform(rng, getattr(family, name), size)

    changes: dict[str, Any] = {}
    for name in EFFICIENCIES:  # the whole true matrix, couplings too (the loops use theirs)
        f = factor("commissioned_efficiency", 4)
        changes[f"nominal_{name}"] = [
            float(v * k) for v, k in zip(getattr(mill, name), f, strict=True)
        ]
        drawn[f"commissioned_{name}_factor"] = f.round(4).tolist()
    f = factor("commissioned_time_constant", 4)
    changes["nominal_time_constant_s"] = [
        float(v * k) for v, k in zip(mill.actuator_time_constant_s, f, strict=True)
    ]
    drawn["commissioned_time_constant_factor"] = f.round(4).tolist()
    changes["nominal_delay_steps"] = mill.measurement_delay_steps  # a bump test shows it
    k = float(factor("commissioned_deadband"))
    changes["deadband"] = [d * k for d in controller.deadband]
    drawn["commissioned_deadband_factor"] = round(k, 4)
    k = float(factor("commissioned_closed_loop"))
    changes["closed_loop_time_s"] = [v * k for v in controller.closed_loop_time_s]
    drawn["commissioned_closed_loop_factor"] = round(k, 4)
    return changes
