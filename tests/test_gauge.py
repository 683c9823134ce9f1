"""Who owns each actuator: the rolling force under gauge control is a measured disturbance
that the flatness controller reads, feeds forward and never moves; an actuator a stand lacks
(a 4-high stand's intermediate roll) is nobody's."""

import json
import math

import pandas as pd
import pytest
import torch
from torchrl.envs import InitTracker, TransformedEnv

from flatness.controllers.mpc import LearnedMPC, MPCParams
from flatness.controllers.oracle import OneStepMPC
from flatness.controllers.pi import PIController, PIParams
from flatness.data.mdp import build_transitions
from flatness.envs import MillEnv
from flatness.models.offset_free import OffsetFreeEnsemble, OffsetFreeParams
from flatness.plant import MillParams, MillPlant
from flatness.plant.simulate import roll_coils, simulate_log
from flatness.plant.twin import ACTUATOR_NAMES
from flatness.stand import Stand, shipped

AGC, FOUR_HIGH = shipped("agc"), shipped("four_high")
FORCE = ACTUATOR_NAMES.index("rolling_force_kN")


def _rolled(policy, steps=150, batch=4, stand=AGC):
    """A rollout on the stand's twin (seed 5) under ``policy(env)`` (None: random actions
    inside the bounds) and its plant."""
    env = TransformedEnv(
        MillEnv(batch_size=batch, coil_length=steps, stand=stand, seed=5), InitTracker()
    )
    td = env.rollout(steps, None if policy is None else policy(env), break_when_any_done=False)
    return td, env.base_env.plant


def test_no_controller_moves_what_gauge_control_owns():
    """The force on the plant is the gauge loop's: under the factory PI, the oracle and
    random moves of every actuator it is the same, sample for sample, and it follows the
    pass schedule (inside its range, wandering) rather than any controller."""
    policies = {
        "pi": lambda env: PIController(batch_size=4, stand=AGC, seed=1),
        "oracle": lambda env: OneStepMPC(env.base_env),
        "random": None,
    }
    forces = {}
    for name, make in policies.items():
        td, plant = _rolled(make)
        assert td["action"].shape[-1] == AGC.n_actions == 3, name
        force = td["next", "disturbance"][..., 0]
        assert torch.equal(force, td["next", "observation"][..., -1]), name  # the last entry
        forces[name] = force
    assert torch.equal(forces["pi"], forces["oracle"])
    assert torch.equal(forces["pi"], forces["random"])
    low, high = AGC.bounds["rolling_force_kN"]
    steady = forces["pi"][:, 30:]
    assert (steady > low).all() and (steady < high).all()  # the schedule, not a bound
    assert (steady.std(1) > 1.0).all()  # the gauge loop's wander [kN]
    schedule = MillParams()
    mean = steady.mean(1)
    assert ((mean - schedule.force_schedule_mean_kN).abs() < 4 * 55.0).all()


def test_the_factory_pi_feeds_the_measured_force_forward():
    """Under gauge control the PI compensates the force it measures: while its loops hold
    after the coil head, its work-roll bending with the feedforward differs from the one
    without by exactly the nominal compensation of the measured force's change since the
    coil started."""
    plant_with, plant_without = MillPlant(batch_size=3, stand=AGC, seed=2), None
    quiet = PIParams(operator_rate_per_s=0.0)  # an operator's setpoint would hold the gap
    with_ff = PIController(quiet, batch_size=3, stand=AGC, seed=4)
    off = PIParams(operator_rate_per_s=0.0, force_bending_compensation=False)
    without_ff = PIController(off, batch_size=3, stand=AGC, seed=4)
    plant_without = MillPlant(batch_size=3, stand=AGC, seed=2)
    obs_w, act_w = roll_coils(plant_with, with_ff, 20)  # the loops hold for 4 s = 20 samples
    obs_o, act_o = roll_coils(plant_without, without_ff, 20)
    force = obs_w[..., -1]
    assert torch.equal(force, obs_o[..., -1])  # the same force under both
    nominal = PIParams()
    gain = -nominal.nominal_eff_force[1] / nominal.nominal_eff_wr[1]
    wr = AGC.action_names.index("wr_bending_kN")
    expected = gain * (force - force[:, :1])
    assert torch.allclose(act_w[..., wr] - act_o[..., wr], expected, atol=1e-3)
    assert expected.abs().max() > 0.1  # the force moved: the check has something to see


