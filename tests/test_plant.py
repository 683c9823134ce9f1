"""The simulated mill: calibration against the paper's Table 1, headroom over PI, physics."""

import numpy as np
import pandas as pd
import pytest
import torch
from torchrl.envs import InitTracker, TransformedEnv
from torchrl.envs.utils import check_env_specs

from flatness import schema
from flatness.controllers.oracle import OneStepMPC
from flatness.controllers.pi import PIController, PIParams
from flatness.envs import MillEnv
from flatness.plant import MillParams, MillPlant
from flatness.plant.simulate import roll_coils, simulate_log
from flatness.plant.twin import INFLUENCE_SIGNS, legendre_basis
from flatness.schema import ConfigError
from flatness.stand import Stand, paper, shipped

PAPER = paper()


# ----------------------------------------------------------------------------- calibration
def _percentiles(log, signal):
    x = log[signal.name].to_numpy()
    lo, hi = np.quantile(x, [0.005, 0.995]).astype(x.dtype)  # compare in the data's dtype
    print(f"{signal.name}: p0.5 {lo:.3f}, p99.5 {hi:.3f}, Table 1 [{signal.low}, {signal.high}]")
    return x.dtype.type(signal.low), lo, hi, x.dtype.type(signal.high)


@pytest.mark.parametrize("signal", PAPER.zones + PAPER.actuators, ids=lambda s: s.name)
def test_percentile_range_inside_table1(default_log, signal):
    """At the default zero target every signal stays inside Table 1 but flatness_4's upper
    bound, which needs the target curve (next test; see schema.TABLE1_TARGET)."""
    low, lo, hi, high = _percentiles(default_log, signal)
    assert low <= lo
    if signal.name != "flatness_4":
        assert hi <= high


@pytest.mark.parametrize("signal", PAPER.zones, ids=lambda s: s.name)
def test_flatness_inside_table1_at_its_target_curve(table1_log, signal):
    low, lo, hi, high = _percentiles(table1_log, signal)
    assert low <= lo and hi <= high


@pytest.mark.parametrize("signal", PAPER.actuators, ids=lambda s: s.name)
def test_actuators_cover_half_their_range(default_log, signal):
    lo, hi = np.quantile(default_log[signal.name].to_numpy(np.float64), [0.005, 0.995])
    print(f"{signal.name}: p0.5-p99.5 covers {(hi - lo) / signal.span:.2f} of Table 1")
    assert hi - lo >= 0.5 * signal.span


@pytest.mark.parametrize("signal", PAPER.zones, ids=lambda s: s.name)
def test_flatness_excursions_cover_half_the_range(default_log, signal):
    x = default_log[signal.name].to_numpy(np.float64)
    print(
        f"{signal.name}: min {x.min():.2f}, max {x.max():.2f}, span/Table 1 span "
        f"{(x.max() - x.min()) / signal.span:.2f}"
    )
    assert x.max() - x.min() >= 0.5 * signal.span


def test_pi_mean_abs_flatness_per_state(default_log):
    per_state = default_log[list(PAPER.flatness_names)].abs().mean()
    print("PI mean |flatness| per state:", per_state.round(3).to_dict())
    assert ((per_state >= 0.8) & (per_state <= 2.5)).all()


def test_actuators_rarely_sit_at_a_bound(default_log):
    for s in PAPER.actuators:
        x = default_log[s.name].to_numpy(np.float64)
        at_bound = np.mean((x <= s.low + 1e-4 * s.span) | (x >= s.high - 1e-4 * s.span))
        print(f"{s.name} at a bound {at_bound:.2%} of the time")
        assert at_bound < 0.05, f"{s.name} at a bound {at_bound:.1%} of the time"


# -------------------------------------------------------------------------------- headroom
def _rollout(policy_fn, batch=50, steps=1000, seed=0, target=None):
    env = MillEnv(batch, coil_length=steps, seed=seed, target=target)
    with torch.no_grad():
        td = TransformedEnv(env, InitTracker()).rollout(
            steps, policy_fn(env), break_when_any_done=False
        )
    return -td["next", "reward"].mean().item()


