"""The report itself: :class:`Report` (the tables and figures of a run or a sweep),
:func:`build` (load and draw), :func:`report` (write ``report.md``, the CSV tables and the
figures) and the writers of the report's sections.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import matplotlib.pyplot as plt
import pandas as pd
from matplotlib.figure import Figure

from flatness.evaluation.steady import CLONE_TOLERANCE_PCT
from flatness.report.aggregate import (
    _rho_text,
    best_group,
    group_table,
    improvement_table,
    ood_warnings,
    reality_gap,
)
from flatness.report.figures import (
    FIGURES,
    _save,
    fig_disagreement,
    fig_learning_curves,
    fig_mean_std,
    fig_reality_gap,
    fig_traces,
)
from flatness.report.frame import (
    _column,
    _unique,
    load_runs,
    ordered_groups,
    run_signals,
    zone_count,
)
from flatness.report.style import _seconds, model_word, pi_name, where_text
from flatness.report.tables import _md_row, change_table, markdown_table, signed
from flatness.runs import find_runs
from flatness.stand import ZONE_GROUPS


@dataclass
class Report:
    """Everything a report shows, before it is written: the tables and the figures (None:
    not drawn, the reason in ``notes``)."""

    runs: pd.DataFrame
    groups: pd.DataFrame
    improvement: dict[str, pd.DataFrame]
    gap: dict[str, Any]
    warnings: list[str]
    traced: str | None
    figures: dict[str, Figure | None] = field(default_factory=dict)
    notes: dict[str, str] = field(default_factory=dict)
    signals: list[dict[str, Any]] = field(default_factory=list)

    def close(self) -> None:
        for fig in self.figures.values():
            if fig is not None:
                plt.close(fig)


def build(root: Path) -> Report:
    """Load the runs in ``root`` (a run or a sweep) and draw the figures (not written)."""
    runs_dirs = find_runs(root)
    if not runs_dirs:
        raise FileNotFoundError(
            f"{root}: no run found (a run directory holds summary.json; a sweep directory "
            "holds job directories that do); is the run finished?"
        )
    runs = load_runs(runs_dirs)
    groups = group_table(runs)
    improvement = {w: t for w in ("pnn", "plant") if not (t := improvement_table(runs, w)).empty}
    gap = reality_gap(runs)
    first = runs_dirs[0].summary()
    signals, _ = run_signals(first)
    rep = Report(runs, groups, improvement, gap, [], None, signals=signals)
    rep.figures["learning_curves"] = fig_learning_curves(runs)
    if "pnn_return_iqm" in groups:
        name = best_group(groups)
        g = runs[runs.group == name].iloc[0]
        label = name if len(runs[runs.group == name]) == 1 else f"{name}, seed {g['seed']}"
        rep.traced = f"{name}, seed {g['seed']}"
        rep.figures["traces"] = fig_traces(Path(g["run"]), label)
        rep.figures["mean_std"] = fig_mean_std(runs, signals)
    else:
        rep.figures["traces"] = rep.figures["mean_std"] = None
        rep.notes["traces"] = rep.notes["mean_std"] = "no comparison with PI in these runs"
    if rep.figures["traces"] is None and "traces" not in rep.notes:
        rep.notes["traces"] = "the traced run stored no eval_traces.npz"
    rep.figures["reality_gap"] = fig_reality_gap(runs, gap)
    if not gap["available"]:
        rep.notes["reality_gap"] = (
            "not drawn: this data has no true plant (a mill's own log), so the PNN is all there is"
        )
    rep.figures["disagreement"], rep.warnings = fig_disagreement(runs)
    rep.warnings += ood_warnings(runs)
    if rep.figures["disagreement"] is None:
        rep.notes["disagreement"] = "the runs stored no PNN disagreement"
    return rep


def _setting_text(runs: pd.DataFrame) -> str:
    e = _unique(_column(runs, "curve_episodes"))
    h = _unique(_column(runs, "horizon"))
    f = _unique(_column(runs, "pnn_episodes"))
    dt = _unique(_column(runs, "sample_period_s"))
    protocol = _unique(_column(runs, "protocol"))
    window = _unique(_column(runs, "window"))
    if not h:
        return "Returns are of evaluation episodes (`eval.horizon`) from coil starts."
    ep = f"{int(h)} samples{_seconds(h, dt)}"
    ch = _unique(_column(runs, "curve_horizon")) or h
    curve = (
        f"learning curves: {int(e)} episodes × {int(ch)} samples{_seconds(ch, dt)} from coil "
        f"starts {where_text('pnn', runs)}; "
        if e
        else ""
    )
    if protocol == "steady":
        plant = (
            "; on the true plant all take over from the same factory-PI head end"
            if "plant_return" in runs and runs["plant_return"].notna().any()
            else ""
        )
        final = (
            f"final comparison in steady rolling (the headline): {int(f) if f else '?'} "
            f"episodes × {ep} (samples {window} of the coil, every controller warm-started "
            f"from the setpoints in force{plant}); the paper protocol ({int(ch)} samples from "
            "coil starts) is in summary.json beside it"
        )
    else:
        final = (
            f"final comparison with PI: {int(f)} episodes × {ep}, other episodes than the "
            "curves' (so its returns differ from the curves' last points)"
            if f
            else ""
        )
    return f"Evaluation: {curve}{final}."


def report(root: Path, out: Path | None = None) -> Path:
    """Write the report of the run or sweep in ``root``; returns the report directory."""
    rep = build(root)
    out = out or root / "report"
    out.mkdir(parents=True, exist_ok=True)
    rep.runs.to_csv(out / "runs.csv", index=False)
    rep.groups.to_csv(out / "groups.csv", index=False)
    if rep.improvement:
        pd.concat(rep.improvement, names=["where"]).to_csv(out / "improvement.csv")
    for name, fig in rep.figures.items():
        if fig is not None:
            _save(fig, out, name)
        else:  # no stale figure of an earlier report beside this one
            for ext in ("png", "pdf"):
                (out / f"{name}.{ext}").unlink(missing_ok=True)
    md = _scores_md(rep, root) + _own_data_md(rep.runs, rep.signals) + _yardsticks_md(rep.runs)
    md += _zone_groups_md(rep.runs) + _verdict_md(rep.runs)
    md += _improvement_md(rep)
    md += _figures_md(rep) + _gap_md(rep.gap)
    md += ["", "## Model uncertainty", ""]
    calm = (
        "No policy drives the learned model beyond the disagreement seen at logged actions, "
        "and no policy's steady rollouts leave what the data supports."
    )
    md += [f"- WARNING {w}" for w in rep.warnings] or [calm]
    (out / "report.md").write_text("\n".join(md) + "\n")
    (out / "reality_gap.json").write_text(json.dumps(rep.gap, indent=1, default=str))
    rep.close()
    return out


SCORE_COLUMNS = ["group", "seeds"] + [
    f"{where}_{c}"
    for where in ("pnn", "plant")
    for c in ("return_iqm", "ci_low", "ci_high", "pi_return", "p_beats_pi")
]


def _scores_md(rep: Report, root: Path) -> list[str]:
    runs, groups = rep.runs, rep.groups
    return [
        f"# flatness report: {root}",
        "",
        f"{len(runs)} run(s) in {len(groups)} group(s). {_setting_text(runs)} Returns are "
        "−Σ mean |flatness| over an episode [I]; higher is better.",
        "",
        "## Scores (IQM over seeds, percentile bootstrap 95 % interval)",
        "",
        markdown_table(groups, SCORE_COLUMNS),
        "",
        f"## Change of mean / STD of |flatness| against the {pi_name(runs)}, per reference "
        "point [%]",
        "",
        "Mean over seeds [95 % interval: paired bootstrap over episodes; with several "
        "seeds the outermost bounds of theirs]; negative: flatter than PI.",
        "",
        change_table(runs, rep.signals),
        "",
    ]


YARDSTICKS = {
    "pi": "factory PI (as it ran)",
    "pi_quiet": "PI without operators and dither",
    "pi_retuned": "re-tuned PI",
    "oracle": "oracle: a one-step MPC on the plant's true state",
    "hold": "holding the setpoints",
    "integral_log_tuned": "integral control, its gain tuned in the learned model (from the log)",
}


def _own_data_md(runs: pd.DataFrame, signals: list[dict[str, Any]]) -> list[str]:
    """A mill's own data (no true plant, no known controller): each group's policy beside
    the mill's logged behaviour and the behaviour clone of its controller in the learned
    model, steady rolling, and the policy's change against the clone."""
    if not bool(runs.get("pi_generic", pd.Series(dtype=bool)).any()):
        return []
    if "own_policy_mean_1" not in runs:  # the test coils were too short for steady rolling
        return []
    n = zone_count(runs)
    md = [
        "## Against the mill's own controller (steady rolling in the learned model)",
        "",
        "The generic PI of `flatness.controllers.pi` is not this mill's controller. The mill's "
        "baselines: its logged behaviour (the logged |flatness − target| over the same "
        "test-coil windows) and a behaviour clone of its logged controller (config `clone`, "
        "`eval.clone_steps` updates) played in the same learned model from the same states. "
        "Mean |flatness − target| [I]; the policies' rows are means over seeds; change "
        "against the clone [%] with the paired bootstrap 95 % interval (outermost over seeds). "
        "The clone's fidelity: its mean in the model against the logged behaviour's on the "
        "same windows [%]; a clone more than "
        f"{CLONE_TOLERANCE_PCT:g} % worse in a state is no stand-in for the mill's controller, "
        "and the verdict is against the logged behaviour instead.",
        "",
        "| | " + " | ".join(s["tag"] for s in signals if s["kind"] == "flatness") + " |",
        "|---" * (n + 1) + "|",
    ]

    for name, label in (("logged", "logged behaviour"), ("clone", "behaviour clone")):
        if f"own_{name}_mean_1" in runs:
            md.append(_md_row(label, [runs[f"own_{name}_mean_{i + 1}"].mean() for i in range(n)]))
    if "own_clone_fidelity_1" in runs:
        worst = [runs[f"own_clone_fidelity_{i + 1}"].max() for i in range(n)]
        cells = " | ".join(signed(v) for v in worst)
        md.append(f"| behaviour clone vs logged behaviour [%] (worst seed) | {cells} |")
    for name in ordered_groups(runs):
        g = runs[runs.group == name]
        md.append(_md_row(f"**{name}**", [g[f"own_policy_mean_{i + 1}"].mean() for i in range(n)]))
        if "own_vs_clone_change_1" in g and g["own_vs_clone_change_1"].notna().all():
            md.append(_change_row(f"{name}: change vs clone [%]", g, "own_vs_clone_change", n))
    notes = sorted({v for v in _column(runs, "clone_note").dropna() if isinstance(v, str) and v})
    if notes:  # a clone no faithful stand-in: the verdict's reference is the log
        md += [""] + [f"- {note}" for note in notes]
    return md + [""]


