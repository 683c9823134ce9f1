"""What the simulated stand is made of, and which stands it can be the twin of.

The simulator (:mod:`flatness.plant.mill`) has four actuators (:data:`ACTUATOR_NAMES`, the
columns of its efficiency matrix) and shape components (:data:`COMPONENT_NAMES`, the
Legendre polynomials of :func:`legendre_basis`; more beyond the quartic where a stand has more
zones, :func:`shape_order`). A stand's description (:class:`flatness.stand.Stand`) names
some of those actuators, in any order, and may leave the rolling force to gauge control
(:data:`GAUGE_OWNED`); :func:`check_twin` says whether the simulator can be its twin, and
:func:`twin_actuators` / :func:`twin_index` map the stand's signals onto the simulator's; a
stand's trim of the force (:func:`trim_columns`) adds to what gauge control sets.
"""

from __future__ import annotations

import math
from typing import Any

import torch

from flatness.schema import ConfigError
from flatness.stand import Stand

COMPONENT_NAMES = ("tilt", "quadratic", "cubic", "quartic")

# The documented direction of each actuator at the sensors, checked by the tests:
# ``edge - quarter`` is the mean of sensors 1 and 4 minus the mean of sensors 2 and 3,
# ``operator - drive`` is sensor 4 minus sensor 1. +1: raising the actuator raises it.
INFLUENCE_SIGNS: dict[str, dict[str, int]] = {
    "rolling_force_kN": {"edge - quarter": +1},  # roll-stack deflection: edges longer
    "wr_bending_kN": {"edge - quarter": -1},  # bending crowns the rolls: centre longer
    "ir_bending_kN": {"edge - quarter": -1},  # quarters and centre longer
    "roll_tilt_mm": {"operator - drive": +1},  # drive side opened: operator side longer
}


# The simulator's actuators: the columns of its efficiency matrix, in this order.
ACTUATOR_NAMES = tuple(INFLUENCE_SIGNS)


GAUGE_OWNED = ("rolling_force_kN",)  # the twin's actuators another loop can own: AGC


def check_twin(stand: Stand, key: str = "stand") -> Stand:
    """``stand`` if the simulator can be its twin, else a :class:`ConfigError` naming the key.

    The simulator has the four actuators of :data:`ACTUATOR_NAMES` and the four shape
    components they reach (more where the stand has more zones, :func:`shape_order`). A
    stand's actuators are some of them, in any order; one it lacks (a 4-high stand's
    intermediate-roll bending) is held at its operating point. An actuator with a
    ``position`` across the width is a spray zone of the work rolls' cooling (a local
    influence through the roll's thermal lag, :mod:`flatness.plant.mill`). The rolling force is the
    flatness controller's or, as a measured disturbance, gauge control's (:data:`GAUGE_OWNED`:
    the twin runs it on its pass schedule). The zones must tell the four components apart.
    """
    known = ", ".join(ACTUATOR_NAMES)
    for a in stand.actuators:
        if actuator_kind(a) == "twin" and a.name not in ACTUATOR_NAMES:
            raise ConfigError(
                f"{key}.actuators.{a.name}: the simulator has no such actuator; it models "
                f"{known} (a stand may have some of them, in any order), spray zones "
                "(an actuator with a position across the width), the trim of the force "
                f"under gauge control (trims: rolling_force_kN) and {', '.join(SHIFTS)}"
            )
        roll = SHIFTS.get(a.name)
        if actuator_kind(a) == "shift" and roll not in stand.action_names:
            raise ConfigError(
                f"{key}.actuators.{a.name}: shifts the roll of {roll}, which the stand does "
                f"not have among its actuators"
            )
    for d in stand.disturbances:
        if d.name not in GAUGE_OWNED:
            raise ConfigError(
                f"{key}.disturbances.{d.name}: the simulator measures no such disturbance; "
                f"its measured disturbances are the actuators another loop owns: "
                f"{', '.join(GAUGE_OWNED)} (under gauge control)"
            )
        if d.reference is None or not math.isfinite(d.rate_limit):
            raise ConfigError(
                f"{key}.disturbances.{d.name}: the simulator runs it as an actuator of gauge "
                "control and needs its reference (operating point) and rate_limit"
            )
    if "rolling_force_kN" not in stand.action_names + stand.disturbance_names:
        raise ConfigError(
            f"{key}: the simulator needs the rolling force, rolling_force_kN, as an actuator "
            "or as a measured disturbance (under gauge control)"
        )
    if stand.n_flatness < 4:
        raise ConfigError(
            f"{key}.zones: the simulator reads at least four zones (its four shape "
            f"components the actuators reach); stand {stand.name!r} has {stand.n_flatness}"
        )
    if stand.partial and spray_zones(stand):
        raise ConfigError(
            f"{key}.actuators.{stand.actuators[spray_zones(stand)[0]].name}: the simulator "
            "has no spray zones beside a measuring roll's zones (position_mm) yet: give the "
            "zones normalised positions, or leave the sprays out"
        )
    # a measuring roll's zones: those whose centres lie on a strip of the nominal width
    positions = [x for x in stand.positions if abs(x) <= 1.0]
    s = legendre_basis(torch.tensor(positions, dtype=torch.float64))
    if len(positions) < 4 or torch.linalg.det(s.T @ s).clamp_min(0).sqrt().item() < 1e-3:
        raise ConfigError(
            f"{key}.zones: the positions {positions} cannot tell the four shape "
            "components apart (move one off the others, or off a zero of the quartic)"
        )
    return stand


