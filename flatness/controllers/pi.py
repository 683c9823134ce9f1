"""The factory's flatness controller: decoupled PI loops, as mills run them.

This is the behaviour policy of the embedded default data: the controller whose logged
actions the offline learner sees, and the baseline a learned policy must beat.

How it works, per sample:

1. **Decomposition.** The four measured flatness values are split into the four shape
   components (tilt, quadratic, cubic, quartic) with the *nominal* sensor model
   ``c_hat = S^-1 y`` (same Legendre basis as the plant, see :mod:`flatness.plant.mill`;
   the least-squares fit ``S^+ y`` where the stand has more zones than four; on a measuring
   roll over the zones the coil's strip covers, at their places on it: it knows the width).
2. **Error.** ``e = c_hat - S^-1 target``, ``target`` being the flatness target at the
   four sensors (``mdp.target``: the one target of the reward, the observation and this
   controller; default the stand's ``target``, zero on the paper's stand, its goal;
   a target curve such as :data:`flatness.schema.TABLE1_TARGET` works alike), passed
   through a per-component deadband ``deadband`` so that the loops do not chase noise. The
   deadbands are wide, as a cautious commissioning leaves them (1.5 I on the tilt, 3.5 I on
   the slow quartic loop): inside them the loops hold still, and the flatness error that
   stays there is the room a better controller has.
3. **Decoupled loops.** Each shape component is assigned to one actuator (``loops``:
   actuator name -> component name; default tilt -> roll tilting, quadratic -> work-roll
   bending, quartic -> intermediate-roll bending; the cubic has no actuator). Each loop is
   a positional PI ``u = u_I - (Kp e) / b``, ``u_I <- u_I - (Ki dt e) / b`` with ``b`` the
   *nominal* efficiency of that actuator on that component (``nominal_eff_*``, deliberately
   mismatched with the true plant and blind to cross-couplings and to the operating
   point). Gains follow IMC / lambda tuning for a first-order lag ``tau`` with dead time
   ``theta = (delay + 1) dt``: ``Kp = tau / (lambda + theta)``, ``Ki = Kp / tau``, where
   ``lambda = closed_loop_time_s`` of the loop times the coil's shift factor.
4. **Anti-windup.** The integrator runs only up to the value that puts the setpoint at an
   actuator limit, never beyond (clamping), and stays within the bounds; setpoints are
   clamped to the bounds.
5. **Rolling force** is not a flatness loop (it belongs to thickness control). Where the
   stand makes it the flatness controller's actuator (the paper's), the PI sets it on the
   mill's pass schedule (:class:`~flatness.plant.mill.MillParams`: a per-coil level
   ``force_schedule_mean_kN + force_schedule_sd_kN N(0,1)`` plus a slow wander,
   ``force_wander_sd_kN``, ``force_wander_time_s``); where it is a measured disturbance
   (gauge control owns it), the PI reads it (``disturbance_key``) and leaves it alone.
   Either way the work-roll bending gets the classic force-bending feedforward compensation
   with nominal gains (``force_bending_compensation``), from the force at the coil's start.
   A declared trim of the force (``trims``) and a roll shifting the PI holds at their
   reference, plus the dither (mills set the shift between coils, by width).
6. **Shifts, operators, dither.** Each coil is rolled by one of the shifts, whose tuning
   multiplies ``lambda`` by ``shift_lambda_factors[k]`` (times a lognormal jitter
   ``tuning_jitter_sd``). Operators intervene at rate ``operator_rate_per_s``: one loop goes
   to manual, its setpoint moved by ``operator_offset_frac`` x range x N(0, 1) for a
   duration drawn from ``operator_duration_s``, then back to automatic bumplessly. Small
   white dithering (``dither_frac`` x range) rides on every setpoint. These give the logged
   data the action diversity offline RL needs.
7. **Head end.** As in most mills, the loops switch to automatic only ``start_delay_s``
   after the coil head (weld seam) has passed; until then the setpoints stay at their
   presets (plus dither), and the head transient passes uncontrolled.

Coil starts are detected by the ``"is_init"`` entry that TorchRL's ``InitTracker``
transform writes; wrap the environment with it.

Example:
    >>> from torchrl.envs import InitTracker, TransformedEnv
    >>> from flatness.envs import MillEnv
    >>> from flatness.controllers.pi import PIController
    >>> env = TransformedEnv(MillEnv(batch_size=4, coil_length=20, seed=0), InitTracker())
    >>> pi = PIController(batch_size=4, sample_period_s=env.base_env.plant.dt, seed=1)
    >>> rollout = env.rollout(20, pi, break_when_any_done=False)
    >>> rollout["action"].shape
    torch.Size([4, 20, 4])
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from flatness.controllers.spray import SprayLoops
from flatness.params import Params
from flatness.plant.mill import MillParams
from flatness.plant.twin import (
    ACTUATOR_NAMES,
    COMPONENT_NAMES,
    check_twin,
    columns_of,
    in_stand_order,
    shape_inverse,
    strip_error,
    twin_actuators,
    twin_columns,
)
from flatness.stand import STRIP_WIDTH, Stand, paper


def _vec(*values: object) -> list:
    return field(default_factory=lambda: list(values))


@dataclass
class PIParams(Params):
    """Parameters of the factory PI controller: unit and meaning beside each. Vectors of
    four follow :data:`flatness.plant.twin.ACTUATOR_NAMES` when per actuator, the shape
    components (tilt, quadratic, cubic, quartic) when per component. Its sensor model (the
    zones' positions) and the presets' centre (the actuators' ``reference``) are the
    stand's (:class:`flatness.stand.Stand`), on which it was commissioned."""

    deadband: list[float] = _vec(1.5, 0.8, 0.3, 3.5)  # [I] per component; wide on the quartic
    # actuator -> shape component it regulates; actuators not named follow their schedule,
    # and a loop of an actuator the stand does not give the flatness controller (a 4-high
    # stand's intermediate roll, a force under gauge control) does not run
    loops: dict[str, str] = field(
        default_factory=lambda: {
            "wr_bending_kN": "quadratic",
            "ir_bending_kN": "quartic",
            "roll_tilt_mm": "tilt",
        }
    )
    # the setup model's efficiencies [I per kN or mm] per component: mismatched, no couplings
    nominal_eff_force: list[float] = _vec(0.0, 0.02, 0.0, 0.0)
    nominal_eff_wr: list[float] = _vec(0.0, -0.26, 0.0, 0.0)
    nominal_eff_ir: list[float] = _vec(0.0, 0.0, 0.0, -0.09)
    nominal_eff_tilt: list[float] = _vec(45.0, 0.0, 0.0, 0.0)
    nominal_time_constant_s: list[float] = _vec(0.3, 0.4, 0.6, 0.5)  # [s] tau per actuator
    nominal_delay_steps: int = 2  # [samples] dead time assumed by the tuning
    closed_loop_time_s: list[float] = _vec(2.0, 2.0, 3.0, 2.0)  # [s] lambda per actuator
    shift_lambda_factors: list[float] = _vec(0.6, 1.0, 1.8)  # [-] lambda factor per shift
    tuning_jitter_sd: float = 0.15  # [-] lognormal std of lambda per coil and loop
    force_bending_compensation: bool = True  # feed force changes forward to WR bending
    preset_sd_frac: float = 0.08  # [-] std of the setup model's presets / range
    operator_rate_per_s: float = 0.02  # [1/s] rate of operator interventions
    operator_offset_frac: list[float] = _vec(0.06, 0.06, 0.06, 0.04)  # [-] std / range
    operator_duration_s: list[float] = _vec(3.0, 15.0)  # [s] uniform duration of one
    dither_frac: float = 0.01  # [-] std of the white dither on every setpoint / range
    start_delay_s: float = 4.0  # [s] loops held at the presets after the coil head
    # --- the spray zones' loops, where the stand has spray zones (flatness.controllers.spray)
    spray_deadband: float = 0.3  # [I] on the error left at a spray zone's place
    spray_closed_loop_time_s: float = 8.0  # [s] lambda of the spray zones' integral action
    nominal_spray_efficiency: float = -0.04  # [I per unit of flow] the setup model's
    nominal_spray_width: float = 0.1  # [-] the setup model's footprint of a spray zone

    def check_values(self, key: str) -> None:
        if not isinstance(self.loops, dict):
            raise self.error(key, "loops", "must map actuator names to component names")
        for act, comp in self.loops.items():
            if act not in ACTUATOR_NAMES:
                raise self.error(
                    key, "loops", f"names unknown actuator {act!r}; use {ACTUATOR_NAMES}"
                )
            if comp not in COMPONENT_NAMES:
                raise self.error(
                    key, "loops", f"names unknown component {comp!r}; use {COMPONENT_NAMES}"
                )
        if len(set(self.loops.values())) != len(self.loops):
            raise self.error(key, "loops", "assigns one component to two actuators")
        eff = self.nominal_efficiency()
        for act, comp in self.loops.items():
            j, k = ACTUATOR_NAMES.index(act), COMPONENT_NAMES.index(comp)
            if eff[k, j] == 0:
                raise self.error(
                    key, "loops", f"pairs {act} with {comp}, whose nominal efficiency is 0"
                )
        self.require_positive(
            key,
            "nominal_time_constant_s",
            "closed_loop_time_s",
            "shift_lambda_factors",
            "spray_closed_loop_time_s",
            "nominal_spray_width",
        )
        if self.nominal_spray_efficiency == 0:
            raise self.error(key, "nominal_spray_efficiency", "must not be 0")
        if self.start_delay_s < 0:
            raise self.error(key, "start_delay_s", "must be >= 0")
        if any(d < 0 for d in self.deadband):
            raise self.error(key, "deadband", "must be >= 0")
        if self.operator_rate_per_s < 0:
            raise self.error(key, "operator_rate_per_s", "must be >= 0")
        lo, hi = self.operator_duration_s
        if not 0 < lo <= hi:
            raise self.error(key, "operator_duration_s", "must be [low, high] with 0 < low <= high")
        d = self.nominal_delay_steps
        if isinstance(d, bool) or not isinstance(d, int) or d < 0:
            raise self.error(key, "nominal_delay_steps", "must be an integer >= 0")

    def nominal_efficiency(self) -> torch.Tensor:
        """The setup model's efficiency matrix ``[4 components, 4 actuators]``."""
        cols = (self.nominal_eff_force, self.nominal_eff_wr, self.nominal_eff_ir)
        return torch.tensor([*cols, self.nominal_eff_tilt], dtype=torch.float32).T


class PIController(TensorDictModuleBase):
    """Factory PI flatness controller as a TorchRL policy (reads observation, writes action).

    Args:
        params: :class:`PIParams`.
        batch_size: number of coils controlled in parallel (the env's batch size).
        sample_period_s: controller sample period; must match the plant's.
        stand: the stand's description (sensors, actuator bounds, presets' centre, target);
            default the paper's.
        seed: seed of the controller's own generator (shifts, operators, dither, force).
        observation_key: where the zones' flatness values are (the first entries).
        target: the flatness target at the zones [I] (``mdp.target``); default the
            stand's.
        mill: the mill's parameters, for its pass schedule (where the PI sets the force);
            default :class:`~flatness.plant.mill.MillParams`'.
        disturbance_key: where the measured disturbances are (the force under gauge
            control; read where the stand has any).

    The controller keeps per-coil state (integrators, force schedule, operator
    interventions) and resets a row when the input's ``"is_init"`` is True.
    """

    def __init__(
        self,
        params: PIParams | None = None,
        batch_size: int = 1,
        sample_period_s: float = 0.2,
        stand: Stand | None = None,
        seed: int | None = None,
        observation_key: str = "observation",
        target: list[float] | tuple[float, ...] | None = None,
        mill: MillParams | None = None,
        disturbance_key: str = "disturbance",
    ) -> None:
        super().__init__()
        self.params = p = params if params is not None else PIParams()
        p.check("controller")
        self.stand = stand = check_twin(paper() if stand is None else stand)
        # the stand's columns of the twin's own, where they sit, the force under gauge control
        self.bending, self.manipulated, self.gauge = twin_columns(stand)
        self.operable = torch.zeros(4, dtype=torch.bool)  # what an operator may take over
        self.operable[self.manipulated] = True
        self.sprays = SprayLoops(stand, p, batch_size, float(sample_period_s))
        self._flows = self.sprays.reference.expand(batch_size, self.sprays.n).clone()
        # a trim of the force under gauge control, a roll shifting: held at the reference,
        # dithered (the trims' columns first, then the shiftings')
        self.n_trims = len(columns_of(stand, "trim"))
        held = list(columns_of(stand, "trim") + columns_of(stand, "shift"))
        self.held_low, self.held_high = (v[held] for v in stand.action_bounds())
        self.held_reference = torch.tensor([stand.actuators[j].reference for j in held])
        self._held = self.held_reference.expand(batch_size, len(held)).clone()
        keys = [disturbance_key] * bool(len(self.gauge)) + [STRIP_WIDTH] * stand.partial
        self.in_keys = [observation_key, "is_init", *keys]
        self.out_keys = ["action"]
        self.observation_key, self.disturbance_key = observation_key, disturbance_key
        self.batch_size = batch_size
        self.dt = dt = float(sample_period_s)
        self.generator = torch.Generator().manual_seed(0 if seed is None else int(seed))
        self.schedule = mill if mill is not None else MillParams()
        twin = twin_actuators(stand)
        self.low, self.high = torch.tensor(twin["low"]), torch.tensor(twin["high"])
        self.span = self.high - self.low
        f32 = lambda v: torch.tensor(v, dtype=torch.float32)  # noqa: E731
        self.sensor_inverse = shape_inverse(stand.positions)  # [4 components, zones]
        # the target curve in shape components, by the PI's own (nominal) sensor model
        self.target_flatness = f32(list(stand.target if target is None else target))
        self.target = self.sensor_inverse @ self.target_flatness
        self.deadband = f32(p.deadband)
        eff = p.nominal_efficiency()
        # loop table: per actuator, the component index and nominal efficiency (0: no loop)
        self.loop_component = torch.zeros(4, dtype=torch.int64)
        self.loop_gain = torch.zeros(4)
        for act, comp in p.loops.items():
            if act not in stand.action_names:
                continue  # the stand does not give it to the flatness controller
            j, k = ACTUATOR_NAMES.index(act), COMPONENT_NAMES.index(comp)
            self.loop_component[j], self.loop_gain[j] = k, eff[k, j]
        self.looped = self.loop_gain != 0
        tau = f32(p.nominal_time_constant_s)
        self.tau = tau
        self.theta = (p.nominal_delay_steps + 1) * dt
        self.lambda_nominal = f32(p.closed_loop_time_s)
        self.ff_gain = 0.0
        wr = ACTUATOR_NAMES.index("wr_bending_kN")
        if p.force_bending_compensation and eff[1, wr] != 0 and not self.looped[0]:
            self.ff_gain = float(-eff[1, 0] / eff[1, wr])
        self.reference = f32(twin["reference"])
        self.operator_offset = f32(p.operator_offset_frac)
        self._alloc()

    def _alloc(self) -> None:
        b = self.batch_size
        self.integrator = self.reference.expand(b, 4).clone()
        self.force_level = torch.full((b,), self.reference[0].item())
        self.force_preset = self.force_level.clone()
        self.force_wander = torch.zeros(b)
        self.lambda_ = self.lambda_nominal.expand(b, 4).clone()
        self.shift = torch.zeros(b, dtype=torch.int64)
        self.op_remaining = torch.zeros(b, dtype=torch.int64)
        self.op_actuator = torch.zeros(b, dtype=torch.int64)
        self.op_setpoint = torch.zeros(b)
        self.steps_in_coil = torch.zeros(b, dtype=torch.int64)
        self._sp = self.reference.expand(b, 4).clone()  # the twin's four, ACTUATOR_NAMES order
        self._preset_pending = torch.zeros(b, dtype=torch.bool)  # force preset: next sample
        self.initialised = False
        self._bumpless = False  # warm_start(): set the integrators at the next sample

    def _randn(self, *shape: int) -> torch.Tensor:
        return torch.randn(*shape, generator=self.generator)

    def _rand(self, *shape: int) -> torch.Tensor:
        return torch.rand(*shape, generator=self.generator)

    def reset_rows(self, mask: torch.Tensor) -> None:
        """Start a new coil in the rows of ``mask``: shift, tuning, force level, presets."""
        p, b = self.params, self.batch_size
        shifts = torch.randint(len(p.shift_lambda_factors), (b,), generator=self.generator)
        jitter = torch.exp(p.tuning_jitter_sd * self._randn(b, 4))
        force = self.schedule.schedule_level(self._randn(b))
        preset = self.reference + p.preset_sd_frac * self.span * self._randn(b, 4)
        idx = mask.reshape(b).nonzero().squeeze(-1)
        if idx.numel() == 0:
            return
        factors = torch.tensor(p.shift_lambda_factors)[shifts]
        self.shift[idx] = shifts[idx]
        self.lambda_[idx] = (self.lambda_nominal * factors.unsqueeze(-1) * jitter)[idx]
        force = force.clamp(self.low[0].item(), self.high[0].item())
        self.force_level[idx] = force[idx]
        self.force_preset[idx] = force[idx]
        self.force_wander[idx] = 0.0
        preset = torch.minimum(torch.maximum(preset, self.low), self.high)
        self.integrator[idx] = preset[idx]
        self._sp[idx] = preset[idx]
        self._preset_pending[idx] = len(self.gauge) > 0  # the force measured at the start
        self.sprays.reset(mask.reshape(b))
        self.op_remaining[idx] = 0
        self.steps_in_coil[idx] = 0

    def warm_start(self, setpoints: torch.Tensor) -> None:
        """Take over mid-coil, in automatic and bumplessly, from the setpoints in force
        (``[B, actuators]`` of the stand, physical units), e.g. the logged setpoints where a
        steady-rolling evaluation starts.

        Every row gets a coil's shift and tuning as at a coil start (from this controller's
        generator), its loops past the head-end hold, no operator intervention running, the
        rolling force's schedule level at the given force (where gauge control owns it, its
        feedforward's reference at the force measured next), and, at the next sample, its
        integrators set so that the output continues from ``setpoints`` (that sample's
        proportional term taken out): the first action differs from ``setpoints`` only by
        one integration step and the dither (a trim or a shifting: at its reference, where
        the PI holds it, plus the dither). The next call must not mark a coil start
        (``is_init`` false), or the coil's presets replace all this.
        """
        b = self.batch_size
        given = torch.as_tensor(setpoints, dtype=torch.float32).reshape(b, -1)
        sp = self.reference.expand(b, 4).clone()
        sp[:, self.manipulated] = given[:, self.bending]
        sp = torch.minimum(torch.maximum(sp, self.low), self.high)
        self.reset_rows(torch.ones(b, dtype=torch.bool))
        self.force_level, self.force_preset = sp[:, 0].clone(), sp[:, 0].clone()
        self.force_wander = torch.zeros(b)
        self.integrator, self._sp = sp.clone(), sp.clone()
        self.sprays.warm_start(given[:, list(self.sprays.columns)])
        self._flows = self.sprays.integrator.clone()
        self.steps_in_coil = torch.full((b,), round(self.params.start_delay_s / self.dt))
        self.op_remaining = torch.zeros(b, dtype=torch.int64)
        self.initialised = True
        self._bumpless = True

    @property
    def setpoint(self) -> torch.Tensor:
        """The setpoints in force of the stand's actuators ``[B, actuators]``."""
        trims, shifts = self._held[:, : self.n_trims], self._held[:, self.n_trims :]
        return in_stand_order(self._sp[:, self.manipulated], self.stand, self._flows, trims, shifts)

    def control(
        self,
        flatness: torch.Tensor,
        is_init: torch.Tensor | None = None,
        disturbance: torch.Tensor | None = None,
        width_mm: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """One PI sample: measured flatness ``[B, zones]`` (and, where gauge control owns the
        force, the measured ``disturbance`` ``[B, disturbances]``; on a measuring roll the
        strips' ``width_mm``) -> the setpoints of the stand's actuators ``[B, actuators]``."""
        is_init = self._coil_starts(flatness, is_init)
        e_force, op_start, op_act, op_offset, op_len, e_dither = self._draws()
        if is_init.any():
            self.reset_rows(is_init)
        err_loop = self._loop_error(flatness, width_mm)
        d_int, prop = self._pi_terms(err_loop)
        force, ff = self._rolling_force(e_force, self._measured_force(disturbance))
        if self._bumpless:  # warm start: the output continues from the setpoints in force
            self.integrator = torch.where(self.looped, self._sp - prop - ff, self.integrator)
            self._bumpless = False
        active = self.op_remaining > 0
        auto = self._automatic_setpoints(d_int, prop, ff, force, active)
        start = op_start & ~active & ~is_init.reshape(self.batch_size)
        start &= self.operable[op_act]  # an operator moves only what the stand gives him
        if start.any():
            self._start_interventions(start, op_act, op_offset, op_len)
        setpoint = self._operator_setpoints(auto, prop, ff)
        setpoint = setpoint + self.params.dither_frac * self.span * e_dither
        setpoint = torch.minimum(torch.maximum(setpoint, self.low), self.high)
        self._sp = setpoint
        if self.sprays.n:  # the spray zones last: what the bending loops leave
            e_spray = self._randn(self.batch_size, self.sprays.n)
            error = flatness.float() - self.target_flatness
            self._flows = self.sprays.control(error, self._holding, e_spray)
        if len(self.held_reference):  # a trim, a shifting: its reference and the dither
            e_held = self._randn(self.batch_size, len(self.held_reference))
            span = self.held_high - self.held_low
            held = self.held_reference + self.params.dither_frac * span * e_held
            self._held = torch.minimum(torch.maximum(held, self.held_low), self.held_high)
        return self.setpoint.clone()

    def _measured_force(self, disturbance: torch.Tensor | None) -> torch.Tensor | None:
        """The measured force ``[B]`` where gauge control owns it (None where the PI sets
        it); sets the feedforward's reference of the rows a coil or a warm start began."""
        if not len(self.gauge):
            return None
        if disturbance is None:
            raise KeyError(
                f"PIController on stand {self.stand.name!r} reads the measured "
                f"{', '.join(self.stand.disturbance_names)} at {self.disturbance_key!r}"
            )
        force = disturbance.reshape(self.batch_size, -1)[:, 0].float()
        pending = self._preset_pending | self._bumpless
        self.force_preset = torch.where(pending, force, self.force_preset)
        self._preset_pending = torch.zeros_like(self._preset_pending)
        return force

    def _coil_starts(self, flatness: torch.Tensor, is_init: torch.Tensor | None) -> torch.Tensor:
        """Check the input's shape; the rows where a coil starts (all of them on the first
        sample when the input has no ``is_init``)."""
        b = self.batch_size
        if flatness.shape != (b, self.stand.n_flatness):
            raise ValueError(
                f"PIController was built for batch_size={b}; got flatness of shape "
                f"{tuple(flatness.shape)}"
            )
        if is_init is None:
            if self.initialised:
                raise KeyError(
                    "PIController needs 'is_init' to know when a coil starts: wrap the "
                    "environment in TransformedEnv(env, InitTracker())"
                )
            is_init = torch.ones(b, dtype=torch.bool)
        self.initialised = True
        return is_init

    def _draws(self) -> tuple[torch.Tensor, ...]:
        """The sample's random draws, all of them every sample and in a fixed order: force
        wander, operator start / actuator / offset / duration, dither."""
        b = self.batch_size
        e_force = self._randn(b)
        op_start = self._rand(b) < self.params.operator_rate_per_s * self.dt
        op_act = torch.randint(4, (b,), generator=self.generator)
        op_offset = self._randn(b)
        op_len = self._rand(b)
        e_dither = self._randn(b, 4)
        return e_force, op_start, op_act, op_offset, op_len, e_dither

    def _loop_error(self, flatness: torch.Tensor, width: torch.Tensor | None) -> torch.Tensor:
        """Steps 1-2 and 7: decomposition (a measuring roll's: the zones a strip of ``width``
        covers), error, deadband; each loop's error ``[B, 4]``, zero while on hold."""
        if not self.stand.partial:
            err = flatness.float() @ self.sensor_inverse.T - self.target
        else:
            err = strip_error(self.stand, flatness, self.target_flatness, width)
        err = torch.sign(err) * torch.clamp(err.abs() - self.deadband, min=0.0)
        err_loop = err[:, self.loop_component]  # [B, 4] error seen by each actuator's loop
        holding = self.steps_in_coil < round(self.params.start_delay_s / self.dt)
        self._holding = holding
        err_loop = torch.where(holding.unsqueeze(-1), torch.zeros(()), err_loop)
        self.steps_in_coil += 1
        return err_loop

    def _pi_terms(self, err_loop: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Step 3: lambda-tuned positional PI in actuator units; returns the integrator's
        increment and the proportional term (zero where an actuator has no loop)."""
        kp = self.tau / (self.lambda_ + self.theta)
        ki = kp / self.tau
        gain = torch.where(self.looped, self.loop_gain, torch.ones(4))
        d_int = torch.where(self.looped, -(ki * self.dt * err_loop) / gain, torch.zeros(()))
        prop = torch.where(self.looped, -(kp * err_loop) / gain, torch.zeros(()))
        return d_int, prop

    def _rolling_force(
        self, e_force: torch.Tensor, measured: torch.Tensor | None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Step 5: the rolling force ``[B]`` (``measured``, or the pass schedule + wander)
        and the force-bending feedforward ``[B, 4]``."""
        self.force_wander = self.schedule.wander_step(self.force_wander, e_force, self.dt)
        force = self.force_level + self.force_wander if measured is None else measured
        ff = torch.zeros(self.batch_size, 4)
        ff[:, 1] = self.ff_gain * (force - self.force_preset)
        return force, ff

    def _automatic_setpoints(
        self,
        d_int: torch.Tensor,
        prop: torch.Tensor,
        ff: torch.Tensor,
        force: torch.Tensor,
        active: torch.Tensor,
    ) -> torch.Tensor:
        """Step 4: integrate with anti-windup (not the loops in manual, ``active`` rows;
        only up to the limit, never beyond it); the automatic setpoints ``[B, 4]``."""
        manual = torch.zeros(self.batch_size, 4, dtype=torch.bool)
        manual[active, self.op_actuator[active]] = True
        d_int = torch.where(manual, torch.zeros(()), d_int)
        integ = self.integrator + d_int
        room_hi, room_lo = self.high - prop - ff, self.low - prop - ff
        up = (d_int > 0) & (integ > room_hi)
        down = (d_int < 0) & (integ < room_lo)
        integ = torch.where(up, torch.maximum(self.integrator, room_hi), integ)
        integ = torch.where(down, torch.minimum(self.integrator, room_lo), integ)
        self.integrator = torch.minimum(torch.maximum(integ, self.low), self.high)
        auto = self.integrator + prop + ff
        auto[:, 0] = torch.where(self.looped[0], auto[:, 0], force)
        return auto

    def _start_interventions(
        self,
        start: torch.Tensor,
        op_act: torch.Tensor,
        op_offset: torch.Tensor,
        op_len: torch.Tensor,
    ) -> None:
        """Step 6: in the rows of ``start`` an operator takes the drawn loop to manual, for
        the drawn duration, at the drawn offset from its last setpoint."""
        lo, hi = self.params.operator_duration_s
        steps = torch.round((lo + (hi - lo) * op_len) / self.dt).long().clamp(min=1)
        rows = start.nonzero().squeeze(-1)
        acts = op_act[rows]
        self.op_remaining[rows] = steps[rows]
        self.op_actuator[rows] = acts
        self.op_setpoint[rows] = (
            self._sp[rows, acts] + self.operator_offset[acts] * self.span[acts] * op_offset[rows]
        )

    def _operator_setpoints(
        self, auto: torch.Tensor, prop: torch.Tensor, ff: torch.Tensor
    ) -> torch.Tensor:
        """Step 6: ``auto`` with the loops in manual at the operator's setpoint (in place);
        counts the interventions down and returns the ended ones to automatic."""
        active = self.op_remaining > 0
        setpoint = auto
        if active.any():
            rows = active.nonzero().squeeze(-1)
            acts = self.op_actuator[rows]
            setpoint[rows, acts] = self.op_setpoint[rows]
            self.op_remaining[rows] -= 1
            ended = rows[self.op_remaining[rows] == 0]
            if ended.numel():
                self._bumpless_return(ended, prop, ff)
        self.manual = active
        return setpoint

    def _bumpless_return(self, ended: torch.Tensor, prop: torch.Tensor, ff: torch.Tensor) -> None:
        """Back to automatic in the rows ``ended``: the integrator (or, for an unlooped
        rolling force, the force level) takes the operator's setpoint."""
        a = self.op_actuator[ended]
        self.integrator[ended, a] = (
            self.op_setpoint[ended].clamp(self.low[a], self.high[a]) - (prop + ff)[ended, a]
        )
        if not self.looped[0]:
            force_rows = ended[a == 0]
            self.force_level[force_rows] = (
                self.op_setpoint[force_rows] - self.force_wander[force_rows]
            )

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        obs = tensordict.get(self.observation_key)
        is_init = tensordict.get("is_init", None)
        if is_init is not None:
            is_init = is_init.reshape(self.batch_size)
        dist = tensordict.get(self.disturbance_key) if len(self.gauge) else None
        width = tensordict.get(STRIP_WIDTH) if self.stand.partial else None
        action = self.control(obs[..., : self.stand.n_flatness], is_init, dist, width)
        tensordict.set("action", action.to(obs.dtype))
        return tensordict


def retuned_pi_params(pi: PIParams, mill: Any) -> PIParams:
    """What a control engineer does with the factory PI in an afternoon, knowing the plant:
    the nominal efficiencies replaced by the true ones at the reference point (``mill``'s
    ``eff_*``: the setup model's mismatch gone, couplings still ignored), every shift tuned
    alike (no slow shift, no jitter), the closed-loop time constants at 1 s, the deadbands
    halved, no operator interventions and no dither."""
    return dataclasses.replace(
        pi,
        nominal_eff_force=list(mill.eff_force),
        nominal_eff_wr=list(mill.eff_wr),
        nominal_eff_ir=list(mill.eff_ir),
        nominal_eff_tilt=list(mill.eff_tilt),
        nominal_time_constant_s=list(mill.actuator_time_constant_s),
        shift_lambda_factors=[1.0, 1.0, 1.0],
        tuning_jitter_sd=0.0,
        closed_loop_time_s=[1.0, 1.0, 1.0, 1.0],
        deadband=[d / 2 for d in pi.deadband],
        operator_rate_per_s=0.0,
        dither_frac=0.0,
    )


def quiet_pi_params(pi: PIParams) -> PIParams:
    """The factory PI without operator interventions and dither."""
    return dataclasses.replace(pi, operator_rate_per_s=0.0, dither_frac=0.0)
