"""The steady-rolling protocol and its yardsticks on the true plant (issue: an honest
comparison with the PI), checked with numbers."""

from __future__ import annotations

import pytest
import torch
from torchrl.envs import InitTracker, TransformedEnv

from flatness import schema
from flatness.cli.compose import compose_config
from flatness.cli.config import run_settings
from flatness.controllers.handover import Handover
from flatness.controllers.pi import PIController, PIParams, quiet_pi_params, retuned_pi_params
from flatness.envs import MillEnv, PNNEnv, steady_states, steady_windows
from flatness.evaluation import (
    compare_with_pi,
    factory_pi,
    plant_baselines,
    steady_comparison,
)
from flatness.models.pnn import PNNEnsemble, PNNParams
from flatness.plant import MillParams
from flatness.schema import ConfigError
from flatness.stand import paper

EPISODES, START, HORIZON = 64, 50, 250


@pytest.fixture(scope="module")
def plant_steady():
    """Steady rolling on the true plant: the factory PI as a 'policy' (a second copy that
    continues the head-end PI, i.e. the PI itself) and every yardstick."""
    mill = MillParams()
    baselines = plant_baselines(PIParams(), mill, 1000, 0.2, None)
    baselines["pi_again"] = None  # the factory PI as it ran, a second time

    def make_env(seed):
        return MillEnv(EPISODES, mill, coil_length=START + HORIZON, seed=seed)

    hold = baselines["hold"]
    return steady_comparison(make_env, hold(None), START, HORIZON, 1000, 1000, baselines=baselines)


def test_pi_against_itself_is_exactly_zero_in_steady_rolling(plant_steady):
    result, _ = plant_steady
    again = result["baselines"]["pi_again"]
    assert again["mean_abs"] == result["pi"]["mean_abs"]
    assert again["mean_abs_change_pct"] == [0.0] * 4


def test_the_yardsticks_are_ordered_in_every_state(plant_steady):
    result, _ = plant_steady
    pi = result["pi"]["mean_abs"]
    b = result["baselines"]
    print("\nsteady rolling, mean |flatness - target| per state:")
    for name in ("pi_quiet", "pi_retuned", "oracle", "hold"):
        print(
            f"  {name:10s}",
            [round(v, 3) for v in b[name]["mean_abs"]],
            [f"{c:+.1f} %" for c in b[name]["mean_abs_change_pct"]],
        )
    print("  PI        ", [round(v, 3) for v in pi])
    for i in range(4):
        assert b["hold"]["mean_abs"][i] > pi[i]  # doing nothing is worse than the PI
        assert b["oracle"]["mean_abs_change_pct"][i] <= -15.0  # nominal mill: >= 15 %
        assert b["oracle"]["mean_abs"][i] < b["pi_retuned"]["mean_abs"][i] < pi[i]
    # holding the setpoints as the 'policy': it closes a negative share of the gap
    assert all(g < 0 for g in result["gap_closed"])
    assert result["steps"] == [START, START + HORIZON] and result["horizon"] == HORIZON


def test_the_steady_window_has_no_head_end_sample(plant_steady):
    _, traces = plant_steady
    assert traces["pi_flatness"].shape == (EPISODES, HORIZON, 4)
    hold = round(PIParams().start_delay_s / MillParams().sample_period_s)
    assert START >= hold
    with pytest.raises(ConfigError, match="eval.steady_start=10 is inside the head end"):
        run_settings(compose_config("eval.steady_start=10"))
    with pytest.raises(ConfigError, match=r"eval.steady_start \+ eval.steady_horizon = 50 \+ 990"):
        run_settings(compose_config("eval.steady_horizon=990"))


def test_a_warm_started_pi_takes_over_without_a_bump():
    b = 16
    env = TransformedEnv(MillEnv(b, coil_length=300, seed=3), InitTracker())
    running = PIController(batch_size=b, seed=4)
    td = env.rollout(80, running, break_when_any_done=False)
    setpoints = td["action"][:, -1]
    flatness = td["next", "observation"][:, -1]
    span = running.span
    dither = PIParams().dither_frac  # sd of the logged dither / range
    for params, tol in ((PIParams(), 4.5), (quiet_pi_params(PIParams()), 2.0)):
        fresh = PIController(params, batch_size=b, seed=9)
        fresh.warm_start(setpoints)
        first = fresh.control(flatness, torch.zeros(b, dtype=torch.bool))
        # within the logged dither (its own, 4.5 sd; the quiet PI: one integration step
        # and the rolling force's wander, within 2 sd of it) plus 0.2 % of the range
        bump = (first - setpoints).abs() / span
        assert (bump <= tol * dither + 2e-3).all(), bump.max()
        assert not fresh.manual.any()  # in automatic


