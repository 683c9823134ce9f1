"""The verdict from the log (flatness.evaluation.verdict) and what it rests on: its rules on
cases with known answers, the logging plan's scaling law, the identifiability of a log that
never moves one actuator (the one case where the log truly cannot identify a gain), and the
simple yardstick's tuning in the learned model."""

import pytest
import torch

from flatness.cli.compose import build_and_load, compose_config, evaluation_model_of
from flatness.controllers.pi import PIParams
from flatness.data.replay import split_view
from flatness.evaluation import EvalParams, Evaluator
from flatness.evaluation.steady import log_tuned_integral
from flatness.evaluation.verdict import (
    VerdictParams,
    logging_plan,
    simple_share,
    verdict,
    verdict_lines,
)
from flatness.models.dynamics import read_model_config
from flatness.schema import ConfigError

NAMES = ["rolling_force_kN", "wr_bending_kN", "ir_bending_kN", "roll_tilt_mm"]


def ident(spread, sd=(1.0, 0.1, 0.5, 0.001), coils=80):
    return {
        "actuators": NAMES,
        "gain_sensor": ["flatness_1", "flatness_1", "flatness_4", "flatness_1"],
        "gain_rel_sd": list(spread),
        "independent_sd": list(sd),
        "range": [400.0, 40.0, 1000.0, 0.2],
        "coils": coils,
    }


def steady(change=(-40.0, -50.0, -45.0, -30.0), upper=None, ood=None):
    upper = [c + 5 for c in change] if upper is None else upper
    return {
        "mean_abs_change_pct": list(change),
        "ci95": {"mean_abs_change_pct": [[c - 5, u] for c, u in zip(change, upper, strict=True)]},
        "ood_warning": ood,
    }


P = VerdictParams(margin_pct=0.0)  # the rules at zero margin; the margin has its own test


def test_a_determined_log_and_a_clear_win_is_recommended_without_a_plan():
    v = verdict(ident([0.05, 0.04, 0.08, 0.06]), steady(), P)
    assert v["verdict"] == "recommend" and v["text"] == "recommend"
    assert v["plan"] == [] and v["unidentified"] == []


def test_a_gain_the_log_does_not_identify_means_do_not_deploy_naming_it():
    # a clear win in the model does not outweigh an unidentified gain
    v = verdict(ident([0.05, 0.04, 0.51, 0.06]), steady(), P)
    assert v["verdict"] == "do not deploy"
    assert v["unidentified"] == ["ir_bending_kN -> flatness_4"]
    assert "the log does not identify ir_bending_kN -> flatness_4" in v["text"]
    assert [step["actuator"] for step in v["plan"]] == ["ir_bending_kN"]
    # an actuator that never moved (no spread at all) is not identified either
    v = verdict(ident([0.05, 0.04, None, 0.06]), steady(), P)
    assert v["verdict"] == "do not deploy" and v["unidentified"] == ["ir_bending_kN -> flatness_4"]


def test_a_loosely_determined_gain_or_an_interval_at_zero_means_detuning():
    # at the threshold the gain still counts as identified (loosely)
    v = verdict(ident([0.05, 0.04, 0.5, 0.06]), steady(), P)
    assert v["verdict"] == "recommend with detuning" and v["detune_rate"] == 0.5
    assert "ir_bending_kN is loosely determined (50 %)" in v["reason"]
    assert [step["actuator"] for step in v["plan"]] == ["ir_bending_kN"]
    assert verdict(ident([0.05, 0.04, 0.25, 0.06]), steady(), P)["verdict"] == "recommend"
    # all gains determined, but the model's interval of state 2 reaches zero
    v = verdict(ident([0.05] * 4), steady(upper=[-30, 0.0, -40, -20]), P)
    assert v["verdict"] == "recommend with detuning"
    assert "interval reaches zero in state 2" in v["reason"]
    assert any("--max-rate <half the logged rates>" in line for line in verdict_lines(v))
    v["detune_max_rate"] = [10.0, 1.175, 2.575, 0.00505]
    assert any("--max-rate 10 1.175 2.575 0.00505" in line for line in verdict_lines(v))


def test_an_interval_must_end_the_margin_below_zero_for_a_sure_gain():
    """``margin_pct``: the model's own error on the tuning mills. An interval ending 4 points
    below zero is sure under a 3-point margin and not under a 5-point one; at exactly the
    margin it is not sure either. The margin is a number of points, never negative."""
    upper = [-30, -4.0, -40, -20]
    for margin, sure in ((3.0, True), (4.0, False), (5.0, False)):
        v = verdict(ident([0.05] * 4), steady(upper=upper), VerdictParams(margin_pct=margin))
        assert (v["verdict"] == "recommend") is sure, (margin, v["text"])
        if not sure:
            assert (
                f"less than {margin:g} points (the model's error) below zero in state 2"
                in (v["reason"])
            )
    for bad in (-1.0, float("nan"), float("inf")):
        with pytest.raises(ConfigError, match="margin_pct"):
            VerdictParams.from_dict({"margin_pct": bad}, "eval.verdict")


