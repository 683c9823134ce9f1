"""A run's ``summary.json`` (:func:`make_summary`) and the lines ``flatness-train`` prints
of it at the end (:func:`summary_lines`)."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

from flatness.evaluation import disagreement_reference, generic_pi
from flatness.evaluation.statistics import percent_change
from flatness.evaluation.steady import REPLAYED, fidelity_note
from flatness.evaluation.verdict import simple_share, verdict, verdict_lines
from flatness.runs import (
    Metrics,
    RunDir,
)
from flatness.training.settings import RunSettings


def make_summary(
    settings: RunSettings,
    run: RunDir,
    path: Path,
    model: tuple[dict[str, Any], dict[str, Any]],
    metrics: Metrics,
    made: dict[str, Any],
    results: tuple[dict[str, Any], float | None, dict[str, Any] | None],
) -> dict[str, Any]:
    """``summary.json``: what the run measured (the seconds are added by the caller).

    ``model``: the evaluation model's metrics and info; ``made``: the agent's ``steps`` and
    ``skipped_batches``; ``results``: the final comparison, the PI's return on the learning
    curve's episodes and the traces' labels."""
    (model_metrics, model_info), (final, curve_pi, trace_info) = model, results
    ep = settings.eval
    report = model_metrics["quality"]
    quality = report["horizons"].get("1", {})
    return {
        "algo": settings.algo.name,
        "seed": settings.seed,
        "steps": made["steps"],
        "skipped_batches": made["skipped_batches"],
        "device": str(settings.device),
        "seconds": None,
        "run_dir": str(run.path),
        "dataset": str(path),
        "pnn": {
            "entry": str(model_info["entry"]),
            "model": model_info.get("name", "pnn"),
            "fit": model_metrics["fit"],
            "one_step_rmse": quality.get(report.get("model", "pnn")),
            "identifiability": report.get("identifiability"),
        },
        "eval_curve": [
            {"step": r["step"], "return": r["eval_return"]} for r in metrics.evaluations()
        ],
        "final": final,
        "verdict": run_verdict(report.get("identifiability"), final, settings),
        "eval_setting": {
            "curve_episodes": ep.episodes,
            "final_episodes": ep.final_episodes,
            "steps": ep.horizon,
            "mode": ep.mode,
            "split": ep.split,
            "start": ep.start,
            "target": list(settings.dataset.target),
            "curve_pi_return": curve_pi,
        },
        "traces": trace_info,
        "files": run.files(),
    }


def run_verdict(
    ident: dict[str, Any] | None, final: dict[str, Any], settings: RunSettings
) -> dict[str, Any] | None:
    """The verdict from the log (:func:`flatness.evaluation.verdict.verdict`) on the run's
    steady rolling in the offset-free model, with how much of the controller's gain integral
    control tuned from the log already gets (``simple_share``: in the model, and on the plant where
    the data is the simulated mill); for a mill's own data, the controller against the
    behaviour clone of the mill's controller instead of the tool's generic PI, or against its
    logged behaviour where there is no clone or ``final["reference"]`` finds it unfaithful
    (the verdict's text says why); None where the run has no steady result in the
    offset-free model (the PNN ranks controllers unlike the plant: no verdict rests on it)."""
    steady = (final.get("pnn") or {}).get("steady")
    if steady is None or ident is None:
        return None
    clone = (steady.get("versus") or {}).get("clone")
    faithful = final.get("reference") != "logged"  # a clone that plays as the log shows
    reference = None  # what the simple yardstick's share is of: the gain over the PI
    if generic_pi(final) and clone is not None and faithful:  # against the mill's controller
        versus = {**clone, "ood_warning": steady.get("ood_warning")}
        out = verdict(ident, versus, settings.eval.verdict, "the mill's controller (its clone)")
        reference = "clone"
    elif generic_pi(final):  # no clone, or no faithful one: the logged behaviour
        reference = "logged"
        against = (steady.get("versus") or {}).get("logged")  # with its interval over coils
        if against is None:  # a summary from before the interval
            logged = steady["baselines"]["logged"]["mean_abs"]
            against = {"mean_abs_change_pct": percent_change(steady["policy"]["mean_abs"], logged)}
        versus = {**against, "ood_warning": steady.get("ood_warning")}
        note = fidelity_note(steady.get("clone_fidelity"))
        label = "the mill's logged behaviour"
        if against.get("policy_on") == REPLAYED:
            label += " (the controller on the log's own disturbance)"
        out = verdict(ident, versus, settings.eval.verdict, label, note)
    else:
        out = verdict(ident, steady, settings.eval.verdict)
    out["simple_share"] = {"model": simple_share(steady, reference=reference)}
    plant = (final.get("plant") or {}).get("steady")
    if plant is not None:
        out["simple_share"]["plant"] = simple_share(plant)
    return out


def figure_text(v: float, fmt: str) -> str:
    """``v`` in ``fmt``; "–" where it is no number (a zone no strip of the run covered)."""
    if math.isfinite(v):
        return f"{v:{fmt}}"
    width = int(fmt.lstrip("+").split(".")[0] or 0)
    return "–".rjust(width)


def _row(label: str, values: list[float], fmt: str = "6.3f") -> str:
    return f"    {label:34s}" + " ".join(figure_text(v, fmt) for v in values)


def _protocol_lines(
    res: dict[str, Any], protocol: str, label: str, extra: str, pi: str = "factory PI"
) -> list[str]:
    """One protocol's block of the final comparison (policy vs PI, yardsticks, gap); a mill's
    own data leads with the policy against the behaviour clone of its logged controller, and
    ``pi`` names the PI the block compares with."""
    if protocol == "steady" and res.get("origin") == "logged states":
        what = (
            f"steady rolling {label} ({res['episodes']} episodes × {res['horizon']} steps "
            f"from logged test-coil states at sample >= {res['steps'][0]}{extra}, every "
            "controller warm-started from the logged setpoints; intervals over the "
            f"{res.get('interval_over', 'episodes')} they start on)"
        )
    elif protocol == "steady":
        a, b = res["steps"]
        what = (
            f"steady rolling {label} ({res['episodes']} episodes, samples {a}-{b} of the "
            f"coil{extra}, every controller taking over from the same factory-PI head end)"
        )
    else:
        what = (
            f"paper protocol {label} ({res['episodes']} episodes × {res['steps']} steps "
            f"from coil starts{extra})"
        )
    lines = [f"  {what}:"]
    clone = res.get("versus", {}).get("clone")
    if clone is not None:
        base = res["baselines"]["clone"]
        lines += [
            f"    return {res['policy']['return']:.1f} vs behaviour clone of the logged "
            f"controller {base['return']:.1f} (the mill's controller as the model plays it)",
            _row("mean |flatness - target|  policy", res["policy"]["mean_abs"]),
            _row("                          clone", base["mean_abs"]),
            *_change_rows(clone, "clone"),
        ]
        fidelity = res.get("clone_fidelity")
        if fidelity is not None:  # the clone in the model against the log, same windows
            lines.append(
                _row("clone vs logged behaviour [%]", fidelity["mean_abs_change_pct"], "+6.1f")
            )
    lines += [
        f"    return {res['policy']['return']:.1f} vs {pi} {res['pi']['return']:.1f}",
        _row("mean |flatness - target|  policy", res["policy"]["mean_abs"]),
        _row("                          PI", res["pi"]["mean_abs"]),
        *_change_rows(res, "PI"),
        *_zone_group_rows(res),
    ]
    names = {
        "logged": "logged behaviour (same windows)",
        "clone": "behaviour clone (same episodes)",
        "policy_rate_limited": "policy, export's rate limit",
        "policy_detuned": "policy, half that rate limit",
        "pi_quiet": "PI without operators/dither",
        "pi_retuned": "re-tuned PI",
        "integral_log_tuned": "integral, tuned from the log",
        "oracle": "oracle (one-step MPC, true state)",
        "hold": "holding the setpoints",
        "teacher": "its teacher (the learned MPC)",
    }
    for name, base in res.get("baselines", {}).items():
        lines.append(_row(f"{names.get(name, name)}", base["mean_abs"]))
    lines += _replayed_rows(res)
    if "gap_closed" in res:
        lines.append(_row("share of the PI->oracle gap closed", res["gap_closed"], "+6.2f"))
    teacher = res.get("versus", {}).get("teacher")
    if teacher is not None:  # a distilled policy against its teacher, same coils
        lines.append("    against its teacher (the learned MPC), same coils:")
        lines += _change_rows(teacher, "teacher")
    for phase, text in (("head", "head end (PI on presets)"), ("rest", "after")):
        if phase in res.get("phases", {}):
            ph = res["phases"][phase]
            lines.append(
                _row(
                    f"{text}, steps {ph['steps'][0]}-{ph['steps'][1]} [%]",
                    ph["mean_abs_change_pct"],
                    "+6.1f",
                )
            )
    return lines


def _zone_group_rows(res: dict[str, Any]) -> list[str]:
    """The change against the PI per zone group across the width, centre to edge."""
    if not res.get("zone_groups"):
        return []
    shown = ", ".join(f"{n} {figure_text(c, '+.1f')}" for n, c in res["zone_groups"].items())
    return [f"    change vs PI per zone group [%]  {shown}"]


def _replayed_rows(res: dict[str, Any]) -> list[str]:
    """The policy on the log's own disturbance against the logged behaviour (the comparison
    a mill's own data's verdict makes with its log), where the result has it."""
    logged = res.get("versus", {}).get("logged") or {}
    if logged.get("policy_on") != REPLAYED:
        return []
    return [
        "    against the logged behaviour, the policy on the log's own disturbance:",
        _row("mean |flatness - target|  policy", logged["policy_mean_abs"]),
        *_change_rows(logged, "logged"),
    ]


def _change_rows(res: dict[str, Any], name: str) -> list[str]:
    """% change of mean and STD against ``name`` with the mean's 95 % interval."""
    return [
        _row(f"change vs {name}, mean [%]", res["mean_abs_change_pct"], "+6.1f"),
        _row(f"change vs {name}, STD [%]", res["std_abs_change_pct"], "+6.1f"),
        "    95 % interval of the mean change  "
        + " ".join(
            f"[{figure_text(x, '+.1f')},{figure_text(y, '+.1f')}]"
            for x, y in res["ci95"]["mean_abs_change_pct"]
        ),
    ]