def test_true_model_controller_beats_pi_by_15_percent():
    """Same coils and disturbances (common random numbers): PI vs one-step MPC on the truth,
    both regulating to the same target (zero, and Table 1's curve), so the gain is control
    quality (deadbands, lags, mismatch, couplings), not a different target."""
    pi = _rollout(lambda env: PIController(batch_size=50, seed=1))
    quiet = PIParams(operator_rate_per_s=0.0, dither_frac=0.0)
    pi_quiet = _rollout(lambda env: PIController(quiet, batch_size=50, seed=1))
    mpc = _rollout(lambda env: OneStepMPC(env))
    curve = list(schema.TABLE1_TARGET)
    pi_curve = _rollout(lambda env: PIController(batch_size=50, seed=1, target=curve), target=curve)
    mpc_curve = _rollout(lambda env: OneStepMPC(env, target=curve), target=curve)
    gain, gain_quiet, gain_curve = 1 - mpc / pi, 1 - mpc / pi_quiet, 1 - mpc_curve / pi_curve
    print(
        f"\nmean |flatness - target|: PI {pi:.3f}, PI without operators/dither {pi_quiet:.3f}, "
        f"oracle {mpc:.3f} -> {gain:.1%} lower than PI, {gain_quiet:.1%} than quiet PI; "
        f"at Table 1's target curve PI {pi_curve:.3f}, MPC {mpc_curve:.3f} ({gain_curve:.1%})"
    )
    assert gain >= 0.15
    assert gain_quiet >= 0.15
    assert gain_curve >= 0.15


def test_pi_beats_open_loop():
    """PI must do real work: holding the presets leaves much more flatness error."""
    pi = _rollout(lambda env: PIController(batch_size=20, seed=1), batch=20, steps=500)
    frozen = PIParams(closed_loop_time_s=[1e9] * 4, operator_rate_per_s=0.0, dither_frac=0.0)
    hold = _rollout(lambda env: PIController(frozen, batch_size=20, seed=1), batch=20, steps=500)
    print(f"\nmean |flatness|: PI {pi:.3f}, presets held {hold:.3f}")
    assert pi < 0.8 * hold


# --------------------------------------------------------------------------------- physics
def _quiet_mill() -> MillParams:
    zero4 = [0.0] * 4
    return MillParams(
        incoming_mean=zero4,
        incoming_coil_sd=zero4,
        incoming_drift_sd=zero4,
        thermal_crown=zero4,
        vibration_sd=zero4,
        broadband_sd=zero4,
        head_mean=zero4,
        head_sd=zero4,
        step_rate_per_s=0.0,
        sensor_noise_sd=0.0,
        hardness_sd=0.0,
        initial_actuator_sd_frac=0.0,
    )


@pytest.mark.parametrize("actuator", PAPER.action_names)
def test_influence_signs(actuator):
    plant = MillPlant(_quiet_mill(), batch_size=1, seed=0)
    plant.reset()
    setpoint = plant.a_ref.expand(1, 4).clone()
    for _ in range(20):
        before = plant.step(setpoint)
    j = PAPER.action_names.index(actuator)
    setpoint[0, j] += 0.1 * (plant.high[j] - plant.low[j])
    for _ in range(40):
        after = plant.step(setpoint)
    d = (after - before)[0]
    measures = {
        "edge - quarter": ((d[0] + d[3]) - (d[1] + d[2])).item() / 2,
        "operator - drive": (d[3] - d[0]).item(),
    }
    for measure, sign in INFLUENCE_SIGNS[actuator].items():
        print(f"{actuator} +10% range: {measure} changes by {measures[measure]:+.3f} I")
        assert np.sign(measures[measure]) == sign and abs(measures[measure]) > 0.5


def test_saturation_and_rate_limit():
    plant = MillPlant(MillParams(), batch_size=4, seed=0)
    plant.reset()
    rate = torch.tensor(plant.stand.rate_limits) * plant.dt
    for target in (1e9, -1e9):
        for _ in range(300):
            before = plant.position.clone()
            plant.step(torch.full((4, 4), target))
            assert ((plant.position - before).abs() <= rate + 1e-4 * rate).all()
            assert (plant.position >= plant.low).all() and (plant.position <= plant.high).all()
        bound = plant.high if target > 0 else plant.low
        span = plant.high - plant.low
        assert ((plant.position - bound).abs() <= 1e-5 * span).all()