def test_retuned_pi_is_documented_and_quiet_pi_has_no_operators():
    retuned = retuned_pi_params(PIParams(), MillParams())
    assert retuned.nominal_eff_wr == MillParams().eff_wr and retuned.operator_rate_per_s == 0
    assert retuned.deadband == [d / 2 for d in PIParams().deadband]
    quiet = quiet_pi_params(PIParams())
    assert quiet.operator_rate_per_s == 0 and quiet.dither_frac == 0


def test_steady_states_in_a_learned_model_start_mid_coil_and_pi_against_itself_is_zero():
    from tensordict import TensorDict

    n = 400
    step = torch.arange(n) % 200
    td = TensorDict(
        {
            "observation": torch.randn(n, 4),
            "action": torch.tensor([7250.0, 85, 128, 0.08]).expand(n, 4).clone(),
            "step": step,
            "coil_id": torch.arange(n) // 200,
        },
        [n],
    )
    meta = {"split_ranges": {"train": [0, 0], "val": [0, 0], "test": [0, n]}}
    obs, sp = steady_states(td, meta, "test", 50, 100)
    # starts after the head end with a whole logged window of 100 transitions ahead
    starts = (step >= 50) & (step <= 100)
    assert len(obs) == 2 * 51 and torch.equal(obs, td["observation"][starts])
    assert len(steady_states(td, meta, "test", 50, 150)[0]) == 2
    with pytest.raises(ConfigError, match="no test coil has that many samples without a gap"):
        steady_states(td, meta, "test", 50, 151)
    gap = td.clone()
    gap["step"][120:] += 5  # a gap inside coil 0: no window may cross it
    rows = steady_windows(gap, meta, "test", 50, 30)
    assert not ((rows < 120) & (rows + 29 >= 120)).any()
    model = PNNEnsemble(4, 4, PNNParams(ensemble_size=3, num_elites=2, hidden_sizes=[16]))
    low, high = torch.tensor([7056.0, 65, 77, -0.01]), torch.tensor([7448.0, 104, 180, 0.18])

    def make_env(seed):
        return PNNEnv(model, obs, (low, high), batch_size=8, horizon=40, seed=seed)

    def logged(env):
        return sp[env.drawn]

    same = PIController(batch_size=8, seed=7)
    result, traces = steady_comparison(make_env, same, 0, 40, 7, 3, setpoints=logged)
    assert result["mean_abs_change_pct"] == [0.0] * 4
    assert torch.equal(traces["policy_flatness"], traces["pi_flatness"])
    # the PI took over from the logged setpoints (no bump beyond the dither)
    first = traces["pi_action"][:, 0]
    assert ((first - sp[0]).abs() / (high - low) <= 4.5 * PIParams().dither_frac + 2e-3).all()


def test_handover_keeps_the_warmup_until_the_start():
    calls = []

    class Probe(torch.nn.Module):
        def __init__(self, name):
            super().__init__()
            self.name, self.setpoint = name, torch.zeros(2, 4)

        def forward(self, td):
            calls.append(self.name)
            td.set("action", torch.zeros(2, 4))
            return td

    from tensordict import TensorDict

    h = Handover(Probe("warm"), Probe("ctrl"), 3)
    for _ in range(5):
        h(
            TensorDict(
                {"observation": torch.zeros(2, 4), "is_init": torch.ones(2, 1, dtype=bool)}, [2]
            )
        )
    assert calls == ["warm", "warm", "warm", "ctrl", "ctrl"]