def test_a_stand_without_an_actuator_is_rolled_without_it():
    """A 4-high stand has no intermediate roll: the twin holds it at zero whatever the
    controller, so the intermediate roll's physics cannot change what the stand measures, and
    the factory PI runs only the loops of the actuators the stand has."""
    flat = []
    for eff_ir in ([0.0, -0.05, 0.0, -0.12], [0.0, -0.5, 0.0, -1.2]):
        plant = MillPlant(MillParams(eff_ir=eff_ir), batch_size=3, stand=FOUR_HIGH, seed=3)
        pi = PIController(batch_size=3, stand=FOUR_HIGH, seed=6)
        obs, act = roll_coils(plant, pi, 120)
        assert (
            act.shape[-1] == 2
            and (plant.position[:, ACTUATOR_NAMES.index("ir_bending_kN")] == 0).all()
        )
        flat.append(obs[..., : FOUR_HIGH.n_flatness])
    assert torch.equal(flat[0], flat[1])


def test_the_log_and_dataset_of_a_gauge_controlled_stand():
    """The simulated log of the AGC stand holds the measured force (the actual one) and no
    setpoint of it; its transitions observe the force last and act on the three actuators."""
    log = simulate_log(num_coils=3, coil_length=60, seed=1, stand=AGC)
    assert "rolling_force_kN" in log and "rolling_force_kN_actual" not in log
    assert list(log.columns[3:7]) == list(AGC.flatness_names)
    td, _ = build_transitions(log, mdp="history", stand=AGC)
    assert td["action"].shape[-1] == 3
    frame = 4 + 3 + 3 + 1  # flatness, setpoints in force, actual positions, the force
    assert td["observation"].shape[-1] == frame
    force = torch.as_tensor(log.sort_values(["coil_id", "step"])["rolling_force_kN"].to_numpy())
    # a history transition starts where the previous setpoint exists: the coil's second row
    assert torch.allclose(td["observation"][:5, -1].double(), force[1:6].double(), rtol=1e-6)


def _mpc_with_a_known_force_effect() -> LearnedMPC:
    """A learned MPC of a known model: one actuator (−1 I per unit at every zone, one sample
    late) and the measured force (+1 I per unit, alike), on setpoints, no disturbance
    autoregression."""
    params = OffsetFreeParams(lags=4, delay=1, ar_order=0, ensemble_size=1, num_elites=1)
    model = OffsetFreeEnsemble(params, actual=False, frame=6, zones=4, actuators=1, disturbances=1)
    model.B[0, 0, 0] = -1.0
    model.B[0, 0, 1] = 1.0
    low, high = torch.tensor([-10.0]), torch.tensor([10.0])
    return LearnedMPC.from_model(
        model, MPCParams(horizon=5, move_penalty=1e-4), low, high, torch.tensor([5.0]),
        [0.0] * 4, window=4,
    )  # fmt: skip


@pytest.mark.parametrize("step", [1.0, -2.0])
def test_the_learned_mpc_feeds_a_measured_force_step_forward(step):
    """A force change the MPC saw in its window is in its prediction: it moves its own
    actuator to cancel what the force will do, and it writes that actuator only."""
    mpc = _mpc_with_a_known_force_effect()
    window = torch.zeros(1, 4, 6)  # flatness, the setpoint in force, the force
    still = mpc(window.reshape(1, -1))
    window[:, -1, -1] = step  # the force stepped into the newest frame
    moved = mpc(window.reshape(1, -1))
    assert still.shape == moved.shape == (1, 1)
    setpoint = (moved - still) * 10.0  # scaled [-1, 1] over the range [-10, 10]
    assert torch.allclose(setpoint, torch.tensor([[step]]), atol=0.05)