def test_measurement_delay():
    p = _quiet_mill()
    plant = MillPlant(p, batch_size=1, seed=0)
    plant.reset()
    setpoint = plant.a_ref.expand(1, 4).clone()
    base = plant.step(setpoint)
    setpoint[0, 1] = plant.high[1]
    seen = [plant.step(setpoint) for _ in range(p.measurement_delay_steps + 1)]
    for y in seen[:-1]:  # nothing reaches the sensors before the delay has passed
        assert torch.allclose(y, base)
    assert not torch.allclose(seen[-1], base)


@pytest.mark.parametrize("seed", [0, 11])
def test_the_log_rolls_the_plant_exactly_as_mill_env_does(seed):
    # simulate_log rolls MillPlant directly (the plant's floor needs no environment): the
    # same observations and setpoints as MillEnv under InitTracker, to the bit
    n, steps = 3, 150
    env = TransformedEnv(MillEnv(n, MillParams(), steps, mdp="markov", seed=seed), InitTracker())
    td = env.rollout(steps, PIController(None, n, 0.2, seed=seed + 1), break_when_any_done=False)
    plant = MillPlant(MillParams(), batch_size=n, seed=seed)
    obs, act = roll_coils(plant, PIController(None, n, 0.2, seed=seed + 1), steps)
    assert torch.equal(td["observation"], obs)
    assert torch.equal(td["action"], act)


def test_same_seed_same_log_other_seed_other_log():
    a = simulate_log(num_coils=3, coil_length=50, seed=7)
    b = simulate_log(num_coils=3, coil_length=50, seed=7)
    c = simulate_log(num_coils=3, coil_length=50, seed=8)
    pd.testing.assert_frame_equal(a, b)
    assert not np.allclose(a["flatness_1"], c["flatness_1"])


def test_common_random_numbers_across_controllers():
    """The plant's disturbances do not depend on the actions taken."""
    dist = []
    for policy in ("pi", "mpc"):
        env = MillEnv(3, coil_length=30, seed=5)
        pol = PIController(batch_size=3, seed=1) if policy == "pi" else OneStepMPC(env)
        tenv = TransformedEnv(env, InitTracker())
        seen = []
        td = tenv.reset()
        for _ in range(30):
            td = tenv.step(pol(td))
            seen.append(env.plant.disturbance().clone())
            td = td["next"]
        dist.append(torch.stack(seen))
    assert torch.equal(dist[0], dist[1])


# ------------------------------------------------------------------------------- env / PI
@pytest.mark.parametrize("mdp", ["paper", "markov"])
def test_check_env_specs(mdp):
    check_env_specs(MillEnv(batch_size=5, coil_length=20, mdp=mdp, seed=0))


def test_env_truncates_coils_and_never_terminates():
    env = TransformedEnv(MillEnv(batch_size=3, coil_length=7, seed=0), InitTracker())
    pi = PIController(batch_size=3, seed=0)
    td = env.rollout(21, pi, break_when_any_done=False)
    truncated = td["next", "truncated"].squeeze(-1)
    assert not td["next", "terminated"].any()
    assert torch.equal(td["next", "done"], td["next", "truncated"])
    expected = torch.zeros(21, dtype=torch.bool)
    expected[6::7] = True
    assert torch.equal(truncated, expected.expand(3, 21))
    # a new coil starts after each truncation and the PI sees it through is_init
    assert td["is_init"].squeeze(-1)[:, ::7].all() and td["is_init"].sum() == 9
    r = td["next", "reward"].squeeze(-1)
    err = td["next", "observation"] - torch.tensor(PAPER.target)
    assert torch.allclose(r, -err.abs().mean(-1))
    curve = MillEnv(batch_size=3, coil_length=7, seed=0, target=list(schema.TABLE1_TARGET))
    out = curve.step(curve.reset().set("action", curve.plant.position.clone()))
    err = out["next", "observation"] - torch.tensor(schema.TABLE1_TARGET)
    assert torch.allclose(out["next", "reward"], -err.abs().mean(-1, True))


