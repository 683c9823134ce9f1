"""A stand described as data: what it measures, what the flatness controller moves, what it
must leave to other loops.

A :class:`Stand` is the one home of what a stand *has*, in the roles APC engineers use:

* **controlled** (``zones``): the flatness the shapemeter reports, one entry per zone: its
  position across the width (normalised, ``x = -1`` drive side, ``+1`` operator side), its
  unit and its plausible range. The zones of a measuring roll sit at fixed places on the
  roll instead (``position_mm`` from the mill's centre line, ``span_mm`` wide): a strip
  narrower than the roll leaves the outer zones uncovered, coil by coil, from its width
  (the log's :data:`STRIP_WIDTH` column, :meth:`Stand.coverage`); an uncovered zone has no
  reading and is masked, never read as flatness. Such a stand gives the strip's
  ``nominal_width_mm``, at which its zones' normalised positions (their groups, the order
  of the report's maps) are stated;
* **manipulated** (``actuators``): the actuators the flatness controller owns: unit,
  bounds (the range a policy may command), rate limit (per second) and the reference
  operating point (the centre of the presets and of the simulator's linearisation); a local
  actuator (a spray zone of the work rolls' cooling) also its position across the width. A
  **trim** of an actuator another loop owns (``trims: rolling_force_kN``) is the deviation
  the flatness controller may add to that loop's own setpoint: its bounds are the declared
  trim (``low <= 0 <= high``), and the other loop's own setpoint stays a measured
  disturbance;
* **measured disturbances** (``disturbances``): signals that are logged and fed forward,
  never moved (the rolling force under gauge control, strip width, speed, tension): every
  observation holds them after the flatness controller's own signals, the learned model takes
  them as known inputs, and no controller writes them. One that is an actuator of another
  loop (the force under AGC) gives, for the simulated twin, its rate limit and operating
  point too;
* the **target** curve: the flatness wanted at each zone.

Every stage reads its signals from a stand: the log's columns, the MDPs' observation and
action, the simulator's sensors and actuators, the controllers' sizes, the export's names.
The dataset's ``meta.json`` records its stand (:meth:`Stand.to_dict`), so every stage
downstream of a dataset reads the stand back from there (:meth:`Stand.from_meta`).

The shipped descriptions are the YAML files of ``flatness/conf/stand/`` (the Hydra group
``stand``); :func:`shipped` reads one without Hydra, and :func:`paper` is the paper's stand
(Deng et al. 2023, Table 1), the default. A mill with other ranges overrides them per
description (``stand.actuators.rolling_force_kN.low=7000``), or by name with the root key
``bounds`` (``bounds.rolling_force_kN=[7000,7600]``, :meth:`Stand.with_bounds`).

Example:
    >>> from flatness.stand import paper
    >>> stand = paper()
    >>> stand.action_names
    ('rolling_force_kN', 'wr_bending_kN', 'ir_bending_kN', 'roll_tilt_mm')
    >>> stand.with_bounds({"rolling_force_kN": [7000, 7600]}).bounds["rolling_force_kN"]
    (7000.0, 7600.0)
"""

from __future__ import annotations

import functools
import importlib.resources
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
import torch
import yaml

from flatness.schema import ACTUAL_SUFFIX, ID_COLUMNS, ConfigError, Signal

STRIP_WIDTH = "width_mm"  # the log's column of the strip's width [mm], per sample
STRESS_UNITS = ("N/mm2", "MPa")  # a zone reporting tension stress (its modulus_GPa with it)
STAND_PACKAGE = "flatness.conf"  # the shipped descriptions: flatness/conf/stand/<name>.yaml
# the zone groups across the width, centre to edge: a zone is in the first group whose
# bound its |position| lies below (the edges: the rest)
ZONE_GROUPS = (("centre", 0.25), ("quarters", 0.75), ("edges", math.inf))