def test_the_model_finding_no_gain_in_one_state_or_leaving_the_data_means_do_not_deploy():
    v = verdict(ident([0.05] * 4), steady(change=(-40, -50, 0.0, -30)), P)
    assert v["verdict"] == "do not deploy"
    assert "no better than the PI in state 3" in v["reason"]
    assert v["plan"] == []  # every gain determined to the plan's aim: no logging helps
    v = verdict(ident([0.05, 0.2, 0.05, 0.05]), steady(ood="WARNING: 9 % of its steps"), P)
    assert v["verdict"] == "do not deploy" and "leave the data" in v["reason"]
    assert [step["actuator"] for step in v["plan"]] == ["wr_bending_kN"]  # spread above 0.1


def test_the_logging_plan_scales_the_excitation_by_the_law_of_least_squares():
    root2 = 2**0.5  # a dither of level sd σ moves the setpoint by √2 σ per sample
    # spread 0.3 with independent moves of sd 0.5 kN: three times the moves on the same coils
    (step,) = logging_plan(ident([0.05, 0.05, 0.3, 0.05]), [2], P)
    assert step["sd"] == pytest.approx(1.5 / root2) and step["coils"] == 80
    assert step["frac"] == pytest.approx(1.5 / root2 / 1000)
    # twice the spread: twice the amplitude
    (twice,) = logging_plan(ident([0.05, 0.05, 0.6, 0.05]), [2], P)
    assert twice["sd"] == pytest.approx(2 * step["sd"]) and twice["coils"] == 80
    # beyond the largest dither (1 % of 40 kN = 0.4 kN) the rest comes from more coils:
    # 0.1 kN x 0.8 / 0.1 / √2 = 0.566 kN needed, 0.4 given -> (0.566 / 0.4)^2 = 2 x the coils
    (capped,) = logging_plan(ident([0.05, 0.8, 0.05, 0.05]), [1], P)
    assert capped["sd"] == pytest.approx(0.4) and capped["coils"] == 160
    # an actuator the log never moved: the largest dither on the log's coils, to check
    (never,) = logging_plan(ident([0.05, 0.05, None, 0.05], sd=(1, 0.1, 0.0, 0.001)), [2], P)
    assert never["sd"] == pytest.approx(10.0) and never["coils"] == 80


def test_the_plan_covers_every_gain_not_determined_and_says_when_none_needs_dither():
    v = verdict(ident([0.05, 0.3, 0.6, 0.15]), steady(), P)
    assert v["verdict"] == "do not deploy" and v["unidentified"] == ["ir_bending_kN -> flatness_4"]
    names = ["wr_bending_kN", "ir_bending_kN", "roll_tilt_mm"]
    assert [step["actuator"] for step in v["plan"]] == names
    v = verdict(ident([0.05] * 4), steady(upper=[-30, 0.0, -40, -20]), P)
    assert v["verdict"] == "recommend with detuning" and v["plan"] == []
    assert "no dither needed" in v["plan_note"]
    assert any("no dither needed" in line for line in verdict_lines(v))


def test_no_spread_or_no_interval_is_no_evidence():
    # one elite, or members without bootstrap: no spread, whatever the gains read
    v = verdict({**ident([0.0] * 4), "spread_measured": False}, steady(), P)
    assert v["verdict"] == "do not deploy" and "spread is not measured" in v["reason"]
    # no interval of the model's change: at best detuned
    plain = {"mean_abs_change_pct": [-40.0, -50.0, -45.0, -30.0], "ood_warning": None}
    v = verdict(ident([0.05] * 4), plain, P, "the mill's logged behaviour")
    assert v["verdict"] == "recommend with detuning" and "not known" in v["reason"]