def test_pi_actions_inside_bounds_and_antiwindup():
    params = PIParams(operator_rate_per_s=0.0, dither_frac=0.0, start_delay_s=0.0)
    pi = PIController(params, batch_size=1, seed=0)
    low, high = PAPER.action_bounds()
    wr = PAPER.action_names.index("wr_bending_kN")
    # a huge edge wave asks for more work-roll bending than the mill has
    edge_wave = torch.tensor([[20.0, -5.0, -5.0, 20.0]])
    for t in range(200):
        a = pi.control(edge_wave, torch.tensor([t == 0]))
        assert (a >= low).all() and (a <= high).all()
    assert a[0, wr] == high[wr]
    assert pi.integrator[0, wr] <= high[wr]
    # the error reverses: without windup the setpoint leaves the limit at once
    centre_buckle = torch.tensor([[-20.0, 5.0, 5.0, -20.0]])
    a = pi.control(centre_buckle, torch.tensor([False]))
    assert a[0, wr] < high[wr] - 1.0


def test_the_integrator_stops_where_the_setpoint_reaches_the_limit():
    """Clamping anti-windup: saturated, the integrator holds the value that puts the setpoint
    at the limit (integrator + proportional + feedforward = bound), not the bound itself, so
    that once the error is gone the setpoint is the integrator's, well inside the range."""
    params = PIParams(operator_rate_per_s=0.0, dither_frac=0.0, start_delay_s=0.0)
    pi = PIController(params, batch_size=1, seed=0)
    low, high = PAPER.action_bounds()
    bending = [PAPER.action_names.index(n) for n in ("wr_bending_kN", "ir_bending_kN")]
    edge_wave = torch.tensor([[20.0, -5.0, -5.0, 20.0]])
    for t in range(200):
        a = pi.control(edge_wave, torch.tensor([t == 0]))
    assert torch.equal(a[0, bending], high[bending])  # both bending loops saturated
    assert (pi.integrator[0, bending] < high[bending] - 5.0).all(), pi.integrator
    # flatness on the PI's target: no error, no proportional part
    on_target = torch.linalg.solve(pi.sensor_inverse, pi.target)[None]
    a = pi.control(on_target, torch.tensor([False]))
    assert (a[0, bending] < high[bending] - 5.0).all(), a


def test_pi_needs_is_init_after_first_call():
    pi = PIController(batch_size=2, seed=0)
    y = torch.zeros(2, 4)
    pi.control(y)  # first call: every row starts a coil
    with pytest.raises(KeyError, match="InitTracker"):
        pi.control(y)


# ------------------------------------------------------------------------------ bad config
@pytest.mark.parametrize(
    ("values", "message"),
    [
        ({"sensor_noise_sd": -0.1}, "data.mill.sensor_noise_sd is a noise level"),
        ({"vibration_sd": [0.1, -0.1, 0.1, 0.1]}, "data.mill.vibration_sd is a noise level"),
        ({"actuator_time_constant_s": [0.3, 0, 0.6, 0.5]}, "actuator_time_constant_s must be > 0"),
        ({"measurement_delay_steps": -1}, "data.mill.measurement_delay_steps must be an integer"),
        ({"width_range_mm": [1400, 1000]}, "data.mill.width_range_mm must be"),
        ({"eff_wr": [0, 1]}, "data.mill.eff_wr must be a list of 4"),
        ({"no_such_thing": 1}, r"data.mill: unknown parameter\(s\) \['no_such_thing'\]"),
    ],
)
def test_bad_mill_params_name_the_key(values, message):
    with pytest.raises(ConfigError, match=message):
        MillParams.from_dict(values, "data.mill")