def _change_row(label: str, g: pd.DataFrame, key: str, n: int) -> str:
    """A group's change against a baseline per state (``<key>[_lo|_hi]_<i>`` columns of
    :func:`flatness.report.frame.load_runs`): the mean over seeds [the outermost bounds of
    the seeds' paired bootstrap intervals]."""
    cells = [
        f"{signed(g[f'{key}_{i}'].mean())} [{signed(g[f'{key}_lo_{i}'].min())}, "
        f"{signed(g[f'{key}_hi_{i}'].max())}]"
        for i in range(1, n + 1)
    ]
    return f"| {label} | " + " | ".join(cells) + " |"


def _zone_groups_md(runs: pd.DataFrame) -> list[str]:
    """Each group's change of mean |flatness - target| against the PI per zone group
    across the width (:meth:`flatness.stand.Stand.zone_groups`), in the learned model and on
    the true plant: the means over seeds, the seeds' range beside them."""
    names = [n for n, _ in ZONE_GROUPS if f"pnn_group_change_{n}" in runs]
    if not names:
        return []
    bounds = ", ".join(
        f"{n} |x| < {b:g}" if math.isfinite(b) else f"{n} beyond" for n, b in ZONE_GROUPS
    )
    md = [
        "## Per zone group across the width",
        "",
        f"Change of mean |flatness − target| against the {pi_name(runs)} [%] over each group's "
        f"zones ({bounds}), steady rolling; the mean over seeds [their lowest, highest].",
        "",
        "| | " + " | ".join(names) + " |",
        "|---" * (len(names) + 1) + "|",
    ]
    for name in ordered_groups(runs):
        g = runs[runs.group == name]
        for where in ("pnn", "plant"):
            cols = [f"{where}_group_change_{n}" for n in names]
            if not all(c in g for c in cols):
                continue
            cells = [
                f"{signed(g[c].mean())} [{signed(g[c].min())}, {signed(g[c].max())}]" for c in cols
            ]
            md.append(f"| **{name}**, {where_text(where, runs)} | " + " | ".join(cells) + " |")
    return md + [""]