def strip_sensors(stand: Stand, width_mm: torch.Tensor, order: int) -> tuple[torch.Tensor, ...]:
    """Per coil of ``width_mm`` ``[B]``, what the shapemeter reads of the shape components,
    ``[B, zones, order]``, and which zones the strip covers, ``[B, zones]`` (bool). A
    measuring roll's zone reads the profile at its centre's place on the strip, ``x =
    position_mm / (width / 2)``; an uncovered zone reads nothing (its row zero: the twin
    reports no value there)."""
    covered = stand.coverage(width_mm)
    mm = torch.tensor([z.position_mm for z in stand.zones], dtype=width_mm.dtype)
    x = (mm / (width_mm.unsqueeze(-1) / 2)).clamp(-1.0, 1.0)
    return legendre_basis(x, order) * covered.unsqueeze(-1), covered


def strip_error(stand: Stand, flatness, target, width_mm: torch.Tensor) -> torch.Tensor:
    """The four shape components' error ``[B, 4]`` a setup model decomposes from a measuring
    roll's zones ``flatness - target`` ``[B, zones]`` on strips of ``width_mm`` ``[B]``: the
    least-squares fit over the zones each strip covers, at their places on it."""
    if width_mm is None:
        raise ValueError(f"a measuring roll's setup model needs the strip's width ({stand.name})")
    s, covered = strip_sensors(stand, width_mm.reshape(-1).float(), 4)
    err = torch.where(covered, flatness.float() - target, 0.0).nan_to_num()
    return (torch.linalg.pinv(s) @ err.unsqueeze(-1)).squeeze(-1)


def twin_actuators(stand: Stand) -> dict[str, list[float]]:
    """Per actuator of the twin (:data:`ACTUATOR_NAMES`), from the stand: ``low``, ``high``,
    ``rate`` (per second) and ``reference``; one the stand lacks is held at zero (its
    bounds both zero)."""
    signals = {s.name: s for s in stand.actuators + stand.disturbances}
    out: dict[str, list[float]] = {"low": [], "high": [], "rate": [], "reference": []}
    for name in ACTUATOR_NAMES:
        s = signals.get(name)
        out["low"].append(s.low if s else 0.0)
        out["high"].append(s.high if s else 0.0)
        out["rate"].append(s.rate_limit if s else math.inf)
        out["reference"].append(s.reference if s else 0.0)  # type: ignore[union-attr]
    return out


