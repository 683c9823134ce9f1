"""A simulated final stand of a cold tandem mill: the flatness physics.

This is the embedded default plant of ``flatness``: a batched torch simulator in which
every batch row is one coil rolled independently. It is deliberately neither linear nor
noise-free, so that a controller has something to learn, and it is the ground truth
against which learned policies and the learned PNN model are checked.

Physics
-------
**Profile.** The flatness (I-units, positive = long fibre) across the normalised strip
width ``x in [-1, 1]`` (``x = -1`` drive side, ``x = +1`` operator side) is a sum of four
shape components with zero mean across the width, the Legendre polynomials

* ``P1 = x``                         linear / tilt (wedge-like, one side long)
* ``P2 = (3x^2 - 1) / 2``            quadratic: ``> 0`` edge wave, ``< 0`` centre buckle
* ``P3 = (5x^3 - 3x) / 2``           cubic / asymmetric
* ``P4 = (35x^4 - 30x^2 + 3) / 8``   quartic: ``< 0`` quarter buckle

with coefficients ``c = (c1, c2, c3, c4)`` in I. The stand's zones (its description,
:class:`flatness.stand.Stand`; the paper's four reference points by default) read the
profile at their positions: ``y = S c`` with ``S[k, j] = P_j(x_k)``. The paper's positions
avoid the zeros of ``P4`` so that all four components are observable.

**Roll bite.** At step ``t`` the profile leaving the roll bite is

    c(t) = c_dist(t) + E(F, w, h) (a(t) - a_ref)

where ``a = (F, S_wr, S_ir, tilt)`` are the *actual* actuator positions, ``a_ref`` the
reference operating point (the stand's ``reference``) and ``E`` the 4x4 efficiency
(influence) matrix, components x actuators, in I per kN or I per mm:

* rolling force ``F`` deflects the roll stack: more force, longer edges
  (``eff_force``, ``+`` on P2, the opposite sign of bending);
* work-roll bending ``S_wr``: mostly quadratic, more bending, longer centre
  (``eff_wr``, ``-`` on P2, a little quartic);
* intermediate-roll bending ``S_ir``: mostly quartic with a quadratic coupling
  (``eff_ir``, ``-`` on P4 and on P2);
* tilting (drive side open ``> 0``): drive side less reduced, so shorter there, the operator
  side longer: ``eff_tilt``, ``+`` on P1 with a cubic coupling.

The efficiencies depend on the operating point, which makes the plant nonlinear
(bilinear in force x bending): the bending columns scale with
``(w / width_ref_mm) ** width_exponent * (1 - bending_force_coeff_per_kN (F - F_ref)) * (1 - h)``,
the force column with ``(w / width_ref_mm) ** width_exponent``, the tilt column with
``w / width_ref_mm``; ``w`` is the coil's width and ``h`` its relative hardness.

**Actuators.** Each actuator follows its setpoint with a first-order lag
(``actuator_time_constant_s``), a rate limit (the stand's ``rate_limit`` per second) and
saturates at the stand's bounds. A stand has some of the four, in any order (its
``actuators``); one it lacks stays at zero (a 4-high stand has no intermediate roll).

**Gauge control.** Where the stand lists the rolling force among its measured
``disturbances``, the flatness controller does not move it: the twin's gauge loop does, on
the pass schedule (a per-coil level ``force_schedule_mean_kN + force_schedule_sd_kN N(0,1)``
plus a slow AR(1) wander, ``force_wander_sd_kN``, ``force_wander_time_s``), drawn from a
generator of its own, so that every controller of a comparison rolls under the same force;
the measured force is the actual one.

**Hard-to-control factors** in ``c_dist`` (all in I, per component unless noted):

* per-coil incoming profile: ``incoming_mean + incoming_coil_sd * N(0, 1)``, plus a slow
  drift along the coil (AR(1), ``incoming_drift_sd``, ``incoming_drift_time_s``);
* hardness ``h ~ N(0, hardness_sd)`` (relative): lowers the bending efficiency and adds
  ``hardness_crown`` * h to the profile;
* thermal crown of the rolls: grows from a random initial fraction towards its steady state
  ``thermal_crown`` (component vector) with time constant ``thermal_time_constant_s``;
* mill vibration: a narrow-band AR(2) process per component, stationary std
  ``vibration_sd``, centre period ``vibration_period_s``, damping ratio
  ``vibration_damping``; plus broadband AR(1) noise ``broadband_sd``,
  ``broadband_time_s``;
* the weld seam at the coil head: a transient ``head_mean + head_sd * N(0, 1)`` that
  decays with ``head_time_constant_s`` (the rare large excursions of Table 1);
* step disturbances (speed changes, upstream stand): at rate ``step_rate_per_s`` a step of
  ``step_sd * N(0, 1)`` is added and held to the end of the coil.

**Measurement.** The shapemeter sits downstream of the roll bite: the sensors see the
profile ``measurement_delay_steps`` samples late, plus white sensor noise of std
``sensor_noise_sd`` (I); a measuring roll's zones where the coil's strip covers them
(:mod:`flatness.plant.shapemeter`).

All random draws come from the plant's own ``torch.Generator`` in an order that does not
depend on the actions, so two controllers run from the same seed see the same coils and
the same disturbance realisations (common random numbers).

Example:
    >>> import torch
    >>> from flatness.plant.mill import MillParams, MillPlant
    >>> plant = MillPlant(MillParams(), batch_size=3, seed=0)
    >>> y = plant.reset()
    >>> y.shape
    torch.Size([3, 4])
    >>> y = plant.step(plant.position.clone())
    >>> plant.step_count.tolist()
    [1, 1, 1]
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch

from flatness.params import Params
from flatness.plant.shapemeter import Shapemeter
from flatness.plant.shifts import Shifts
from flatness.plant.sprays import SprayZones
from flatness.plant.trims import Trims
from flatness.plant.twin import (
    ACTUATOR_NAMES,
    check_twin,
    in_stand_order,
    shape_order,
    twin_actuators,
    twin_columns,
)
from flatness.schema import ConfigError
from flatness.stand import Stand, paper

FINE_SEED_OFFSET = 7919  # the second generator's seed: the plant's seed plus this
GAUGE_SEED_OFFSET = 104729  # the gauge loop's generator's seed: the plant's plus this


def _vec(*values: float) -> list[float]:
    return field(default_factory=lambda: list(values))


@dataclass
class MillParams(Params):
    """Parameters of the simulated stand: unit and meaning beside each, physics in the module doc.

    Vectors of four are per shape component (tilt, quadratic, cubic, quartic) unless the
    name says actuator, in which case they follow :data:`ACTUATOR_NAMES`. What the stand
    *has* (its sensors' positions, its actuators' bounds, rate limits and operating point)
    is its description, :class:`flatness.stand.Stand`; these are its physics.
    """

    # --- timing and sensors
    sample_period_s: float = 0.2  # [s] sample period of plant, shapemeter and controller
    measurement_delay_steps: int = 2  # [samples] roll bite -> shapemeter transport delay
    # --- operating point
    width_range_mm: list[float] = _vec(1000.0, 1400.0)  # [mm] strip widths, uniform per coil
    width_ref_mm: float = 1200.0  # [mm] width at which the efficiencies eff_* hold
    width_exponent: float = 1.5  # [-] efficiency of bending and force ~ (w / w_ref)^this
    hardness_sd: float = 0.08  # [-] std of the relative strip hardness h per coil
    hardness_crown: list[float] = _vec(0.0, 2.0, 0.0, 0.5)  # [I per unit h] profile from h
    # --- efficiencies at the reference point, per component (tilt, quad, cubic, quartic)
    eff_force: list[float] = _vec(0.0, 0.025, 0.0, 0.006)  # [I/kN] roll-stack deflection
    eff_wr: list[float] = _vec(0.0, -0.35, 0.0, 0.05)  # [I/kN] work-roll bending
    eff_ir: list[float] = _vec(0.0, -0.05, 0.0, -0.12)  # [I/kN] intermediate-roll bending
    eff_tilt: list[float] = _vec(60.0, 0.0, 8.0, 0.0)  # [I/mm] roll-gap tilting
    # [I/mm] intermediate-roll shifting (a 6-high stand's, where it has ir_shift_mm): the
    # tapered end inward shortens the edges, a full range of ±100 mm about ±2.5 I at them
    eff_shift: list[float] = _vec(0.0, -0.02, 0.0, -0.015)
    bending_force_coeff_per_kN: float = 8e-4  # [1/kN] relative bending efficiency lost per kN
    # --- actuators, per actuator (force, WR bending, IR bending, tilt)
    actuator_time_constant_s: list[float] = _vec(0.3, 0.4, 0.6, 0.5)  # [s] first-order lag
    initial_actuator_sd_frac: float = 0.1  # [-] std of the positions at a coil start / range
    # --- the pass schedule: where the rolling force goes when the flatness controller does
    # not move it (the factory PI follows it on the paper's stand; gauge control, in the
    # twin, where the force is a measured disturbance)
    force_schedule_mean_kN: float = 7250.0  # [kN] mean pass-schedule rolling force
    force_schedule_sd_kN: float = 55.0  # [kN] coil-to-coil std of the scheduled force
    force_wander_sd_kN: float = 15.0  # [kN] std of the slow force wander (thickness control)
    force_wander_time_s: float = 20.0  # [s] correlation time of the force wander
    # --- disturbances, per component, in I
    incoming_mean: list[float] = _vec(0.0, -0.2, -0.4, -2.7)  # [I] mean incoming profile
    incoming_coil_sd: list[float] = _vec(1.3, 1.2, 0.4, 1.8)  # [I] coil-to-coil std
    incoming_drift_sd: list[float] = _vec(0.3, 0.6, 0.2, 0.5)  # [I] std of the drift
    incoming_drift_time_s: float = 30.0  # [s] correlation time of the drift along a coil
    thermal_crown: list[float] = _vec(-2.0, -3.0, 0.0, -1.0)  # [I] steady thermal crown
    thermal_time_constant_s: float = 120.0  # [s] thermal crown time constant
    vibration_sd: list[float] = _vec(0.2, 0.4, 0.1, 0.3)  # [I] narrow-band vibration std
    vibration_period_s: float = 1.6  # [s] centre period of the vibration
    vibration_damping: float = 0.08  # [-] damping ratio (bandwidth) of the vibration
    broadband_sd: list[float] = _vec(0.15, 0.2, 0.08, 0.15)  # [I] broadband noise std
    broadband_time_s: float = 0.6  # [s] correlation time of the broadband noise
    head_mean: list[float] = _vec(-8.0, 0.0, -1.5, 1.0)  # [I] weld-seam transient, mean
    head_sd: list[float] = _vec(4.0, 2.0, 1.0, 1.0)  # [I] weld-seam transient, std per coil
    head_time_constant_s: float = 3.0  # [s] decay of the weld-seam transient
    step_rate_per_s: float = 0.0125  # [1/s] rate of step disturbances (speed changes)
    step_sd: list[float] = _vec(0.4, 1.0, 0.3, 0.8)  # [I] std of one step
    sensor_noise_sd: float = 0.2  # [I] white noise of each sensor
    # --- the components beyond the quartic (P5..P8), only where the stand has more than four
    # zones (shape_order): profile details no actuator of the simulator reaches
    higher_order_sd: float = 0.4  # [I] coil-to-coil std of each one
    higher_order_drift_sd: float = 0.15  # [I] std of its drift along a coil (AR(1))
    # --- the spray zones of the work rolls' cooling, where the stand has them (its actuators
    # with a position across the width; flatness.plant.sprays)
    spray_efficiency: float = -0.05  # [I per unit of flow] more coolant: shorter fibres there
    spray_width: float = 0.12  # [-] std of a zone's footprint across the normalised width
    spray_time_constant_s: float = 3.0  # [s] the roll surface's thermal response

    def width_factor(self, width_mm: torch.Tensor) -> torch.Tensor:
        """How the force's, the bendings' and a shifting's efficiency scale with the strip's
        width: ``(width / width_ref_mm) ** width_exponent``."""
        return (width_mm / self.width_ref_mm) ** self.width_exponent

    def schedule_level(self, e: torch.Tensor) -> torch.Tensor:
        """A coil's pass-schedule force level [kN] for unit draws ``e``."""
        return self.force_schedule_mean_kN + self.force_schedule_sd_kN * e

    def wander_step(self, wander: torch.Tensor, e: torch.Tensor, dt: float) -> torch.Tensor:
        """The force's wander [kN] one sample of ``dt`` later for unit draws ``e``: AR(1) of
        std ``force_wander_sd_kN`` and correlation time ``force_wander_time_s``."""
        phi = math.exp(-dt / self.force_wander_time_s)
        return phi * wander + math.sqrt(1 - phi**2) * self.force_wander_sd_kN * e

    def check_values(self, key: str) -> None:
        self.require_positive(
            key,
            "sample_period_s",
            "width_ref_mm",
            "incoming_drift_time_s",
            "thermal_time_constant_s",
            "vibration_period_s",
            "broadband_time_s",
            "head_time_constant_s",
            "actuator_time_constant_s",
            "force_wander_time_s",
            "spray_width",
            "spray_time_constant_s",
        )
        delay = self.measurement_delay_steps
        if isinstance(delay, bool) or not isinstance(delay, int) or delay < 0:
            raise self.error(key, "measurement_delay_steps", "must be an integer >= 0")
        lo, hi = self.width_range_mm
        if not 0 < lo <= hi:
            raise self.error(key, "width_range_mm", "must be [low, high] with 0 < low <= high")
        if not 0 <= self.vibration_damping < 1:
            raise self.error(key, "vibration_damping", "must be in [0, 1)")
        if not 0 <= self.step_rate_per_s * self.sample_period_s <= 1:
            raise self.error(
                key, "step_rate_per_s", "must be >= 0 and at most one per sample period"
            )
        if 2 * self.sample_period_s > self.vibration_period_s:
            raise self.error(
                key, "vibration_period_s", "must be at least two sample periods (Nyquist)"
            )
        if abs(self.hardness_sd) >= 0.3:
            raise self.error(key, "hardness_sd", "must be < 0.3 (relative hardness)")