def test_the_simulator_is_a_twin_only_of_a_stand_it_can_be():
    """The plant reads at least four zones that tell its four shape components apart and
    has the four actuators by name; another stand is refused naming the key, before any
    rolling."""
    d = PAPER.to_dict()
    d["zones"]["flatness_2"]["position"] = d["zones"]["flatness_1"]["position"]
    with pytest.raises(ConfigError, match=r"stand.zones: the positions .* cannot tell"):
        MillPlant(stand=Stand.from_dict(d))
    d = PAPER.to_dict()
    d["actuators"]["skew_mm"] = d["actuators"].pop("roll_tilt_mm")
    with pytest.raises(ConfigError, match=r"stand.actuators.skew_mm: the simulator has no"):
        PIController(stand=Stand.from_dict(d))
    d = PAPER.to_dict()
    d["actuators"].pop("rolling_force_kN")
    with pytest.raises(ConfigError, match=r"stand: the simulator needs the rolling force"):
        MillPlant(stand=Stand.from_dict(d))
    d = shipped("agc").to_dict()
    d["disturbances"]["rolling_force_kN"].pop("reference")
    with pytest.raises(ConfigError, match=r"disturbances.rolling_force_kN: .* reference"):
        MillPlant(stand=Stand.from_dict(d))
    with pytest.raises(ConfigError, match=r"stand.zones: the simulator reads at least four"):
        MillPlant(stand=_wider([-0.9, 0.0, 0.9]))
    with pytest.raises(ConfigError, match=r"stand.zones: the positions .* cannot tell"):
        MillPlant(stand=_wider([-0.9, -0.9, 0.3, 0.3, 0.9, 0.9]))  # three places, six zones


@pytest.mark.parametrize(
    ("values", "message"),
    [
        ({"dither_frac": -0.01}, "data.controller.dither_frac is a noise level"),
        ({"loops": {"wr_bending_kN": "quartic", "ir_bending_kN": "quartic"}}, "assigns one"),
        ({"loops": {"wr_bending_kN": "twist"}}, "unknown component 'twist'"),
        ({"loops": {"rolling_force_kN": "tilt"}}, "nominal efficiency is 0"),
        ({"operator_duration_s": [5, 1]}, "operator_duration_s must be"),
        ({"closed_loop_time_s": [2, 2, -3, 2]}, "closed_loop_time_s must be > 0"),
    ],
)
def test_bad_pi_params_name_the_key(values, message):
    with pytest.raises(ConfigError, match=message):
        PIParams.from_dict(values, "data.controller")


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"num_coils": 0}, "data.num_coils must be an integer >= 1"),
        ({"coil_length": 1}, "data.coil_length must be an integer >= 2"),
        ({"batch_coils": 0}, "data.batch_coils must be an integer >= 1"),
    ],
)
def test_bad_simulation_sizes(kwargs, message):
    with pytest.raises(ConfigError, match=message):
        simulate_log(**{"num_coils": 2, "coil_length": 5, **kwargs})


# ------------------------------------------------------------------------- family of mills
def test_a_family_mill_is_drawn_inside_its_ranges_around_the_nominal_one():
    """Over 200 seeds: every efficiency entry keeps its sign and its zeros and moves by a
    factor inside [0.6, 1.6] (both ends reached), dead times 1-4 all occur, the dither and
    the time constants stay in range, the PI keeps its nominal tuning; a seed is one mill."""
    from flatness.plant.family import EFFICIENCIES, FamilyParams, draw_mill

    nominal, pi = MillParams(), PIParams()
    factors, delays, dithers = [], set(), []
    for seed in range(200):
        mill, drawn_pi, drawn = draw_mill(nominal, pi, FamilyParams(seed=seed))
        for name in EFFICIENCIES:
            new, old = np.array(getattr(mill, name)), np.array(getattr(nominal, name))
            assert (new[old == 0] == 0).all() and (np.sign(new) == np.sign(old)).all()
            factors += (new[old != 0] / old[old != 0]).tolist()
        tau = np.array(mill.actuator_time_constant_s) / nominal.actuator_time_constant_s
        assert ((tau >= 0.5 - 1e-9) & (tau <= 2.0 + 1e-9)).all()
        delays.add(mill.measurement_delay_steps)
        dithers.append(drawn_pi.dither_frac)
        lo, hi = mill.width_range_mm
        assert 800 <= lo <= 1100 and 1250 <= hi <= 1700
        assert drawn_pi.nominal_eff_wr == pi.nominal_eff_wr  # tuned on its nominal model
        assert drawn["seed"] == seed and drawn["delay_steps"] == mill.measurement_delay_steps
    factors = np.array(factors)
    assert factors.min() >= 0.6 - 1e-9 and factors.max() <= 1.6 + 1e-9
    assert factors.min() < 0.65 and factors.max() > 1.5  # the range is used, not a corner
    assert delays == {1, 2, 3, 4}
    assert 0.001 <= min(dithers) and max(dithers) <= 0.01 and max(dithers) / min(dithers) > 5
    again = draw_mill(nominal, pi, FamilyParams(seed=7))
    assert again[0] == draw_mill(nominal, pi, FamilyParams(seed=7))[0]
    assert again[0] != draw_mill(nominal, pi, FamilyParams(seed=8))[0]
    # no seed: the nominal mill and PI, untouched
    assert draw_mill(nominal, pi, FamilyParams()) == (nominal, pi, None)