# the twin's roll shifting: a shift actuator's name and the roll whose shift it is
SHIFTS = {"ir_shift_mm": "ir_bending_kN"}
# its documented direction at the sensors, as INFLUENCE_SIGNS (tested): shifting the
# intermediate roll's tapered end inward (+) shortens the contact beyond the strip edge, so
# the roll stack deflects less at the edges and they get shorter
SHIFT_SIGNS = {"ir_shift_mm": {"edge - quarter": -1}}
ACTUATOR_KINDS = ("twin", "spray", "trim", "shift")


def actuator_kind(actuator: Any) -> str:
    """What an actuator of a stand is on the twin: one of the twin's own (``twin``,
    :data:`ACTUATOR_NAMES`), a spray zone (``spray``: it has a position across the width), a
    trim of what gauge control owns (``trim``) or a roll shifting (``shift``, :data:`SHIFTS`)."""
    if actuator.position is not None:
        return "spray"
    if actuator.trims is not None:
        return "trim"
    return "shift" if actuator.name in SHIFTS else "twin"


def columns_of(stand: Stand, kind: str) -> tuple[int, ...]:
    """Which of the stand's actuators are of ``kind`` (:data:`ACTUATOR_KINDS`), in order."""
    return tuple(j for j, a in enumerate(stand.actuators) if actuator_kind(a) == kind)


class ActuatorGroup:
    """The stand's actuators of one ``kind`` (:data:`ACTUATOR_KINDS`) that the twin rolls
    beside its own four, on a ``batch`` of coils: their ``columns`` among the stand's, how
    many (``n``), their bounds, reference and rate limit per sample of ``dt`` seconds, their
    positions ``value`` ``[batch, n]`` and how those follow a setpoint (:meth:`move`; through
    the one-sample ``lag`` factors ``[n]`` where given)."""

    def __init__(
        self,
        stand: Stand,
        kind: str,
        dt: float,
        batch: int,
        dtype: torch.dtype,
        lag: torch.Tensor | None = None,
    ) -> None:
        self.columns = columns_of(stand, kind)
        group = [stand.actuators[j] for j in self.columns]
        self.n = len(group)
        t = lambda v: torch.tensor(v, dtype=dtype)  # noqa: E731
        self.low, self.high = t([a.low for a in group]), t([a.high for a in group])
        self.reference = t([a.reference for a in group])
        self._max_rate = t([a.rate_limit for a in group]) * dt
        self._lag = lag
        self.value = self.reference.expand(batch, self.n).clone()

    def reset(self, idx: torch.Tensor) -> None:
        """New coils in the rows ``idx``: the positions at their reference."""
        self.value[idx] = self.reference

    def move(self, setpoint: torch.Tensor) -> torch.Tensor:
        """One sample for ``setpoint`` ``[B, n]``: clamped to the bounds, the move (through
        the lag, where there is one) within the rate limit, the result inside the bounds;
        returns the new ``value``."""
        sp = torch.minimum(torch.maximum(setpoint.to(self.value.dtype), self.low), self.high)
        move = sp - self.value if self._lag is None else self._lag * (sp - self.value)
        move = torch.maximum(torch.minimum(move, self._max_rate), -self._max_rate)
        self.value = torch.minimum(torch.maximum(self.value + move, self.low), self.high)
        return self.value


def spray_zones(stand: Stand) -> tuple[int, ...]:
    """Which of the stand's actuators are spray zones (those with a position), in order."""
    return columns_of(stand, "spray")


def bending_columns(stand: Stand) -> tuple[int, ...]:
    """Which of the stand's actuators are the simulator's own (:data:`ACTUATOR_NAMES`)."""
    return columns_of(stand, "twin")


def trim_columns(stand: Stand) -> tuple[tuple[int, ...], tuple[int, ...]]:
    """The stand's trims: which of its actuators they are, and which of its disturbances
    (the other loop's own setpoint, under gauge control) each trims."""
    cols = columns_of(stand, "trim")
    names = stand.disturbance_names
    return cols, tuple(names.index(stand.actuators[j].trims) for j in cols)  # type: ignore[arg-type]