def test_a_four_high_mill_s_own_log_trains_evaluates_and_exports(tmp_path):
    """A 4-high mill's export (no intermediate-roll column, the force logged as gauge
    control measured it) through ``flatness-train data=historian stand=four_high`` and
    nothing else, then exported: the controller reads the force, sets the two bending and
    tilting setpoints only."""
    from helpers import cli

    from flatness.export import export

    log = simulate_log(num_coils=10, coil_length=150, seed=7, stand=FOUR_HIGH)
    keep = ["coil_id", "time_s", *FOUR_HIGH.flatness_names, *FOUR_HIGH.action_names]
    keep += [*FOUR_HIGH.disturbance_names]
    assert not any("ir_bending" in c for c in keep)
    pd.DataFrame(log[keep]).to_parquet(tmp_path / "mill_log.parquet")
    args = ["data=historian", f"data.path={tmp_path / 'mill_log.parquet'}", "stand=four_high"]
    args += ["experiment=recommended", "mdp.history=20", "model.offset_free.lags=10"]
    args += ["model.offset_free.ar_order=10", "eval.steady_horizon=60", "hydra.run.dir=run"]
    args += [f"paths.cache_dir={tmp_path}/c", "eval.final_episodes=4"]
    done = cli(*args, cwd=tmp_path, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert summary["verdict"]["verdict"]
    onnx = export(tmp_path / "run" / "policy.pt")
    side = json.loads(onnx.with_name(onnx.name + ".json").read_text())
    assert side["outputs"]["action"]["signals"] == ["wr_bending_kN", "roll_tilt_mm"]
    obs = side["inputs"]["observation"]
    units = {n.split("[")[0]: u for n, u in zip(obs["signals"], obs["units"], strict=True)}
    assert units["rolling_force_kN"] == "kN"


WIDE = shipped("wide")


def _without_sprays(stand):
    d = stand.to_dict()
    d["actuators"] = {n: a for n, a in d["actuators"].items() if "position" not in a}
    return Stand.from_dict(d)


def test_a_spray_zone_acts_locally_through_the_roll_s_thermal_lag():
    """The wide stand's spray zones: held at their reference they change nothing (the same
    strip as the stand without them, sample for sample); a step of one zone's flow reaches
    the shapemeter after its delay, grows with the roll's thermal lag towards the documented
    footprint, shortest at the zones under it, and no other zone's flow moves."""
    from flatness.plant.twin import spray_footprint

    p = MillParams()
    hold = torch.tensor(WIDE.reference).expand(2, WIDE.n_actions).clone()
    plain = MillPlant(p, batch_size=2, stand=_without_sprays(WIDE), seed=4)
    wide, stepped = (MillPlant(p, batch_size=2, stand=WIDE, seed=4) for _ in range(2))
    for plant in (plain, wide, stepped):
        plant.reset()
    j = WIDE.action_names.index("spray_3")
    step = hold.clone()
    step[:, j] += 20.0
    own = [k for k, a in enumerate(WIDE.actuators) if a.position is None]
    diffs = []
    for _ in range(60):
        y0 = plain.step(hold[:, own])
        assert torch.equal(wide.step(hold), y0)
        diffs.append(stepped.step(step) - y0)
    diffs = torch.stack(diffs, 1)  # [B, T, zones]
    delay = p.measurement_delay_steps
    assert (diffs[:, :delay] == 0).all()
    tau = p.spray_time_constant_s / p.sample_period_s  # [samples]
    early, late = diffs[:, delay + 5].abs().max(), diffs[:, -1].abs().max()
    assert early < 0.9 * late  # still growing after the valve's ramp: the thermal lag
    positions = torch.tensor(WIDE.positions)
    expected = p.spray_efficiency * 20.0 * spray_footprint(positions, [-0.375], p.spray_width)
    settled = 1 - math.exp(-(60 - delay - 5) / tau)
    assert torch.allclose(diffs[:, -1], expected[:, 0] * settled, rtol=0.05, atol=1e-3)
    nearest = (positions - WIDE.actuators[j].position).abs().argmin()
    assert int(diffs[0, -1].argmin()) == int(nearest)  # coolant: shorter fibres there
    others = [k for k, a in enumerate(WIDE.actuators) if a.position is not None and k != j]
    assert torch.equal(stepped.actual[:, others], hold[:, others])
    assert torch.equal(stepped.actual[:, j], step[:, j])


@pytest.mark.slow
def test_the_wide_stand_runs_end_to_end(tmp_path):
    """``stand=wide`` (24 zones, bending, tilting, 8 spray zones, the force under gauge
    control) through ``flatness-train experiment=recommended``: every per-zone figure has its
    24 zones, the plant's recorded setpoints are the 11 actuators', and the export reads the
    force and writes the 11 setpoints by name."""
    import numpy as np
    from helpers import cli

    from flatness.export import export

    args = ["experiment=recommended", "stand=wide", "data.num_coils=12", "data.coil_length=200"]
    args += ["eval.final_episodes=4", "eval.steady_horizon=80", "hydra.run.dir=run"]
    done = cli(*args, f"paths.cache_dir={tmp_path}/c", cwd=tmp_path, timeout=900)
    assert done.returncode == 0, done.stderr[-3000:]
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert len(summary["final"]["plant"]["steady"]["mean_abs_change_pct"]) == 24
    traces = np.load(tmp_path / "run" / "eval_traces.npz")
    assert traces["plant_steady_policy_action"].shape[-1] == WIDE.n_actions == 11
    assert (tmp_path / "run" / "report" / "traces.png").is_file()  # 11 setpoints as maps
    onnx = export(tmp_path / "run" / "policy.pt")
    side = json.loads(onnx.with_name(onnx.name + ".json").read_text())
    assert side["outputs"]["action"]["signals"] == list(WIDE.action_names)
    assert any(n.startswith("rolling_force_kN") for n in side["inputs"]["observation"]["signals"])


def _trimmed(trim_kN=20.0):
    """The AGC stand with a declared trim of the force: ``±trim_kN`` on gauge control's own
    setpoint."""
    values = AGC.to_dict()
    values["name"] = "agc_trim"
    values["actuators"]["force_trim_kN"] = {
        "unit": "kN",
        "low": -trim_kN,
        "high": trim_kN,
        "rate_limit": 100.0,
        "reference": 0.0,
        "trims": "rolling_force_kN",
    }
    return Stand.from_dict(values)


class _Wild:
    """Setpoints far outside every bound (the trim's too), their sign turning every 20
    samples."""

    def __init__(self, stand):
        self.n, self.calls = stand.n_actions, 0

    def __call__(self, td):
        self.calls += 1
        sign = 1.0 if (self.calls // 20) % 2 else -1.0
        td["action"] = torch.full((*td.batch_size, self.n), sign * 1e5)
        return td


class _Recorded:
    """``policy`` (None: random moves inside the bounds), recording the plant's actual force
    before each of its moves."""

    def __init__(self, env, policy):
        self.env, self.policy, self.force = env, policy, []

    def __call__(self, td):
        self.force.append(self.env.base_env.plant.position[:, FORCE].clone())
        if self.policy is None:
            return td.update(self.env.full_action_spec.rand())
        return self.policy(td)


def test_a_trimmed_actuator_never_leaves_its_trim():
    """A declared trim of the force: on the plant, whatever the controller commands (the PI,
    the oracle, random moves inside the bounds, setpoints far outside them), the recorded force
    never leaves the force of the same stand without the trim (gauge control's alone, the
    same coils and random numbers) by more than the declared trim; gauge control's part (the
    measured disturbance) is the same under every controller and as without the trim; and the
    trim is used: random moves move it both ways, wild setpoints to both of its bounds."""
    trimmed, trim = _trimmed(20.0), 20.0
    policies = {
        "pi": lambda env: PIController(batch_size=4, stand=trimmed, seed=1),
        "oracle": lambda env: OneStepMPC(env.base_env),
        "random": lambda env: None,
        "wild": lambda env: _Wild(trimmed),
    }
    untrimmed = _Recorded(None, None)
    td0, _ = _rolled(lambda env: setattr(untrimmed, "env", env) or untrimmed, stand=AGC)
    alone = torch.stack(untrimmed.force, 1)  # [B, T] the force gauge control sets alone
    for name, make in policies.items():
        rec = _Recorded(None, None)

        def wrapped(env, make=make, rec=rec):
            rec.env, rec.policy = env, make(env)
            return rec

        td, plant = _rolled(wrapped, stand=trimmed)
        force = torch.stack(rec.force, 1)
        deviation = force - alone
        assert deviation.abs().max() <= trim + 1e-2, name
        # gauge control's part, the force less the trim (float32 at 7000 kN: 0.5 N apart)
        assert torch.allclose(td["next", "disturbance"], td0["next", "disturbance"], atol=2e-3)
        if name in ("random", "wild"):  # used, both ways; wild setpoints to its bounds
            reach = 0.99 if name == "wild" else 0.5
            assert deviation.max() > reach * trim and deviation.min() < -reach * trim, name


def _six_high():
    """The AGC stand with the intermediate roll's shifting (a 6-high stand)."""
    values = AGC.to_dict()
    values["name"] = "six_high"
    values["actuators"]["ir_shift_mm"] = {
        "unit": "mm",
        "low": -100.0,
        "high": 100.0,
        "rate_limit": 10.0,
        "reference": 0.0,
    }
    return Stand.from_dict(values)


def test_a_roll_shifting_acts_through_its_efficiency_and_draws_no_random_numbers():
    """Held at its reference, the shifting changes nothing: the 6-high stand rolls the AGC
    stand's strip reading for reading. Moved 50 mm inward within its rate limit, what the
    zones read changes by the shift's efficiency at the coil's width, the edges shorter
    against the quarters (SHIFT_SIGNS), and by nothing else."""
    from flatness.plant.twin import SHIFT_SIGNS, legendre_basis

    six = _six_high()
    hold = torch.tensor([AGC.reference]).expand(3, -1)
    plain, shifted = (
        MillPlant(batch_size=3, stand=AGC, seed=7),
        MillPlant(batch_size=3, stand=six, seed=7),
    )
    plain.reset(), shifted.reset()
    for k in range(60):
        target = 0.0 if k < 10 else 50.0
        a = plain.step(hold)
        b = shifted.step(torch.cat((hold, torch.full((3, 1), target)), -1))
        if k < 10:
            assert torch.equal(a, b), k
    assert torch.allclose(shifted.shifts.value, torch.full((3, 1), 50.0))
    assert shifted.actual[:, -1].tolist() == [50.0] * 3
    p = MillParams()
    scale = (plain.width_mm / p.width_ref_mm) ** p.width_exponent
    comps = 50.0 * scale.unsqueeze(-1) * torch.tensor(p.eff_shift)
    want = comps @ legendre_basis(torch.tensor(AGC.positions)).T
    assert torch.allclose(b - a, want, atol=1e-4)
    edge_quarter = (want[:, [0, 3]].mean(1) - want[:, [1, 2]].mean(1)).sign()
    assert (edge_quarter == SHIFT_SIGNS["ir_shift_mm"]["edge - quarter"]).all()
    assert (want.abs().max() > 0.3).item()  # the check has something to see
    with pytest.raises(Exception, match=r"shifts the roll of ir_bending_kN"):
        values = six.to_dict()
        del values["actuators"]["ir_bending_kN"]
        MillPlant(stand=Stand.from_dict(values))