def test_the_share_of_the_gain_the_simple_controller_gets():
    res = {
        "pi": {"mean_abs": [1.0, 1.0, 1.0, 1.0]},
        "policy": {"mean_abs": [0.5, 0.5, 1.2, 0.8]},
        "baselines": {"integral_log_tuned": {"mean_abs": [0.6, 0.4, 0.9, 1.0]}},
    }
    share = simple_share(res)
    assert share[:2] == pytest.approx([0.8, 1.2])
    assert share[2] is None  # the controller loses to the PI there: no gain to share
    assert share[3] == pytest.approx(0.0)
    assert simple_share({"pi": {}, "policy": {}, "baselines": {}}) is None
    # a mill's own data: the share of the gain over the verdict's baseline (the clone), not
    # over the tool's generic PI
    res["baselines"]["clone"] = {"mean_abs": [0.7, 0.9, 1.5, 1.0]}
    own = simple_share(res, reference="clone")
    assert own[:3] == pytest.approx([0.5, 1.25, 2.0]) and own[3] == pytest.approx(0.0)
    # the verdict's lines show the shares it holds, where they were measured
    v = verdict(ident([0.05] * 4), steady(), P)
    v["simple_share"] = {"model": share, "plant": [0.5, 1.0, 0.9, 0.7]}
    lines = verdict_lines(v, "in the offset-free model")
    assert any("80%  120%    -    0%" in x and "in the offset-free model" in x for x in lines)
    assert any("50%  100%   90%   70%" in x and "on the true plant" in x for x in lines)


def test_the_thresholds_are_checked_in_order():
    with pytest.raises(ConfigError, match="eval.verdict.verdict_gain_spread"):
        EvalParams.from_dict({"verdict": {"detune_gain_spread": 0.6}}, "eval")
    with pytest.raises(ConfigError, match="eval.verdict.plan_dither_frac"):
        EvalParams.from_dict({"verdict": {"plan_dither_frac": 1.5}}, "eval")
    with pytest.raises(
        ConfigError, match=r"eval.verdict: unknown parameter\(s\) \['plan_dither'\]"
    ):
        EvalParams.from_dict({"verdict": {"plan_dither": 0.1}}, "eval")
    with pytest.raises(ConfigError, match="eval.verdict.plan_dither_frac"):  # built directly
        EvalParams(verdict=VerdictParams(plan_dither_frac=0.0)).check("eval")
    assert EvalParams().verdict == VerdictParams()
    given = EvalParams.from_dict({"verdict": {"plan_gain_spread": 0.2}}, "eval").verdict
    assert given == VerdictParams(plan_gain_spread=0.2)  # the others at their defaults


@pytest.fixture(scope="module")
def frozen(tmp_path_factory):
    """The embedded mill logged without dither or operators and with the intermediate-roll
    bending loop off (the actuator held at its preset in every coil: it never moves), and the
    offset-free model of that log."""
    cache = tmp_path_factory.mktemp("cache")
    cfg = compose_config(
        "mdp=history",
        "mdp.action=absolute",
        "model=offset_free",
        "data.num_coils=30",
        "data.coil_length=300",
        "data.controller.dither_frac=0",
        "data.controller.operator_rate_per_s=0",
        "~data.controller.loops.ir_bending_kN",
        cache_dir=cache,
    )
    path, td, meta = dataset = build_and_load(cfg)
    model, metrics, _ = evaluation_model_of(cfg, dataset)
    return td, meta, model, metrics, path, cache


def test_a_log_that_never_moves_an_actuator_does_not_identify_it(frozen):
    td, meta, model, metrics, _, _ = frozen
    ident = metrics["quality"]["identifiability"]
    j = NAMES.index("ir_bending_kN")
    assert ident["gain_rel_sd"][j] is None and ident["gain_sensor"][j] == "any sensor"
    assert ident["independent_sd"][j] == 0.0 and ident["independent_share"][j] == 0.0
    # the actuators the log does move are determined; their spread is the elites' own
    gains = model.steady_gains(model.elites).double()
    for k in (0, 1, 3):
        rel = ident["gain_rel_sd"][k]
        assert rel is not None and rel < P.verdict_gain_spread
        i = ["flatness_1", "flatness_2", "flatness_3", "flatness_4"].index(ident["gain_sensor"][k])
        col = gains[:, i, k]
        assert rel == pytest.approx(float(col.std() / col.mean().abs()), rel=1e-6)
    v = verdict(ident, steady(), P)  # however good the model finds the controller
    assert v["verdict"] == "do not deploy"
    assert v["unidentified"] == ["ir_bending_kN -> any sensor"]
    (ir,) = [step for step in v["plan"] if step["actuator"] == "ir_bending_kN"]
    assert ir["frac"] == pytest.approx(0.01) and "never moves" in ir["why"]


def test_a_cached_model_s_identifiability_is_measured_again(frozen, monkeypatch):
    """The verdict never reads a figure a cache entry kept from an older definition."""
    td, meta, _, _, path, cache = frozen
    import flatness.models.dynamics as stage

    calls = []

    def measured(model, train, meta):
        calls.append(int(train.batch_size[0]))
        return {"measured": True}

    monkeypatch.setattr(stage, "identifiability", measured)
    _, metrics, info = stage.evaluation_model(
        path, read_model_config({"name": "offset_free"}), cache
    )
    assert info["cached"] and metrics["quality"]["identifiability"] == {"measured": True}
    assert calls == [int(split_view(td, meta, "train").batch_size[0])]