def test_a_family_mill_builds_its_own_dataset_and_the_nominal_key_is_unchanged(tmp_path):
    """data.family.seed simulates the drawn mill (its draws in meta.json); without a seed
    the dataset's cache key is the one it had before the family existed, and the factory
    part's the one it had before the commissioned part existed."""
    from omegaconf import OmegaConf

    from flatness.cache import config_hash
    from flatness.cli.compose import build, compose_config
    from flatness.data.build import dataset_request
    from flatness.plant.family import FamilyParams

    def request_of(cfg):
        plain = OmegaConf.to_container(cfg, resolve=True)
        return dataset_request(plain["data"], plain["mdp"])

    small = ["data.num_coils=4", "data.coil_length=60"]
    cfg = compose_config(*small, cache_dir=tmp_path)
    request = request_of(cfg)
    before = {k: v for k, v in request.data.items() if k != "family"}
    assert request.identity(None)["data"] == before and request.family is None
    nominal = build(cfg)[1]
    drawn = build(compose_config(*small, "data.family.seed=1001", cache_dir=tmp_path))[1]
    assert drawn["source"]["family"]["seed"] == 1001 and "family" not in nominal["source"]
    assert drawn["source"]["config_key"] != nominal["source"]["config_key"]
    assert drawn["summary"] != nominal["summary"]
    # the commissioned part: its own key and draws; the factory part's key ignores its ranges
    mill = [*small, "data.family.seed=5"]
    well = build(compose_config(*mill, "data.family.controller=commissioned", cache_dir=tmp_path))
    factory = compose_config(*mill, cache_dir=tmp_path)
    key = config_hash(request_of(factory).identity(None))
    kept = request_of(factory).identity(None)["data"]["family"]
    assert "controller" not in kept and not any(k.startswith("commissioned_") for k in kept)
    assert well[1]["source"]["family"]["controller"] == "commissioned"
    assert well[1]["source"]["config_key"] != key
    ignored = compose_config(
        *mill, "data.family.commissioned_deadband=[0.3,0.4]", cache_dir=tmp_path
    )
    assert config_hash(request_of(ignored).identity(None)) == key
    for override, key in (
        ("data.family.seed=-1", "data.family.seed"),
        ("data.family.efficiency=[1.6,0.6]", "data.family.efficiency"),
        ("data.family.width_low_mm=[800.0,1300.0]", "data.family.width_low_mm"),
        ("data.family.controller=retuned", "data.family.controller"),
        ("data.family.commissioned_deadband=[0.5,1.5]", "data.family.commissioned_deadband"),
        ("data.family.commissioned_closed_loop=[0.5,2.0]", "data.family.commissioned_closed_loop"),
        ("data.family.commissioned_efficiency=[1.2,1.5]", "data.family.commissioned_efficiency"),
    ):
        with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
            request_of(compose_config(*small, override, cache_dir=tmp_path))
    assert FamilyParams.from_dict({"seed": 3}, "data.family").seed == 3


# the PIParams fields the factory part draws: the logging, never the tuning
_LOGGING = ("dither_frac", "operator_rate_per_s")