# how the screen names where the learned-model results come from
MODEL_LABELS = {"pnn": "in the PNN model", "offset_free": "in the offset-free model"}


def model_label(summary: dict[str, Any]) -> str:
    """``"in the PNN model"`` or ``"in the offset-free model"``: the run's evaluation model."""
    return MODEL_LABELS.get((summary.get("pnn") or {}).get("model", "pnn"), "in the PNN model")


def _model_warnings(final: dict[str, Any], pi_name: str) -> list[str]:
    """The screen's lines on the learned model's trust: the PNN's disagreement warning, FQE's
    second opinion and the out-of-data warning of the steady rollouts."""
    lines: list[str] = []
    pnn = final.get("pnn", {})
    paper = pnn.get("paper", {})
    if pnn.get("disagreement_logged") and "disagreement_mean" in paper.get("policy", {}):
        ref, got = disagreement_reference(pnn), paper["policy"]["disagreement_mean"]
        if got > ref:
            lines.append(
                f"  WARNING: the policy drives the PNN beyond the data: mean "
                f"disagreement {got:.3f} I > {ref:.3f} I (95th percentile at logged "
                "actions and along the PI's rollouts); trust its PNN scores less"
            )
    fqe = final.get("fqe")
    if fqe:
        lines.append(
            f"  FQE on the log (gamma {fqe['gamma']:g}; a second opinion, blind to the closed "
            f"loop): policy {fqe['policy']:.3f} vs {pi_name} {fqe['pi']:.3f} I per sample "
            f"({fqe['change_pct']:+.1f} %)"
        )
    warning = (pnn.get("steady") or {}).get("ood_warning")
    if warning:
        lines.append(f"  WARNING (out of the data): the policy's steady rollouts: {warning}")
    return lines