def _verdict_md(runs: pd.DataFrame) -> list[str]:
    """Each run's verdict from the log (``recommend``, ``recommend with detuning``, ``do not
    deploy``: docs/evaluation.md, "The verdict"), its logging plan and how much of its gain
    the integral controller tuned from the log already gets."""
    if "verdict" not in runs or runs["verdict"].isna().all():
        return []
    md = [
        "## Verdict from the log",
        "",
        "From the log alone, before the plant is asked: the identifiability of the offset-free "
        'model and its steady-rolling verdict (docs/evaluation.md, "The verdict").',
        "",
    ]
    for r in runs.itertuples():
        if isinstance(r.verdict, str):
            md.append(f"- **{r.group}, seed {r.seed}**: {r.verdict}")
            md += [f"    - {line.strip()}" for line in r.verdict_lines]
    return md + [""]


def _yardsticks_md(runs: pd.DataFrame) -> list[str]:
    """The headline protocol on the true plant: each group's policy beside the yardsticks
    (mean |flatness - target| per reference point, means over seeds) and the share of the
    PI -> oracle gap it closes."""
    if "plant_oracle_mean_1" not in runs:
        return []
    n = zone_count(runs)
    head = "| | " + " | ".join(f"flatness_{i + 1}" for i in range(n)) + " |"
    md = [
        "## Yardsticks on the true plant (steady rolling)",
        "",
        "Mean |flatness − target| [I] per reference point over the same coils and random "
        "numbers; the policies' rows are means over seeds. Gap closed: the share of the "
        "factory PI → oracle gap a policy closes (1: as good as the oracle, 0: as the PI, "
        "< 0: worse than the PI).",
        "",
        head,
        "|---" * (n + 1) + "|",
    ]

    first = runs.iloc[0]
    md.append(_md_row(YARDSTICKS["pi"], [first[f"plant_pi_mean_{i + 1}"] for i in range(n)]))
    for name in ("pi_quiet", "pi_retuned", "integral_log_tuned", "oracle", "hold"):
        if f"plant_{name}_mean_1" in runs:
            md.append(
                _md_row(YARDSTICKS[name], [first[f"plant_{name}_mean_{i + 1}"] for i in range(n)])
            )
    for name in ordered_groups(runs):
        g = runs[runs.group == name]
        policy = [g[f"plant_policy_mean_{i + 1}"].mean() for i in range(n)]
        md.append(_md_row(f"**{name}**", policy))
        if "plant_policy_rate_limited_mean_1" in g:
            limited = [g[f"plant_policy_rate_limited_mean_{i + 1}"].mean() for i in range(n)]
            md.append(_md_row(f"{name}, with the export's rate limit", limited))
        if "plant_policy_detuned_mean_1" in g:
            detuned = [g[f"plant_policy_detuned_mean_{i + 1}"].mean() for i in range(n)]
            md.append(_md_row(f"{name}, detuned (half that rate limit)", detuned))
        if "plant_gap_closed_1" in g:
            gap = [g[f"plant_gap_closed_{i + 1}"].mean() for i in range(n)]
            md.append(_md_row(f"{name}: gap closed", gap))
        if "plant_teacher_mean_1" in g and g["plant_teacher_mean_1"].notna().all():
            teacher = [g[f"plant_teacher_mean_{i + 1}"].mean() for i in range(n)]
            md.append(_md_row(f"{name}: its teacher, the learned MPC (same seeds)", teacher))
            label = f"{name}: change vs its teacher [%]"
            md.append(_change_row(label, g, "plant_vs_teacher_change", n))
    return md + [""]