@dataclass(frozen=True)
class Zone(Signal):
    """A controlled signal: flatness at one zone of the shapemeter, in I-units. A shapemeter
    that reports tension stress (``unit`` one of :data:`STRESS_UNITS`, the deviation of the
    zone's tension from the strip's mean) gives the strip's Young's modulus ``modulus_GPa``:
    the log's values are converted to I on reading (:attr:`to_i`), the exported controller
    converts its input alike, and everything between, the zone's ``low``/``high`` and the
    target among it, is in I."""

    position: float = 0.0  # [-] normalised width, -1 drive side, +1 operator side
    modulus_GPa: float | None = None  # [GPa] the strip's, where the zone reports stress
    position_mm: float | None = None  # [mm] a measuring roll's zone: its centre on the roll
    span_mm: float | None = None  # [mm] and its width there

    @property
    def reach_mm(self) -> float:
        """How far from the centre line the zone reaches (a measuring roll's zone; the
        strip covers it where its half width is at least this): ``|position_mm| +
        span_mm / 2``; 0 for a zone at a normalised position (always covered)."""
        if self.position_mm is None or self.span_mm is None:
            return 0.0
        return abs(self.position_mm) + self.span_mm / 2

    @property
    def to_i(self) -> float:
        """The factor from the shapemeter's unit to I: 1 for I; for tension stress
        ``-100 / E[GPa]`` (a fibre 1 I = 1e-5 longer than the mean carries ``E 1e-5`` less
        tension: at 210 GPa, 2.1 N/mm2 less)."""
        return 1.0 if self.modulus_GPa is None else -100.0 / self.modulus_GPa


@dataclass(frozen=True)
class Actuator(Signal):
    """A manipulated signal: an actuator the flatness controller moves. A local actuator (a
    spray zone of the roll cooling) gives its ``position`` across the width too."""

    rate_limit: float = math.inf  # [unit per second] the fastest the actuator follows
    reference: float = 0.0  # [unit] the operating point: presets' centre, linearisation
    position: float | None = None  # [-] a local actuator's centre across the width
    trims: str | None = None  # the measured disturbance (another loop's setpoint) it trims


@dataclass(frozen=True)
class Disturbance(Signal):
    """A measured disturbance: logged and fed forward, never moved by the flatness
    controller. Where it is an actuator another loop moves (the rolling force under gauge
    control), its ``rate_limit`` and operating point ``reference`` describe it as an
    actuator's do (the simulated twin needs them)."""

    rate_limit: float = math.inf  # [unit per second] the fastest the other loop moves it
    reference: float | None = None  # [unit] its operating point, where it is an actuator


_FIELDS = {
    "zones": (
        "position",
        "unit",
        "low",
        "high",
        "description",
        "label",
        "modulus_GPa",
        "position_mm",
        "span_mm",
    ),
    "actuators": (
        "unit",
        "low",
        "high",
        "rate_limit",
        "reference",
        "description",
        "label",
        "position",
        "trims",
    ),
    "disturbances": ("unit", "low", "high", "rate_limit", "reference", "description", "label"),
}
_REQUIRED = {
    "zones": ("unit", "low", "high"),
    "actuators": ("unit", "low", "high", "rate_limit", "reference"),
    "disturbances": ("unit", "low", "high"),
}