def test_the_factory_pi_is_tuned_on_its_nominal_model_not_on_the_drawn_mill():
    """In the factory part the drawn PI is the given one but for its logging: its setup
    model (efficiencies, time constants, dead time), deadbands and loop speeds stay the
    given controller's, while the mills' true values move away from them."""
    import dataclasses

    from flatness.plant.family import FamilyParams, draw_mill

    nominal, pi = MillParams(), PIParams()
    delay_differs = eff_differs = tau_differs = 0
    for seed in range(40):
        mill, drawn_pi, _ = draw_mill(nominal, pi, FamilyParams(seed=seed))
        for f in dataclasses.fields(PIParams):
            if f.name not in _LOGGING:
                assert getattr(drawn_pi, f.name) == getattr(pi, f.name), (seed, f.name)
        delay_differs += mill.measurement_delay_steps != drawn_pi.nominal_delay_steps
        eff_differs += mill.eff_wr[1] != pi.nominal_eff_wr[1]
        tau_differs += mill.actuator_time_constant_s != drawn_pi.nominal_time_constant_s
    # the check above could fail: the mills' true values are not the PI's nominal ones
    assert delay_differs > 20 and eff_differs == tau_differs == 40


def test_the_key_leaves_the_factory_draws_as_they_were():
    """``controller=factory`` is the default; ``commissioned`` draws the same mill and
    logging, from a stream of its own: the factory stream ends in the same state."""
    from flatness.plant import family as fam

    made = []

    def recording(*args, **kwargs):
        made.append(np.random.Generator(np.random.PCG64(*args, **kwargs)))
        return made[-1]

    nominal, pi = MillParams(), PIParams()
    for seed in (0, 5, 999, 1000, 1003):
        plain = fam.draw_mill(nominal, pi, fam.FamilyParams(seed=seed))
        factory = fam.draw_mill(nominal, pi, fam.FamilyParams(seed=seed, controller="factory"))
        assert plain == factory and factory[2]["controller"] == "factory"
        made.clear()
        with pytest.MonkeyPatch.context() as mp:
            mp.setattr(fam.np.random, "default_rng", recording)
            fam.draw_mill(nominal, pi, fam.FamilyParams(seed=seed))
            well = fam.draw_mill(
                nominal, pi, fam.FamilyParams(seed=seed, controller="commissioned")
            )
        assert len(made) == 3  # one stream for the factory part, two for the commissioned
        assert made[0].bit_generator.state == made[1].bit_generator.state
        assert well[0] == factory[0]
        for name in _LOGGING:
            assert getattr(well[1], name) == getattr(factory[1], name)
        assert {k: well[2][k] for k in factory[2] if k != "controller"} == {
            k: v for k, v in factory[2].items() if k != "controller"
        }
        assert well[2]["controller"] == "commissioned"


def test_the_commissioned_pi_is_tuned_near_the_drawn_mill():
    """Over 100 seeds: the setup model is the drawn mill's truth within the stated ranges
    (each efficiency entry, zeros kept, and each time constant within x0.9 - x1.1; the dead
    time itself), the deadbands x0.25 - x0.5 and the loops' lambdas x0.4 - x0.7 of the
    given controller's; the draws name the part and the factors."""
    from flatness.plant.family import EFFICIENCIES, FamilyParams, draw_mill

    nominal, pi = MillParams(), PIParams()
    ratios, deadbands, lambdas = [], [], []
    for seed in range(100):
        mill, well, drawn = draw_mill(
            nominal, pi, FamilyParams(seed=seed, controller="commissioned")
        )
        for name in EFFICIENCIES:
            true, model = np.array(getattr(mill, name)), np.array(getattr(well, f"nominal_{name}"))
            assert (model[true == 0] == 0).all()
            ratios += (model[true != 0] / true[true != 0]).tolist()
        ratios += (np.array(well.nominal_time_constant_s) / mill.actuator_time_constant_s).tolist()
        assert well.nominal_delay_steps == mill.measurement_delay_steps
        deadbands.append(np.array(well.deadband) / pi.deadband)
        lambdas.append(np.array(well.closed_loop_time_s) / pi.closed_loop_time_s)
        assert drawn["controller"] == "commissioned"
        assert drawn["commissioned_deadband_factor"] == pytest.approx(deadbands[-1][0], abs=1e-4)
    ratios, deadbands, lambdas = np.array(ratios), np.array(deadbands), np.array(lambdas)
    assert 0.9 - 1e-9 <= ratios.min() < 0.92 and 1.08 < ratios.max() <= 1.1 + 1e-9
    assert np.allclose(deadbands, deadbands[:, :1]) and np.allclose(lambdas, lambdas[:, :1])
    assert 0.25 - 1e-9 <= deadbands.min() and deadbands.max() <= 0.5 + 1e-9
    assert 0.4 - 1e-9 <= lambdas.min() and lambdas.max() <= 0.7 + 1e-9