def test_the_logged_behaviour_is_scored_over_the_same_windows():
    from tensordict import TensorDict

    from flatness.evaluation import EvalParams, Evaluator

    n, coil_len = 600, 300
    step = torch.arange(n) % coil_len
    g = torch.Generator().manual_seed(0)
    obs = torch.randn(n, 4, generator=g)
    nxt = torch.randn(n, 4, generator=g)
    td = TensorDict(
        {
            "observation": obs,
            "action": torch.tensor([7250.0, 85, 128, 0.08]).expand(n, 4).clone(),
            ("next", "observation"): nxt,
            "step": step,
            "coil_id": torch.arange(n) // coil_len,
        },
        [n],
    )
    bounds = [(7056.0, 7448.0), (65.0, 104.0), (77.0, 180.0), (-0.01, 0.18)]
    names = ["rolling_force_kN", "wr_bending_kN", "ir_bending_kN", "roll_tilt_mm"]
    meta = {
        "split_ranges": {"train": [0, 0], "val": [0, 0], "test": [0, n]},
        "normalisation": {
            "action": {"low": [b[0] for b in bounds], "high": [b[1] for b in bounds]}
        },
        "stand": paper().with_bounds(dict(zip(names, bounds, strict=True))).to_dict(),
        "mdp": {"name": "paper", "action_kind": "absolute", "target": [0.5, 0.0, 0.0, -0.5]},
        "sample_period_s": 0.2,
    }
    model = PNNEnsemble(4, 4, PNNParams(ensemble_size=3, num_elites=2, hidden_sizes=[16]))
    ev = Evaluator(model, td, meta, EvalParams(final_episodes=8, steady_horizon=40))
    logged = ev.logged_behaviour(8, 1000)
    env = ev.pnn_env(8, 1000, steady=True)
    env.reset()
    rows = ev.steady_rows[env.drawn][:, None] + torch.arange(40)
    expected = (nxt[rows] - torch.tensor([0.5, 0.0, 0.0, -0.5])).abs().mean((0, 1))
    assert logged["mean_abs"] == pytest.approx(expected.tolist(), rel=1e-6)
    # the drawn starts are after the head end, each with its whole window in one coil
    assert (step[ev.steady_rows[env.drawn]] >= 50).all()
    assert (td["coil_id"][rows] == td["coil_id"][rows[:, :1]]).all()


def test_the_paper_protocol_at_the_old_curve_reproduces_the_numbers_from_before_zero():
    """``eval.protocol=paper`` is unchanged: at the target curve and the deadbands the mill
    ran before the default became zero (Table 1's curve, deadbands 0.6/0.4/0.3/2.0 I), the
    50-step comparison gives the numbers the code of commit 153c355 gave (measured there:
    the quiet PI as the policy, 16 episodes from coil starts, MillEnv seed 1000)."""
    old = PIParams(deadband=[0.6, 0.4, 0.3, 2.0])
    curve = list(schema.TABLE1_TARGET)

    def make(seed):
        return MillEnv(16, MillParams(), coil_length=1000, seed=seed, target=curve)

    policy = factory_pi(make(1000), 7, quiet_pi_params(old), 0.2, None)
    res, _ = compare_with_pi(make, policy, 50, pi_seed=1000, env_seed=1000, pi_params=old)
    expected_policy = [2.867624, 1.926924, 1.70889, 3.415477]
    expected_pi = [2.907473, 1.840673, 1.793842, 3.485165]
    assert res["policy"]["mean_abs"] == pytest.approx(expected_policy, abs=2e-6)
    assert res["pi"]["mean_abs"] == pytest.approx(expected_pi, abs=2e-6)
    assert res["pi"]["return"] == pytest.approx(-125.33942, abs=1e-4)


def test_the_rate_limited_policy_takes_over_from_the_setpoints_in_force():
    """As its export does from ``previous_action``: after ``warm_start`` the first move of a
    rate-limited policy is limited from the setpoints in force, not free."""
    from tensordict import TensorDict
    from tensordict.nn import TensorDictModule

    from flatness.controllers.handover import AsExported
    from flatness.models import physical_policy

    low, high = paper().action_bounds()
    rate = (high - low) * 0.01
    actor = TensorDictModule(
        lambda obs: torch.ones(obs.shape[0], 4), in_keys=["observation"], out_keys=["action"]
    )
    held = (low + high) / 2
    td = TensorDict({"observation": torch.zeros(3, 4)}, batch_size=[3])
    free = physical_policy(actor, low, high, max_rate=rate.tolist())
    assert torch.allclose(free(td.clone())["action"], high.expand(3, 4))  # nothing to limit from
    exported = AsExported(physical_policy(actor, low, high, max_rate=rate.tolist()))
    exported.warm_start(held.expand(3, 4))
    first = exported(td.clone())["action"]
    assert torch.allclose(first, (held + rate).expand(3, 4))
    second = exported(td.clone())["action"]
    assert torch.allclose(second, (held + 2 * rate).expand(3, 4))