def _improvement_md(rep: Report) -> list[str]:
    if not rep.improvement:
        return []
    md = [
        "## Probability of improvement",
        "",
        "P(row beats column) over pairs of seeds, between configurations when there are "
        f"two or more; against the {pi_name(rep.runs)}: the share of seeds whose policy "
        "beats the PI on the same episodes (ties count half).",
        "",
    ]
    for where, table in rep.improvement.items():
        md += [
            f"Return {where_text(where, rep.runs)}:",
            "",
            markdown_table(table.reset_index(), ["group", *table.columns]),
            "",
        ]
    return md


def _figures_md(rep: Report) -> list[str]:
    md = ["## Figures", ""]
    captions = {
        "learning_curves": "learning curves",
        "traces": f"traces (best group by {model_word(rep.runs)} IQM: {rep.traced})",
        "mean_std": "mean and STD",
        "reality_gap": "reality gap",
        "disagreement": "disagreement",
    }
    for name in FIGURES:
        if rep.figures.get(name) is not None:
            md += [f"![{captions[name]}]({name}.png)", ""]
        elif name in rep.notes:
            md += [f"- {name}: {rep.notes[name]}.", ""]
    return md


def _gap_md(gap: dict[str, Any]) -> list[str]:
    md = ["## Reality gap", ""]
    word = gap.get("model", "PNN")
    if not gap["available"]:
        return md + [
            f"No true plant for this data (a mill's own log): the {word} is all there is, so "
            "no reality-gap figure is drawn."
        ]
    verdict = (
        "would have picked the policy that is best on the true plant"
        if gap["picked_right"]
        else (
            f"would NOT have picked the best policy: its pick scores "
            f"{gap['picked_plant_return']:.1f} on the true plant, the best "
            f"{gap['best_plant_return']:.1f}"
        )
    )
    if gap["n"] >= 3 and math.isfinite(gap["spearman"]):
        rank = (
            f"Across {gap['n']} policies the {word}'s ranking agrees with the true plant's "
            f"with Spearman ρ = {gap['spearman']:.2f}; the {word} {verdict}."
        )
    elif gap["n"] >= 2:
        rank = f"{_rho_text(gap)}; the {word} {verdict}."
    else:
        rank = f"{_rho_text(gap)}; one policy: no ranking to compare."
    return md + [f"{rank} Mean gap (plant − {word} return): {gap['mean_gap']:+.1f}."]