def spray_footprint(positions, centres, width: float) -> torch.Tensor:
    """``[zones, sprays]``: a spray zone's unit influence at the zones ``positions``: a
    Gaussian of std ``width`` around its centre, less its mean across the strip (flatness is
    the elongation about the strip's mean, so a local cooling shortens its fibres against
    the others)."""
    x = torch.as_tensor(positions, dtype=torch.float32).unsqueeze(-1)
    c = torch.as_tensor(centres, dtype=torch.float32)
    grid = torch.linspace(-1.0, 1.0, 201).unsqueeze(-1)
    bump = torch.exp(-0.5 * ((x - c) / width) ** 2)
    return bump - torch.exp(-0.5 * ((grid - c) / width) ** 2).mean(0)


def twin_columns(stand: Stand) -> tuple[list[int], torch.Tensor, torch.Tensor]:
    """How the stand's signals sit on the twin's actuators: the stand's columns of the
    twin's own actuators (:func:`bending_columns`), where those sit among the twin's four,
    and where the ones gauge control moves (its disturbances) sit."""
    bending = list(bending_columns(stand))
    own = twin_index(tuple(stand.action_names[j] for j in bending))
    return bending, own, twin_index(stand.disturbance_names)


def in_stand_order(
    own: torch.Tensor,
    stand: Stand,
    sprays: torch.Tensor | None = None,
    trims: torch.Tensor | None = None,
    shifts: torch.Tensor | None = None,
) -> torch.Tensor:
    """``[B, actuators]`` in the stand's order from the values of its columns of the twin's
    own actuators ``own`` (``[B, len(bending_columns)]``) and of its spray zones, trims and
    shiftings (each ``[B, columns of that kind]``, needed where it has any)."""
    parts = {"spray": sprays, "trim": trims, "shift": shifts}
    cols = {kind: list(columns_of(stand, kind)) for kind in parts}
    if not any(cols.values()):
        return own
    out = torch.empty(len(own), stand.n_actions, dtype=own.dtype)
    out[:, list(bending_columns(stand))] = own
    for kind, values in parts.items():
        if cols[kind]:
            if values is None:
                raise ValueError(f"stand {stand.name!r} has {kind} columns {cols[kind]}: give them")
            out[:, cols[kind]] = values.to(own.dtype)
    return out


def twin_index(names: tuple[str, ...]) -> torch.Tensor:
    """Where the stand's signals ``names`` sit among the twin's actuators."""
    return torch.tensor([ACTUATOR_NAMES.index(n) for n in names], dtype=torch.long)


MAX_ORDER = 8  # the highest shape component the simulator has (P8, with 8 zones or more)


def shape_order(stand: Stand) -> int:
    """How many shape components the twin of ``stand`` has: the four the actuators reach,
    and beyond the quartic one more per zone beyond four, up to ``P8`` (a profile detail
    finer than the zones is not seen)."""
    return min(max(stand.n_flatness, 4), MAX_ORDER)


def legendre_basis(x: torch.Tensor, order: int = 4) -> torch.Tensor:
    """Shape components ``P1..P<order>`` at positions ``x``: shape ``[*x.shape, order]``
    (beyond ``P4`` by Bonnet's recursion)."""
    x2 = x * x
    cols = [x, 0.5 * (3 * x2 - 1), 0.5 * (5 * x2 - 3) * x, (35 * x2 * x2 - 30 * x2 + 3) / 8]
    for n in range(4, order):  # P_{n+1} from P_n and P_{n-1}
        cols.append(((2 * n + 1) * x * cols[n - 1] - n * cols[n - 2]) / (n + 1))
    return torch.stack(cols[:order], dim=-1)


def shape_inverse(positions: tuple[float, ...] | list[float]) -> torch.Tensor:
    """``[4, zones]``: the map from the zones' flatness to the four shape components the
    actuators reach (a setup model's decomposition): the inverse where there are four zones,
    the least-squares fit where there are more."""
    s = legendre_basis(torch.tensor(positions, dtype=torch.float32))
    return torch.linalg.inv(s) if s.shape[0] == 4 else torch.linalg.pinv(s)