class MillPlant:
    """The batched flatness plant: state, disturbances and one step of the physics.

    Args:
        params: physical parameters (:class:`MillParams`).
        batch_size: number of coils rolled in parallel.
        stand: the stand's description (its sensors and actuators); default the paper's.
        seed: seed of the plant's own generators (disturbances only): one for the four
            shape components and the paper's four zones, one for what a stand of more
            zones adds (the components beyond the quartic, the other zones' noise), so
            that a wide shapemeter's twin rolls the same strip as the four-zone one, and
            one for the gauge loop's force, where gauge control owns it.
        dtype: float dtype of the state.

    The state is public so that reference controllers and tests can read the truth:
    ``position`` (actual positions of the twin's four actuators ``[B, 4]``, in
    :data:`ACTUATOR_NAMES` order; ``low``, ``high``, ``a_ref`` alike), ``width_mm``,
    ``hardness``, ``step_count`` and the disturbance states. What the stand sees:
    :attr:`actual` (its actuators' positions), :attr:`measured_disturbance`; what it sets:
    :meth:`step`'s setpoints of its actuators, between ``action_low`` and ``action_high``.
    """

    def __init__(
        self,
        params: MillParams | None = None,
        batch_size: int = 1,
        stand: Stand | None = None,
        seed: int | None = None,
        dtype: torch.dtype = torch.float32,
    ) -> None:
        self.params = p = params if params is not None else MillParams()
        p.check("mill")
        self.stand = stand = check_twin(paper() if stand is None else stand)
        if batch_size < 1:
            raise ConfigError(f"batch_size must be >= 1, got {batch_size}")
        self.batch_size = batch_size
        self.dtype = dtype
        self.generator, self.generator_fine = torch.Generator(), torch.Generator()
        self.generator_gauge = torch.Generator()
        self.reseed(seed)
        twin = twin_actuators(stand)
        self.low = torch.tensor(twin["low"], dtype=dtype)
        self.high = torch.tensor(twin["high"], dtype=dtype)
        self.action_low, self.action_high = stand.action_bounds(dtype=dtype)
        # the stand's columns of the twin's own, where they sit, those gauge control moves
        self.bending, self.manipulated, self.gauge = twin_columns(stand)
        self.sprays = SprayZones(stand, p, batch_size, p.measurement_delay_steps, dtype)

        def t(v: object) -> torch.Tensor:
            return torch.as_tensor(v, dtype=dtype)

        dt = p.sample_period_s
        self.dt = dt
        self.order = shape_order(stand)  # K shape components, 4 where there are 4 zones
        self.zones = stand.n_flatness
        self.a_ref = t(twin["reference"])
        self._eff = torch.stack([t(p.eff_force), t(p.eff_wr), t(p.eff_ir), t(p.eff_tilt)], -1)
        self._lag = 1.0 - torch.exp(-dt / t(p.actuator_time_constant_s))
        self.trims = Trims(stand, self._lag, dt, batch_size, dtype)
        self.shifts = Shifts(stand, p, batch_size, shape_order(stand), dtype)
        self._max_rate = t(twin["rate"]) * dt
        self._drift_phi = math.exp(-dt / p.incoming_drift_time_s)
        self._bb_phi = math.exp(-dt / p.broadband_time_s)
        self._thermal_gain = 1.0 - math.exp(-dt / p.thermal_time_constant_s)
        self._head_decay = math.exp(-dt / p.head_time_constant_s)
        self._step_prob = p.step_rate_per_s * dt
        # narrow-band AR(2) x_t = phi1 x_{t-1} + phi2 x_{t-2} + e with unit stationary variance
        omega = 2 * math.pi * dt / p.vibration_period_s
        r = math.exp(-p.vibration_damping * omega)
        self._phi1, self._phi2 = 2 * r * math.cos(omega), -(r * r)
        var_unit = (1 - self._phi2) / ((1 + self._phi2) * ((1 - self._phi2) ** 2 - self._phi1**2))
        self._vib_innov = 1.0 / math.sqrt(var_unit)
        self._buffer_len = p.measurement_delay_steps + 1
        self._alloc()

    # ------------------------------------------------------------------ state
    def _alloc(self) -> None:
        b, z = self.batch_size, lambda *s: torch.zeros(*s, dtype=self.dtype)
        self.step_count = torch.zeros(b, dtype=torch.int64)
        self.position = self.a_ref.expand(b, 4).clone()
        self.width_mm = z(b)
        self.hardness = z(b)
        self.incoming = z(b, 4)
        self.drift = z(b, 4)
        self.thermal = z(b)
        self.vib = z(b, 4)
        self.vib_prev = z(b, 4)
        self.broadband = z(b, 4)
        self.head = z(b, 4)
        self.steps = z(b, 4)
        self.profile_buffer = z(self._buffer_len, b, self.order)  # [0] newest roll-bite profile
        self.measured = z(b, self.zones)
        self.shapemeter = Shapemeter(self.stand, self.order, b, self.dtype)
        self.read = self.shapemeter.read
        # the components beyond the quartic (order > 4): per-coil level and drift
        self.higher = z(b, self.order - 4)
        self.higher_drift = z(b, self.order - 4)
        # the gauge loop's pass-schedule level and wander of the force, where it owns it
        self.force_level = z(b)
        self.force_wander = z(b)

    def reseed(self, seed: int | None) -> None:
        """Seed the generators (``None``: 0)."""
        seed = 0 if seed is None else int(seed)
        self.generator.manual_seed(seed)
        self.generator_fine.manual_seed(seed + FINE_SEED_OFFSET)
        self.generator_gauge.manual_seed(seed + GAUGE_SEED_OFFSET)

    @property
    def actual(self) -> torch.Tensor:
        """The actual positions of the stand's actuators ``[B, actuators]`` (a spray zone's:
        its flow)."""
        own = self.position[:, self.manipulated]
        return in_stand_order(
            own, self.stand, self.sprays.value, self.trims.value, self.shifts.value
        )

    @property
    def measured_disturbance(self) -> torch.Tensor:
        """The stand's measured disturbances ``[B, disturbances]``: the actual positions of
        the actuators gauge control moves, less the flatness controller's trim of them
        (gauge control's own part)."""
        out = self.position[:, self.gauge]
        if self.trims.n:
            out[:, list(self.trims.disturbances)] -= self.trims.value
        return out

    def _gauge(self, b: int) -> torch.Tensor:
        """``[b]`` draws of the gauge loop's generator (none where it owns nothing)."""
        n = b if len(self.gauge) else 0
        return torch.randn(n, generator=self.generator_gauge, dtype=self.dtype)

    def _randn(self, *shape: int) -> torch.Tensor:
        return torch.randn(*shape, generator=self.generator, dtype=self.dtype)

    def _fine(self, b: int, n: int) -> torch.Tensor:
        """``[b, n]`` draws of the second generator (what a wider stand adds)."""
        return torch.randn(b, n, generator=self.generator_fine, dtype=self.dtype)

    def _zone_noise(self, b: int) -> torch.Tensor:
        """Unit sensor noise ``[b, zones]``: four from the main stream, the rest after."""
        four = self._randn(b, min(self.zones, 4))
        return four if self.zones <= 4 else torch.cat((four, self._fine(b, self.zones - 4)), -1)

    def _rand(self, *shape: int) -> torch.Tensor:
        return torch.rand(*shape, generator=self.generator, dtype=self.dtype)

    def reset(self, mask: torch.Tensor | None = None) -> torch.Tensor:
        """Start new coils in the rows of ``mask`` (all rows if None); returns measured y."""
        p, b = self.params, self.batch_size
        idx = torch.arange(b) if mask is None else mask.reshape(b).nonzero().squeeze(-1)
        n = idx.numel()
        t = lambda v: torch.as_tensor(v, dtype=self.dtype)  # noqa: E731
        # draw everything for all rows, use the masked ones: draw order is row-independent
        lo_w, hi_w = p.width_range_mm
        width = lo_w + (hi_w - lo_w) * self._rand(b)
        hardness = p.hardness_sd * self._randn(b)
        incoming = t(p.incoming_mean) + t(p.incoming_coil_sd) * self._randn(b, 4)
        drift = t(p.incoming_drift_sd) * self._randn(b, 4)
        thermal = self._rand(b)
        head = t(p.head_mean) + t(p.head_sd) * self._randn(b, 4)
        span = self.high - self.low
        pos = self.a_ref + p.initial_actuator_sd_frac * span * self._randn(b, 4)
        vib = t(p.vibration_sd) * self._randn(b, 4)
        bb = t(p.broadband_sd) * self._randn(b, 4)
        extra = self.order - 4
        if extra:  # from the second generator: a four-zone stand draws none
            higher = p.higher_order_sd * self._fine(b, extra)
            higher_drift = p.higher_order_drift_sd * self._fine(b, extra)
        level = p.schedule_level(self._gauge(b))
        if n == 0:
            return self.measured.clone()
        if len(self.gauge):
            force = ACTUATOR_NAMES.index("rolling_force_kN")
            lo, hi = self.low[force].item(), self.high[force].item()
            self.force_level[idx] = level.clamp(lo, hi)[idx]
            self.force_wander[idx] = 0.0
        if extra:
            self.higher[idx] = higher[idx]
            self.higher_drift[idx] = higher_drift[idx]
        self.width_mm[idx] = width[idx]
        self.shapemeter.reset(idx, width[idx])
        self.hardness[idx] = hardness[idx]
        self.incoming[idx] = incoming[idx]
        self.drift[idx] = drift[idx]
        self.thermal[idx] = thermal[idx]
        self.head[idx] = head[idx]
        self.steps[idx] = 0.0
        self.vib[idx] = vib[idx]
        self.vib_prev[idx] = vib[idx] * self._phi1 / (1 - self._phi2)
        self.broadband[idx] = bb[idx]
        self.position[idx] = torch.minimum(torch.maximum(pos[idx], self.low), self.high)
        self.shifts.reset(idx)
        if self.trims.n:  # gauge control's part as drawn, the trims at their reference
            self.trims.reset(idx)
            self.position[idx.unsqueeze(-1), self.trims.twin] += self.trims.reference
        self.step_count[idx] = 0
        c0 = self.roll_bite_profile()[idx]
        self.profile_buffer[:, idx] = c0
        self.sprays.reset(idx)
        noise = p.sensor_noise_sd * self._zone_noise(b)
        self.measured[idx] = self.shapemeter.report(self.read(c0, idx) + noise[idx], idx)
        return self.measured.clone()

    @property
    def sensor_matrix(self) -> torch.Tensor:
        """What the zones read of the shape components: ``[zones, K]``, or per coil
        ``[B, zones, K]`` on a measuring roll (:class:`Shapemeter`)."""
        return self.shapemeter.matrix

    @property
    def covered(self) -> torch.Tensor:
        """Which zones each coil's strip covers ``[B, zones]`` (all but a measuring roll's)."""
        return self.shapemeter.covered

    # ---------------------------------------------------------------- physics
    def efficiency(self, position: torch.Tensor | None = None) -> torch.Tensor:
        """True efficiency matrix ``E`` ``[B, K comps, 4 actuators]`` at the operating point
        (zero on the components beyond the quartic)."""
        p = self.params
        pos = self.position if position is None else position
        w = self.width_mm / p.width_ref_mm  # the tilt's efficiency: linear in the width
        wf = p.width_factor(self.width_mm)
        bend = wf * (1 - p.bending_force_coeff_per_kN * (pos[:, 0] - self.a_ref[0]))
        bend = bend * (1 - self.hardness)
        scale = torch.stack((wf, bend, bend, w), dim=-1)  # per actuator [B, 4]
        eff = self._eff.unsqueeze(0) * scale.unsqueeze(1)
        if self.order > 4:
            eff = torch.cat((eff, eff.new_zeros(len(eff), self.order - 4, 4)), 1)
        return eff

    def _with_higher(self, four: torch.Tensor, higher: torch.Tensor) -> torch.Tensor:
        """The four components' profile and, where the twin has them, those beyond."""
        return four if self.order == 4 else torch.cat((four, higher), -1)

    def disturbance(self) -> torch.Tensor:
        """Current disturbance profile ``c_dist`` ``[B, K]`` (I, per component)."""
        p = self.params
        t = lambda v: torch.as_tensor(v, dtype=self.dtype)  # noqa: E731
        four = (
            self.incoming
            + self.drift
            + self.hardness.unsqueeze(-1) * t(p.hardness_crown)
            + self.thermal.unsqueeze(-1) * t(p.thermal_crown)
            + self.vib
            + self.broadband
            + self.head
            + self.steps
        )
        return self._with_higher(four, self.higher + self.higher_drift)

    def roll_bite_profile(self, position: torch.Tensor | None = None) -> torch.Tensor:
        """Profile components leaving the roll bite for actuator ``position`` (default: actual)
        and the roll shifting where the stand has it."""
        pos = self.position if position is None else position
        eff = self.efficiency(pos)
        out = self.disturbance() + (eff @ (pos - self.a_ref).unsqueeze(-1)).squeeze(-1)
        if not self.shifts.n:
            return out
        return out + self.shifts.profile(self.params.width_factor(self.width_mm))

    def actuator_response(self, setpoint: torch.Tensor) -> torch.Tensor:
        """Positions after one sample for ``setpoint``: saturation, lag, rate limit."""
        sp = torch.minimum(torch.maximum(setpoint, self.low), self.high)
        move = self._lag * (sp - self.position)
        move = torch.maximum(torch.minimum(move, self._max_rate), -self._max_rate)
        return torch.minimum(torch.maximum(self.position + move, self.low), self.high)

    def expected_disturbance_next(self) -> torch.Tensor:
        """One-step prediction of ``c_dist`` from the current state (no new innovations)."""
        p = self.params
        t = lambda v: torch.as_tensor(v, dtype=self.dtype)  # noqa: E731
        thermal = self.thermal + self._thermal_gain * (1 - self.thermal)
        four = (
            self.incoming
            + self._drift_phi * self.drift
            + self.hardness.unsqueeze(-1) * t(p.hardness_crown)
            + thermal.unsqueeze(-1) * t(p.thermal_crown)
            + self._phi1 * self.vib
            + self._phi2 * self.vib_prev
            + self._bb_phi * self.broadband
            + self._head_decay * self.head
            + self.steps
        )
        return self._with_higher(four, self.higher + self._drift_phi * self.higher_drift)

    def twin_setpoint(self, setpoint: torch.Tensor, e_gauge: torch.Tensor) -> torch.Tensor:
        """The setpoints ``[B, 4]`` of the twin's actuators: the stand's ``setpoint`` of
        them (its columns of the twin's own, ``[B, len(bending)]``), the gauge loop's force
        (schedule level plus the wander advanced by ``e_gauge``) where gauge control owns
        it, zero where the stand has none."""
        sp = torch.zeros(self.batch_size, 4, dtype=self.dtype)
        sp[:, self.manipulated] = setpoint
        if len(self.gauge):
            self.force_wander = self.params.wander_step(self.force_wander, e_gauge, self.dt)
            sp[:, self.gauge[0]] = self.force_level + self.force_wander
        return sp

    def step(self, setpoint: torch.Tensor) -> torch.Tensor:
        """Apply the stand's actuator setpoints ``[B, actuators]`` for one sample; returns
        measured flatness."""
        p = self.params
        t = lambda v: torch.as_tensor(v, dtype=self.dtype)  # noqa: E731
        b = self.batch_size
        # random draws first, always the same ones whatever the actions
        e_drift, e_vib, e_bb = self._randn(b, 4), self._randn(b, 4), self._randn(b, 4)
        step_event = self._rand(b) < self._step_prob
        e_step = self._randn(b, 4)
        e_noise = self._zone_noise(b)
        e_higher = self._fine(b, self.order - 4) if self.order > 4 else None
        e_gauge = self._gauge(b)

        setpoint = setpoint.to(self.dtype)
        # the spray zones (none on most stands: nothing to roll there)
        sprayed = self.sprays.step(setpoint[:, list(self.sprays.columns)]) if self.sprays.n else 0
        if self.shifts.n:
            self.shifts.move(setpoint[:, list(self.shifts.columns)])
        twin_sp = self.twin_setpoint(setpoint[:, self.bending], e_gauge)
        if self.trims.n:  # gauge control's part and the trim follow each its own setpoint
            gauge_part = self.position.clone()  # a new tensor: what was read stays as read
            gauge_part[:, self.trims.twin] -= self.trims.value
            self.position = gauge_part
            self.position = self.actuator_response(twin_sp)
            trim = self.trims.move(setpoint[:, list(self.trims.columns)])
            self.position[:, self.trims.twin] += trim
        else:
            self.position = self.actuator_response(twin_sp)
        self.drift = (
            self._drift_phi * self.drift
            + math.sqrt(1 - self._drift_phi**2) * t(p.incoming_drift_sd) * e_drift
        )
        self.thermal = self.thermal + self._thermal_gain * (1 - self.thermal)
        vib = self._phi1 * self.vib + self._phi2 * self.vib_prev
        vib = vib + self._vib_innov * t(p.vibration_sd) * e_vib
        self.vib_prev, self.vib = self.vib, vib
        self.broadband = (
            self._bb_phi * self.broadband
            + math.sqrt(1 - self._bb_phi**2) * t(p.broadband_sd) * e_bb
        )
        self.head = self._head_decay * self.head
        if e_higher is not None:
            self.higher_drift = (
                self._drift_phi * self.higher_drift
                + math.sqrt(1 - self._drift_phi**2) * p.higher_order_drift_sd * e_higher
            )
        self.steps = self.steps + step_event.unsqueeze(-1) * t(p.step_sd) * e_step
        self.step_count += 1

        c = self.roll_bite_profile()
        self.profile_buffer = torch.cat((c.unsqueeze(0), self.profile_buffer[:-1]), 0)
        delayed = self.profile_buffer[-1]
        measured = self.read(delayed) + p.sensor_noise_sd * e_noise
        self.measured = self.shapemeter.report(measured + sprayed if self.sprays.n else measured)
        return self.measured.clone()