def _number(value: Any, where: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise ConfigError(f"{where} must be a finite number, got {value!r}")
    return float(value)


def _signal(kind: str, name: str, entry: Any, key: str) -> Signal:
    where = f"{key}.{kind}.{name}"
    if not isinstance(entry, Mapping):
        raise ConfigError(f"{where} must be a mapping of {', '.join(_FIELDS[kind])}")
    unknown = sorted(set(entry) - set(_FIELDS[kind]))
    if unknown:
        raise ConfigError(f"{where}: unknown key {unknown[0]!r}; known: {', '.join(_FIELDS[kind])}")
    missing = [f for f in _REQUIRED[kind] if entry.get(f) is None]
    if missing:
        raise ConfigError(f"{where}.{missing[0]} is required")
    values = {
        f: (
            str(v) if f in ("unit", "description", "label", "trims") else _number(v, f"{where}.{f}")
        )
        for f, v in entry.items()
        if v is not None
    }
    if not values["low"] < values["high"]:
        raise ConfigError(
            f"{where}: low must be below high, got [{values['low']}, {values['high']}]"
        )
    if "position" in values and not -1.0 <= values["position"] <= 1.0:
        raise ConfigError(
            f"{where}.position must lie in [-1, 1] (normalised width: -1 drive side, "
            f"+1 operator side), got {values['position']}"
        )
    if "rate_limit" in values and not values["rate_limit"] > 0:
        raise ConfigError(f"{where}.rate_limit must be > 0, got {values['rate_limit']}")
    if kind == "zones":
        _check_zone_unit(values, where)
        _check_zone_place(values, where)
    cls = {"zones": Zone, "actuators": Actuator, "disturbances": Disturbance}[kind]
    values.setdefault("description", name)
    return cls(name=name, **values)


def _check_zone_unit(values: dict[str, Any], where: str) -> None:
    """A zone reports I, or tension stress with the strip's modulus to convert it by."""
    unit, modulus = values["unit"], values.get("modulus_GPa")
    if unit == "I":
        if modulus is not None:
            raise ConfigError(
                f"{where}.modulus_GPa: a zone in I needs no modulus; give it with a tension "
                f"stress unit ({', '.join(STRESS_UNITS)}) only"
            )
    elif unit in STRESS_UNITS:
        if modulus is None or not modulus > 0:
            raise ConfigError(
                f"{where}.modulus_GPa is required (> 0) for a zone in tension stress ({unit}): "
                "the strip's Young's modulus, e.g. 210 for steel, converts it to I"
            )
        values["unit"] = "N/mm2"  # MPa is N/mm2: one name in the record
    else:
        raise ConfigError(
            f"{where}.unit: a zone reports I or tension stress ({', '.join(STRESS_UNITS)}), "
            f"got {unit!r}"
        )


def _check_zone_place(values: dict[str, Any], where: str) -> None:
    """A zone sits at a normalised ``position``, or on a measuring roll at ``position_mm``
    with its ``span_mm``: one of the two."""
    if "position_mm" not in values and "span_mm" not in values:
        if "position" not in values:
            raise ConfigError(
                f"{where}.position is required (normalised, -1 drive side, +1 operator "
                "side), or position_mm and span_mm for a measuring roll's zone"
            )
        return
    if "position" in values:
        raise ConfigError(
            f"{where}: give position (normalised) or position_mm and span_mm (a measuring "
            "roll's zone, mm from the centre line), not both"
        )
    for f in ("position_mm", "span_mm"):
        if f not in values:
            raise ConfigError(f"{where}.{f} is required with a measuring roll's zone")
    if not values["span_mm"] > 0:
        raise ConfigError(f"{where}.span_mm must be > 0 (its width), got {values['span_mm']}")


def _measuring_roll(zones: tuple[Any, ...], nominal: Any, key: str) -> tuple[Any, ...]:
    """The zones with their normalised positions on a strip of the ``nominal`` width, where
    they sit on a measuring roll (all of them, or none)."""
    in_mm = [z for z in zones if z.position_mm is not None]
    if not in_mm:
        if nominal is not None:
            raise ConfigError(
                f"{key}.nominal_width_mm: only a stand whose zones are on a measuring roll "
                "(position_mm, span_mm) has one; drop it"
            )
        return zones
    if len(in_mm) < len(zones):
        other = next(z for z in zones if z.position_mm is None)
        raise ConfigError(
            f"{key}.zones.{other.name}: give every zone in mm (position_mm, span_mm) or "
            "every zone normalised (position), not some of each"
        )
    if nominal is None:
        raise ConfigError(
            f"{key}.nominal_width_mm is required where the zones are on a measuring roll: "
            "the strip width [mm] at which its zones' places across the strip are stated"
        )
    half = _number(nominal, f"{key}.nominal_width_mm") / 2
    if not half > 0:
        raise ConfigError(f"{key}.nominal_width_mm must be > 0, got {nominal}")
    return tuple(replace(z, position=z.position_mm / half) for z in zones)


def _check_trims(actuators: tuple[Any, ...], disturbances: tuple[Any, ...], key: str) -> None:
    """A trim names one of the stand's measured disturbances, at most one trim each, and
    bounds a deviation: ``low <= 0 <= high``, its reference inside, no position."""
    trimmed: dict[str, str] = {}
    names = [d.name for d in disturbances]
    for a in actuators:
        if a.trims is None:
            continue
        where = f"{key}.actuators.{a.name}.trims"
        if a.trims not in names:
            raise ConfigError(
                f"{where}: {a.trims!r} is not a measured disturbance of the stand (a trim "
                f"adds to another loop's setpoint, logged as a disturbance); its "
                f"disturbances: {', '.join(names) or 'none'}"
            )
        if a.trims in trimmed:
            raise ConfigError(f"{where}: {a.trims} is trimmed by {trimmed[a.trims]} already")
        trimmed[a.trims] = a.name
        if a.position is not None:
            raise ConfigError(f"{where}: a trim has no position across the width")
        if not a.low <= 0.0 <= a.high or not a.low <= a.reference <= a.high:
            raise ConfigError(
                f"{key}.actuators.{a.name}: a trim is a deviation from {a.trims}'s own "
                f"setpoint: its low <= 0 <= high and its reference inside them, got "
                f"[{a.low}, {a.high}] and reference {a.reference}"
            )


@dataclass(frozen=True)
class Stand:
    """A stand's signals in their roles; see the module doc. Build with :meth:`from_dict`."""

    name: str
    zones: tuple[Zone, ...]
    actuators: tuple[Actuator, ...]
    disturbances: tuple[Disturbance, ...]
    target: tuple[float, ...]
    nominal_width_mm: float | None = None  # [mm] where the zones are on a measuring roll

    @classmethod
    def from_dict(cls, values: Mapping[str, Any], key: str = "stand") -> Stand:
        """A description from its config mapping (``stand.*``); a bad value raises
        :class:`ConfigError` naming its key."""
        if not isinstance(values, Mapping):
            raise ConfigError(f"{key} must be a mapping (a stand description), got {values!r}")
        known = ("name", "zones", "actuators", "disturbances", "target", "nominal_width_mm")
        unknown = sorted(set(values) - set(known))
        if unknown:
            raise ConfigError(f"{key}: unknown key {unknown[0]!r}; known: {', '.join(known)}")
        groups: dict[str, tuple[Any, ...]] = {}
        for kind in ("zones", "actuators", "disturbances"):
            entries = values.get(kind) or {}
            if not isinstance(entries, Mapping):
                raise ConfigError(f"{key}.{kind} must map signal names to their descriptions")
            groups[kind] = tuple(_signal(kind, str(n), e, key) for n, e in entries.items())
        for kind in ("zones", "actuators"):
            if not groups[kind]:
                raise ConfigError(f"{key}.{kind}: a stand needs at least one")
        names = [s.name for g in groups.values() for s in g]
        twice = sorted({n for n in names if names.count(n) > 1})
        if twice:
            raise ConfigError(f"{key}: signal {twice[0]!r} is named in two roles")
        clash = [n for n in names if n in ID_COLUMNS or n.endswith(ACTUAL_SUFFIX)]
        if clash:
            raise ConfigError(
                f"{key}: {clash[0]!r} cannot name a signal (the log's {ID_COLUMNS} and the "
                f"'{ACTUAL_SUFFIX}' suffix of actual positions are taken)"
            )
        nominal = values.get("nominal_width_mm")
        zones = _measuring_roll(groups["zones"], nominal, key)
        target = values.get("target")
        target = [0.0] * len(zones) if target is None else target
        if not isinstance(target, Sequence) or len(target) != len(zones):
            raise ConfigError(
                f"{key}.target must hold one value per zone ({len(zones)}), got {target!r}"
            )
        _check_trims(groups["actuators"], groups["disturbances"], key)
        stand = cls(
            name=str(values.get("name") or "unnamed"),
            zones=zones,
            actuators=groups["actuators"],
            disturbances=groups["disturbances"],
            target=tuple(_number(v, f"{key}.target") for v in target),
            nominal_width_mm=None if nominal is None else float(nominal),
        )
        stand.check_target(stand.target, f"{key}.target")
        return stand

    # --- names and sizes
    @property
    def flatness_names(self) -> tuple[str, ...]:
        return tuple(z.name for z in self.zones)

    @property
    def action_names(self) -> tuple[str, ...]:
        return tuple(a.name for a in self.actuators)

    @property
    def disturbance_names(self) -> tuple[str, ...]:
        return tuple(d.name for d in self.disturbances)

    @property
    def actual_names(self) -> tuple[str, ...]:
        """The optional columns of the actuators' actual positions beside the setpoints."""
        return tuple(n + ACTUAL_SUFFIX for n in self.action_names)

    @property
    def log_columns(self) -> tuple[str, ...]:
        """The columns a log of this stand has (other columns may follow)."""
        return ID_COLUMNS + self.flatness_names + self.action_names + self.disturbance_names

    @property
    def n_flatness(self) -> int:
        return len(self.zones)

    @property
    def n_actions(self) -> int:
        return len(self.actuators)

    @property
    def n_disturbances(self) -> int:
        return len(self.disturbances)

    @property
    def signals(self) -> dict[str, Signal]:
        """Every signal by name, zones first, then actuators, then disturbances."""
        return {s.name: s for s in self.zones + self.actuators + self.disturbances}

    # --- values
    @property
    def bounds(self) -> dict[str, tuple[float, float]]:
        """``{name: (low, high)}`` of every signal."""
        return {n: (s.low, s.high) for n, s in self.signals.items()}

    def action_bounds(
        self, dtype: torch.dtype = torch.float32
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Low and high actuator bounds as tensors of shape ``[n_actions]``."""
        low = torch.tensor([a.low for a in self.actuators], dtype=dtype)
        high = torch.tensor([a.high for a in self.actuators], dtype=dtype)
        return low, high

    @property
    def positions(self) -> tuple[float, ...]:
        return tuple(z.position for z in self.zones)

    def zone_groups(self) -> dict[str, tuple[int, ...]]:
        """The stand's zones per group across the width (:data:`ZONE_GROUPS`), only the
        groups it has zones in: the paper's stand has quarters (±0.6) and edges (±0.9)."""
        out: dict[str, list[int]] = {}
        for i, zone in enumerate(self.zones):
            name = next(n for n, bound in ZONE_GROUPS if abs(zone.position) < bound)
            out.setdefault(name, []).append(i)
        return {n: tuple(out[n]) for n, _ in ZONE_GROUPS if n in out}

    @property
    def partial(self) -> bool:
        """Whether a strip may leave some of the zones uncovered (a measuring roll's)."""
        return self.nominal_width_mm is not None

    def coverage(self, width_mm: Any) -> Any:
        """Which zones a strip of ``width_mm`` (``[...]``, numpy or torch) covers,
        ``[..., zones]`` bool: a measuring roll's zone whose whole span lies on the strip
        (:attr:`Zone.reach_mm` at most half the width); every zone at a normalised position.
        A width that is not finite covers none."""
        reach = [z.reach_mm for z in self.zones]
        if isinstance(width_mm, torch.Tensor):
            half = width_mm.unsqueeze(-1) / 2
            return half >= torch.tensor(reach, dtype=half.dtype)
        half = np.asarray(width_mm, dtype=np.float64)[..., None] / 2
        return half >= np.asarray(reach)

    @property
    def rate_limits(self) -> tuple[float, ...]:
        return tuple(a.rate_limit for a in self.actuators)

    @property
    def reference(self) -> tuple[float, ...]:
        return tuple(a.reference for a in self.actuators)

    def check_target(self, target: Sequence[float], key: str) -> tuple[float, ...]:
        """``target`` as floats, one finite value per zone inside its range, or a
        :class:`ConfigError` naming ``key``."""
        values = tuple(float(v) for v in target)
        if len(values) != self.n_flatness or not all(math.isfinite(v) for v in values):
            raise ConfigError(
                f"{key} must be {self.n_flatness} finite values [I], one per zone of stand "
                f"{self.name!r} ({', '.join(self.flatness_names)}), got {list(target)!r}"
            )
        for zone, v in zip(self.zones, values, strict=True):
            if not zone.low <= v <= zone.high:
                raise ConfigError(
                    f"{key}: {v} I for {zone.name} is outside its plausible range "
                    f"[{zone.low}, {zone.high}] (stand.zones.{zone.name}, or "
                    f"bounds.{zone.name}); give the flatness target at the zones in I"
                )
        return values

    def with_bounds(self, overrides: Mapping[str, object] | None, key: str = "bounds") -> Stand:
        """This stand with ``{signal: [low, high]}`` ranges replaced (``None`` keeps one).

        Raises:
            ConfigError: unknown signal, not a pair of numbers, or ``low >= high``.
        """
        signals = self.signals
        new = dict(signals)
        for name, value in dict(overrides or {}).items():
            if value is None:
                continue
            if name not in signals:
                raise ConfigError(
                    f"{key}.{name}: unknown signal of stand {self.name!r}; its signals are "
                    f"{', '.join(signals)}"
                )
            try:
                low, high = (float(v) for v in value)  # type: ignore[union-attr]
            except (TypeError, ValueError):
                raise ConfigError(
                    f"{key}.{name} must be a pair [low, high] of numbers, got {value!r}"
                ) from None
            if not low < high:
                raise ConfigError(
                    f"{key}.{name}: low must be below high, got [{low}, {high}]; the stand "
                    f"has [{signals[name].low}, {signals[name].high}]"
                )
            new[name] = replace(signals[name], low=low, high=high)
        stand = replace(
            self,
            zones=tuple(new[z.name] for z in self.zones),  # type: ignore[misc]
            actuators=tuple(new[a.name] for a in self.actuators),  # type: ignore[misc]
            disturbances=tuple(new[d.name] for d in self.disturbances),  # type: ignore[misc]
        )
        _check_trims(stand.actuators, stand.disturbances, key)  # a trim's new range too
        return stand

    # --- the dataset's record
    def to_dict(self) -> dict[str, Any]:
        """The description as plain data, as :meth:`from_dict` reads it (``meta.json``)."""

        def entry(s: Signal, kind: str) -> dict[str, Any]:
            values = {f: getattr(s, f) for f in _FIELDS[kind]}
            if kind == "disturbances":  # what it does not describe stays unsaid (JSON)
                values = {f: v for f, v in values.items() if v is not None and v != math.inf}
            elif kind in ("actuators", "zones"):  # what it is not (local, a trim, stress): unsaid
                values = {f: v for f, v in values.items() if v is not None}
            if kind == "zones" and s.position_mm is not None:  # derived from the mm
                values.pop("position")
            return values

        return {
            "name": self.name,
            "zones": {z.name: entry(z, "zones") for z in self.zones},
            "actuators": {a.name: entry(a, "actuators") for a in self.actuators},
            "disturbances": {d.name: entry(d, "disturbances") for d in self.disturbances},
            "target": list(self.target),
            **({"nominal_width_mm": self.nominal_width_mm} if self.partial else {}),
        }

    @classmethod
    def from_meta(cls, meta: Mapping[str, Any]) -> Stand:
        """The stand a dataset was built for, from its ``meta.json``."""
        return cls.from_dict(meta["stand"], key="meta.json stand")


def shipped_names() -> tuple[str, ...]:
    """The descriptions shipped with the package (``stand=<name>``)."""
    folder = importlib.resources.files(STAND_PACKAGE) / "stand"
    return tuple(sorted(p.name[:-5] for p in folder.iterdir() if p.name.endswith(".yaml")))


@functools.cache
def shipped(name: str) -> Stand:
    """A shipped description, ``flatness/conf/stand/<name>.yaml``, read without Hydra."""
    if name not in shipped_names():
        raise ConfigError(
            f"stand={name}: no such description; shipped: {', '.join(shipped_names())}"
        )
    text = (importlib.resources.files(STAND_PACKAGE) / "stand" / f"{name}.yaml").read_text()
    return Stand.from_dict(yaml.safe_load(text), key=f"stand={name}")


def paper() -> Stand:
    """The paper's stand (Deng et al. 2023, Table 1): four reference points, four actuators
    all moved by the flatness controller; the default of every stage."""
    return shipped("paper")