@pytest.mark.parametrize("seed", [0, 1])  # tuning seeds (< SCORED_FROM)
def test_a_commissioned_pi_rolls_its_mill_flatter_than_the_factory_pi(seed):
    """On the same drawn mill, the commissioned PI's setpoints are finite, inside the
    bounds and move no more than a few % of their range per sample, and its mean
    |flatness| past the head end is below the factory PI's at every sensor."""
    from flatness.plant.family import SCORED_FROM, FamilyParams, draw_mill

    assert seed < SCORED_FROM
    low, high = (b.numpy() for b in PAPER.action_bounds())
    mean = {}
    for part in ("factory", "commissioned"):
        mill, pi, _ = draw_mill(MillParams(), PIParams(), FamilyParams(seed=seed, controller=part))
        log = simulate_log(num_coils=4, coil_length=300, seed=seed, mill=mill, controller=pi)
        setpoints = log[list(PAPER.action_names)].to_numpy()
        assert np.isfinite(setpoints).all()
        assert ((setpoints >= low - 1e-4) & (setpoints <= high + 1e-4)).all()
        moves = np.abs(np.diff(setpoints.reshape(4, 300, 4), axis=1)) / (high - low)
        assert moves.mean() < 0.03
        steady = log[log["step"] >= 50]
        mean[part] = steady[list(PAPER.flatness_names)].abs().mean().to_numpy()
    assert (mean["commissioned"] < mean["factory"]).all(), mean


def _wider(positions) -> Stand:
    """The paper's stand with its zones at ``positions`` (the same ranges and target)."""
    d = PAPER.to_dict()
    zone = dict(d["zones"]["flatness_1"], low=-25.0, high=25.0)
    d["zones"] = {f"zone_{i}": dict(zone, position=x) for i, x in enumerate(positions)}
    d["target"] = [0.0] * len(positions)
    return Stand.from_dict(d)


def test_a_wider_shapemeter_s_twin_reads_the_same_strip():
    """The twin of a stand with more zones rolls the same strip as the four-zone one: under
    the same setpoints and seed its first four shape components are the four-zone twin's,
    and without noise or finer components it reads at the paper's positions what the paper's
    twin reads; the components beyond the quartic, drawn, are what the other zones add."""
    positions = [-0.9, -0.75, -0.6, -0.2, 0.2, 0.6, 0.75, 0.9]
    at_paper = [positions.index(x) for x in PAPER.positions]
    wide = _wider(positions)
    quiet = MillParams(sensor_noise_sd=0.0, higher_order_sd=0.0, higher_order_drift_sd=0.0)
    four, eight = MillPlant(quiet, 3, PAPER, seed=5), MillPlant(quiet, 3, wide, seed=5)
    assert four.order == 4 and eight.order == 8
    low, high = PAPER.action_bounds()
    g = torch.Generator().manual_seed(2)
    y4, y8 = four.reset(), eight.reset()
    for _ in range(40):
        sp = low + (high - low) * torch.rand(3, 4, generator=g)
        y4, y8 = four.step(sp), eight.step(sp)
        assert torch.allclose(eight.profile_buffer[..., :4], four.profile_buffer, atol=1e-5)
        assert torch.allclose(y8[:, at_paper], y4, atol=1e-4)
    finer = MillPlant(MillParams(sensor_noise_sd=0.0), 3, wide, seed=5)
    finer.reset()
    for _ in range(5):
        y = finer.step(low + (high - low) * torch.rand(3, 4, generator=g))
    c = finer.profile_buffer[-1]  # what the shapemeter sees now
    assert c[:, 4:].abs().min() > 0  # the finer components are there
    assert torch.allclose(y, c @ finer.sensor_matrix.T, atol=1e-4)
    assert torch.allclose(finer.sensor_matrix[:, :4], legendre_basis(torch.tensor(positions)))