def test_the_simple_yardstick_takes_the_gain_the_model_scores_best(frozen):
    """Each gain of the grid scored again by hand, the integral controller rolled in the
    learned model from the same states with the same random numbers: the tuning's scores
    are those, and it keeps the gain of the lowest."""
    from flatness.controllers.handover import Handover
    from flatness.controllers.integral import IntegralController, pi_loop_law
    from flatness.evaluation.rollout import closed_loop, env_target, flatness_stats

    td, meta, model, _, _, _ = frozen
    ep = EvalParams.from_dict({"steady_horizon": 120, "final_episodes": 32}, "eval")
    ev = Evaluator(model, td, meta, ep, PIParams(), None)
    grid = (0.03, 0.5, 1.6)
    gain, tuning = log_tuned_integral(ev, grid)
    by_hand = []
    for g in grid:
        env = ev.pnn_env(8, ep.seed + 1, steady=True)
        ctrl = IntegralController(g, pi_loop_law(PIParams(), ev.stand), ev.stand, [0.0] * 4, 8)
        rollout = closed_loop(
            env, Handover(None, ctrl, 0, lambda e=env: ev.logged_setpoints(e)), 120
        )
        by_hand.append(flatness_stats(rollout, env_target(env))["mean_abs_all"])
    assert tuning["mean_abs"] == pytest.approx(by_hand, rel=1e-5)
    assert gain == grid[int(torch.tensor(by_hand).argmin())]
    assert len(set(tuning["mean_abs"])) == 3 and tuning["episodes"] == 8


def test_a_mill_s_own_data_is_judged_against_its_own_controller():
    """On a mill's own log the comparison that counts is with the behaviour clone of its
    controller, not with the tool's generic PI, which the controller may beat easily."""
    from types import SimpleNamespace

    from flatness.evaluation.results import FACTORY_PI, GENERIC_PI
    from flatness.training.summary import run_verdict

    model_steady = steady()  # far better than the generic PI in every state
    model_steady["versus"] = {"clone": steady(change=(-20.0, +3.0, -10.0, -5.0))}
    final = {"pi": GENERIC_PI, "pnn": {"steady": model_steady}}
    settings = SimpleNamespace(eval=EvalParams())
    v = run_verdict(ident([0.05] * 4), final, settings)
    assert v["verdict"] == "do not deploy"
    assert "no better than the mill's controller (its clone) in state 2" in v["reason"]
    # the simulated mill's runs compare with its factory PI
    v = run_verdict(ident([0.05] * 4), {**final, "pi": FACTORY_PI}, settings)
    assert v["verdict"] == "recommend"
    assert run_verdict(None, final, settings) is None  # no offset-free model: no verdict
    # no clone (eval.clone_steps=0): the logged behaviour, which has no interval
    no_clone = steady()
    no_clone.update(
        policy={"mean_abs": [0.5] * 4}, baselines={"logged": {"mean_abs": [1.0, 1.0, 0.4, 1.0]}}
    )
    v = run_verdict(ident([0.05] * 4), {"pi": GENERIC_PI, "pnn": {"steady": no_clone}}, settings)
    assert v["verdict"] == "do not deploy"
    assert "no better than the mill's logged behaviour in state 3" in v["reason"]


def test_a_zone_no_strip_covered_is_not_judged_but_no_number_is_no_win():
    """A measuring roll's zone that no strip of the evaluation covered (its samples 0) has
    no change: not judged, a reason to detune, never a win; a change that is no number for
    any other reason (a zone with samples) is no better than the PI."""
    nan = float("nan")
    change = (-40.0, -50.0, nan, -30.0)
    s = steady(change, upper=[-35.0, -45.0, nan, -25.0])
    s["zone_samples"] = [100, 100, 0, 100]
    v = verdict(ident([0.05, 0.04, 0.08, 0.06]), s, P)
    assert v["verdict"] == "recommend with detuning"
    assert "no strip of the evaluation covers state 3 (not judged)" in v["reason"]
    s["zone_samples"] = [100, 100, 100, 100]
    assert verdict(ident([0.05, 0.04, 0.08, 0.06]), s, P)["verdict"] == "do not deploy"
    del s["zone_samples"]
    assert verdict(ident([0.05, 0.04, 0.08, 0.06]), s, P)["verdict"] == "do not deploy"
