"""The tool's verdict on a controller, from the log alone, before anything touches the mill.

:func:`verdict` reads two things the log gives: the identifiability of the offset-free model
(:func:`flatness.models.identifiability.identifiability`: per actuator, the spread of its gain
over the ensemble's bootstrap over coils, and the excitation the log holds) and the learned
model's steady-rolling verdict on the controller (its change of mean |flatness - target|
against the PI per state, its 95 % interval and the out-of-data warning). It answers one of

* ``recommend``: every gain determined, the controller better than the PI in every state in
  the model, with intervals ending at least ``eval.verdict.margin_pct`` below zero (the
  model's own error on the tuning mills: a bootstrap interval over coils does not hold it),
  and its rollouts where the data is;
* ``recommend with detuning``: the same, but a gain only loosely determined (its spread
  above ``eval.verdict.detune_gain_spread``) or an interval of the model's change ending
  less than the margin below zero: start with the exported controller's rate limit at
  :data:`DETUNE_RATE` of the logged one (``flatness-export --max-rate``; ``detune_max_rate``)
  until the logging plan's coils are in. The learned MPC's move penalty is no such knob: its
  moves are rate-limited, and within a wide range of penalties its plant scores hardly move
  (docs/results.md, "The verdict on the family");
* ``do not deploy``: the log does not identify an actuator's effect (its spread above
  ``eval.verdict.verdict_gain_spread``, or the actuator never moved), or the model finds
  the controller no better than the PI in some state, or its rollouts leave the data.

Every verdict but a plain ``recommend`` comes with a logging plan (:func:`logging_plan`):
which actuator to excite, with what amplitude, over how many coils, for its gain's spread
to fall to ``eval.verdict.plan_gain_spread``. The plan scales the log's own figures by the law
of a least-squares estimate (its spread falls with the excitation's amplitude and with the
square root of the number of coils); it is a first plan, to be checked by fitting again.

FQE takes no part: it ranks controllers unlike the plant (docs/evaluation.md, "FQE").

Example:
    >>> ident = {"actuators": ["a", "b"], "gain_sensor": ["flatness_1", "flatness_4"],
    ...          "gain_rel_sd": [0.05, 0.9], "independent_sd": [1.0, 0.01],
    ...          "range": [100.0, 1.0], "coils": 60}
    >>> steady = {"mean_abs_change_pct": [-40.0] * 4,
    ...           "ci95": {"mean_abs_change_pct": [[-45.0, -35.0]] * 4}}
    >>> v = verdict(ident, steady, VerdictParams())
    >>> v["verdict"], v["unidentified"]
    ('do not deploy', ['b -> flatness_4'])
    >>> v["plan"][0]["actuator"], round(v["plan"][0]["sd"], 3), v["plan"][0]["coils"]
    ('b', 0.01, 2430)
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from flatness.params import Params

VERDICTS = ("recommend", "recommend with detuning", "do not deploy")
DETUNE_RATE = 0.5  # a detuned start's rate limit, a share of the logged one
MARGIN_PCT = 5.2  # VerdictParams.margin_pct's default: set on the tuning mills (docs/results.md)


@dataclass
class VerdictParams(Params):
    """``eval.verdict.*``: the verdict's thresholds and the logging plan's aim (the block
    ``verdict`` of :class:`~flatness.evaluation.EvalParams`)."""

    verdict_gain_spread: float = 0.5  # a gain spread above this: not identified
    detune_gain_spread: float = 0.25  # above this: identified loosely, start detuned
    plan_gain_spread: float = 0.1  # what the logging plan aims the spread at
    plan_dither_frac: float = 0.01  # the largest dither the plan proposes / the range
    # [points] how far below zero a state's 95 % interval must end for a sure gain: the model's
    # own error, how far above that end the plant's change lay in the 95th percentile of the
    # tuning mills' states (benchmarks/studies/bench_mills.py; docs/results.md)
    margin_pct: float = MARGIN_PCT

    def check_values(self, key: str) -> None:
        names = ("plan_gain_spread", "detune_gain_spread", "verdict_gain_spread")
        values = [getattr(self, n) for n in names]
        if not 0 < values[0] <= values[1] <= values[2]:
            raise self.error(
                key, "verdict_gain_spread", f"{names} must be > 0 and in increasing order"
            )
        if not 0 < self.plan_dither_frac < 1:
            raise self.error(key, "plan_dither_frac", "is a share of the range: in (0, 1)")
        if not (math.isfinite(self.margin_pct) and self.margin_pct >= 0):
            raise self.error(key, "margin_pct", "is a number of points >= 0")


def _spread(ident: dict[str, Any], j: int) -> float:
    rel = ident["gain_rel_sd"][j]
    return math.inf if rel is None or not math.isfinite(rel) else float(rel)


def logging_plan(
    ident: dict[str, Any], actuators: list[int], params: VerdictParams
) -> list[dict[str, Any]]:
    """What to log so that the gains of ``actuators`` (indices) are determined to
    ``plan_gain_spread``: per actuator a white (or PRBS) dither of standard deviation ``sd``
    on its setpoint (its unit; ``frac`` of its range) on ``coils`` coils. The spread of a
    least-squares gain scales as 1 / (excitation · √coils): the log's own independent
    excitation (``independent_sd``, of the moves per sample) scaled up on as many coils as
    the log has, or, where that would take a dither above ``plan_dither_frac`` of the range,
    that much on proportionally more coils. A white dither of level sd σ moves the setpoint
    by √2 σ per sample, so the level is the needed move / √2. An actuator the log never
    moved gets ``plan_dither_frac`` of its range on the log's coils, to be checked by
    fitting again."""
    plan = []
    for j in actuators:
        name, span = ident["actuators"][j], float(ident["range"][j])
        coils = int(ident["coils"])
        rel, have = _spread(ident, j), float(ident["independent_sd"][j])
        cap = params.plan_dither_frac * span
        if math.isinf(rel) or have <= 0:
            sd, n, why = cap, coils, "the log never moves it independently of the feedback"
        else:
            need = have * rel / params.plan_gain_spread / math.sqrt(2.0)  # a dither's level
            sd = min(need, cap)
            n = max(coils, math.ceil(coils * (need / sd) ** 2 - 1e-9))
            why = f"its gain's spread {100 * rel:.1f} % -> {100 * params.plan_gain_spread:.0f} %"
        plan.append(
            {
                "actuator": name,
                "sensor": ident["gain_sensor"][j],
                "sd": sd,
                "frac": sd / span,
                "coils": n,
                "why": why,
            }
        )
    return plan


def _kind(
    ident: dict[str, Any] | None, steady: dict[str, Any], params: VerdictParams, against: str
) -> tuple[str, str, list[str]]:
    """``(verdict, reason, the unidentified pairs)`` by the rules of the module docstring."""
    change = [float(c) for c in steady["mean_abs_change_pct"]]
    # a zone no strip of the evaluation covers (a measuring roll's): no evidence either way;
    # any other change that is no number is no better than the baseline
    samples = steady.get("zone_samples") or [1] * len(change)
    unjudged = [i for i, c in enumerate(change) if math.isnan(c) and not samples[i]]
    worse = [i for i, c in enumerate(change) if not c < 0 and i not in unjudged]
    ci = (steady.get("ci95") or {}).get("mean_abs_change_pct")
    # no interval (a mill's own data without its behaviour clone): no state is sure
    upper = [float(hi) for _, hi in ci] if ci else [math.inf] * len(change)
    unsure = [
        i for i, hi in enumerate(upper) if hi >= -params.margin_pct and i not in worse + unjudged
    ]
    states = lambda idx: ", ".join(str(i + 1) for i in idx)  # noqa: E731
    if ident is None:
        return "do not deploy", "no identifiability figure (model=offset_free gives it)", []
    if ident.get("spread_measured") is False:
        return (
            "do not deploy",
            "the gains' spread is not measured (model.offset_free: one elite, or "
            "bootstrap=false): nothing tells how well the log determines them",
            [],
        )
    n = len(ident["actuators"])
    spread = [_spread(ident, j) for j in range(n)]
    bad = [j for j in range(n) if spread[j] > params.verdict_gain_spread]
    pairs = [f"{ident['actuators'][j]} -> {ident['gain_sensor'][j]}" for j in bad]
    if bad:
        return "do not deploy", f"the log does not identify {', '.join(pairs)}", pairs
    if worse:
        return (
            "do not deploy",
            f"the learned model finds the controller no better than {against} in state "
            f"{states(worse)}",
            [],
        )
    if steady.get("ood_warning"):
        return "do not deploy", "its rollouts in the learned model leave the data", []
    loose = [j for j in range(n) if spread[j] > params.detune_gain_spread]
    parts = [
        f"the gain of {ident['actuators'][j]} is loosely determined ({100 * spread[j]:.0f} %)"
        for j in loose
    ]
    if unsure:
        if not ci:
            what = "is not known (the logged behaviour has no interval)"
        elif params.margin_pct > 0:
            what = f"ends less than {params.margin_pct:g} points (the model's error) below zero"
        else:
            what = "reaches zero"
        parts.append(f"the model's interval {what} in state {states(unsure)}")
    if unjudged:
        parts.append(f"no strip of the evaluation covers state {states(unjudged)} (not judged)")
    if parts:
        return "recommend with detuning", "; ".join(parts), []
    return "recommend", f"every gain determined, better than {against} in every state", []


def verdict(
    ident: dict[str, Any] | None,
    steady: dict[str, Any],
    params: VerdictParams,
    against: str = "the PI",
    why: str | None = None,
) -> dict[str, Any]:
    """The verdict (module docstring) from the identifiability ``ident`` and the learned
    model's steady-rolling result ``steady`` (``final.pnn.steady``: the change against the
    PI, or for a mill's own data the change against ``against``, the behaviour clone of its
    controller or its logged behaviour, with its interval and the out-of-data warning).
    ``why``: why it is judged against ``against``, appended to the text (``reference_note``).
    Every verdict but ``recommend`` carries the logging plan of each actuator whose gain's
    spread is above ``plan_gain_spread`` (none where every gain is determined that well:
    ``plan_note``)."""
    kind, reason, pairs = _kind(ident, steady, params, against)
    plan, note = [], None
    if kind != "recommend" and ident and {"range", "coils"} <= set(ident):
        n = len(ident["actuators"])
        aim = [j for j in range(n) if _spread(ident, j) > params.plan_gain_spread]
        plan = logging_plan(ident, aim, params)
        if not plan:
            note = (
                f"every gain is determined to {100 * params.plan_gain_spread:.0f} %: no dither "
                "needed; more coils of the same log narrow the model's intervals"
            )
    text = kind if kind == "recommend" else f"{kind}: {reason}"
    return {
        "verdict": kind,
        "text": text if why is None else f"{text} ({why})",
        "reason": reason,
        "reference_note": why,
        "unidentified": pairs,
        "plan": plan,
        "plan_note": note,
        "model_change_pct": [float(c) for c in steady["mean_abs_change_pct"]],
        # the 95 % interval of that change the verdict judged (None: none; see _kind)
        "model_ci95": (steady.get("ci95") or {}).get("mean_abs_change_pct"),
        "detune_rate": DETUNE_RATE if kind == "recommend with detuning" else None,
    }


def simple_share(
    steady: dict[str, Any], name: str = "integral_log_tuned", reference: str | None = None
) -> list[float | None] | None:
    """How much of the controller's gain over its baseline the simple controller ``name`` (a
    baseline of ``steady``) already gets, per state: ``(base - simple) / (base - controller)``,
    ``base`` being the PI or, given ``reference``, that baseline of ``steady`` (a mill's own
    data: ``clone`` or ``logged``, what the verdict compares with); None without the simple
    controller, and None in a state where the controller does not beat the baseline (no gain
    to share; JSON has no NaN)."""
    baselines = steady.get("baselines") or {}
    base = baselines.get(name)
    if base is None:
        return None
    against = steady["pi"] if reference is None else baselines[reference]
    out = []
    for ref, simple, policy in zip(
        against["mean_abs"], base["mean_abs"], steady["policy"]["mean_abs"], strict=True
    ):
        gain = ref - policy
        out.append((ref - simple) / gain if gain > 0 else None)
    return out


def verdict_lines(v: dict[str, Any], model: str = "in the learned model") -> list[str]:
    """The verdict as the summary prints it: the verdict, the logging plan and how much of
    the gain the simple controller tuned from the log already gets (``v["simple_share"]``,
    in the learned model, named ``model``, and on the true plant)."""
    lines = [f"  VERDICT (from the log alone): {v['text']}"]
    if v["verdict"] == "recommend with detuning":
        rate = v.get("detune_max_rate")
        given = " ".join(f"{r:.4g}" for r in rate) if rate else "<half the logged rates>"
        lines.append(
            f"    start detuned: flatness-export <run> --max-rate {given} (the rate limit at "
            f"{100 * DETUNE_RATE:.0f} % of the logged one) until a fit on more coils confirms it"
        )
    if v.get("plan_note"):
        lines.append(f"    log: {v['plan_note']}")
    for step in v["plan"]:
        lines.append(
            f"    log: dither {step['actuator']} by sd {step['sd']:.4g} "
            f"({100 * step['frac']:.2f} % of its range) on {step['coils']} coils "
            f"({step['why']}; its effect on {step['sensor']})"
        )
    names = {"model": model, "plant": "on the true plant"}
    for where, share in (v.get("simple_share") or {}).items():
        if share is not None:
            shown = " ".join("   -" if s is None else f"{100 * s:4.0f}%" for s in share)
            lines.append(
                f"    integral control tuned from the log gets {shown} of the controller's "
                f"gain per state {names[where]}"
            )
    return lines