def _own_data_lines(final: dict[str, Any], generic: bool) -> list[str]:
    """The screen's lines on a mill's own baselines (``generic``: the PI is the tool's
    generic one): which there are, why there is no clone, and why the verdict is against the
    logged behaviour where the clone plays worse than the log."""
    own = (final.get("pnn") or {}).get("steady") or {}
    lines = []
    if generic:
        clone = " and the behaviour clone of its controller" * ("clone" in own.get("baselines", {}))
        lines.append(
            f"  a mill's own data: its baselines are the logged behaviour{clone}; the generic "
            "PI of flatness.controllers.pi is not the mill's controller"
        )
    for note in (final.get("clone_note"), fidelity_note(own.get("clone_fidelity"))):
        if note:
            lines.append(f"  {note}")
    return lines


def summary_lines(summary: dict[str, Any]) -> list[str]:
    """The one-screen summary printed at the end: the headline protocol first."""
    seconds = summary["seconds"]
    designed = "design" in seconds  # designed from the log (algo=mpc), not trained
    if designed:
        made = (
            f"designed from the log in {seconds['design']:.1f} s, {seconds['total']:.0f} s in all"
        )
    else:
        made = f"{summary['steps']} updates in {seconds['total']:.0f} s"
    lines = [
        f"flatness-train: {summary['algo']} seed {summary['seed']}, {made} on {summary['device']}"
    ]
    curve, setting = summary["eval_curve"], summary.get("eval_setting") or {}
    final = summary["final"]
    generic = generic_pi(final)
    pi_name = "the generic PI (not the mill's controller)" if generic else "factory PI"
    if curve:
        size = (
            f", {setting['curve_episodes']} episodes × {setting['steps']} steps, the same "
            "starts each time"
            if setting
            else ""
        )
        pi = setting.get("curve_pi_return")
        if designed:  # one point: nothing was learned between evaluations
            shown = f"  return {model_label(summary)}{size}: {curve[-1]['return']:.1f}"
        else:
            shown = (
                f"  learning curve (return {model_label(summary)}{size}): "
                f"{curve[0]['return']:.1f} at update {curve[0]['step']} -> "
                f"{curve[-1]['return']:.1f} at update {curve[-1]['step']}"
            )
        lines.append(shown + (f"; {pi_name} on these episodes {pi:.1f}" if pi is not None else ""))
    if setting.get("target") is not None:
        shown = ", ".join(f"{t:g}" for t in setting["target"])
        lines.append(
            f"  reward and PI aim at one flatness target [{shown}] I (mdp.target); "
            "|flatness - target| is what the reward measures"
        )
    headline = final.get("protocol", "paper")
    lines += _own_data_lines(final, generic)
    order = (headline, "paper" if headline == "steady" else "steady")
    model = model_label(summary)
    for where, label in (("pnn", model), ("plant", "on the true plant (MillEnv)")):
        res = final.get(where)
        if not res:
            continue
        for protocol in order:
            r = res.get(protocol)
            if r:
                extra = ""
                if (
                    where == "pnn"
                    and protocol == "paper"
                    and setting
                    and r["episodes"] != setting.get("curve_episodes")
                ):
                    extra = f", not the curve's {setting['curve_episodes']}"
                lines += _protocol_lines(r, protocol, label, extra, pi_name)
    if "note" in final:
        lines.append(f"  {final['note']}")
    lines += _model_warnings(final, pi_name)
    if summary.get("verdict") is not None:
        lines += verdict_lines(summary["verdict"], model)
    lines.append(
        f"  run dir {summary['run_dir']}: config.yaml, metrics.csv, policy.pt, "
        "summary.json, eval_traces.npz, dataset.json, validation_report.json, "
        "checkpoints/"
    )
    return lines
