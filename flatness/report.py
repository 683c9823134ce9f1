"""``flatness-report DIR``: figures, tables and a Markdown report of one run or a sweep.

    flatness-report outputs/2026-12-13/10-00-00          # one run
    flatness-report outputs/multirun/2026-12-13/10-00-00 # a sweep (its job directories)

Runs are grouped by their overrides without the seed (``algo=cql``, ``algo.loss.alpha=20``,
...), so a group is one configuration over its seeds. The figures speak the mill's language:
signals by their tag in the mill's log (``data.columns`` of a historian export, the schema
names for the simulator), a unit on every axis, time in seconds. "The PI" is the factory PI
that made the simulated data, or, for a mill's own data, the tool's generic PI, labelled so
everywhere. "The PNN" below is the runs' learned model: the figures and tables name the one
the runs used (the PNN, the offset-free model, or "the learned model" for a mix). Written to
``DIR/report/``:

* ``learning_curves.png|pdf`` — the return in the PNN model against gradient updates, mean ±
  std over seeds per group, with the PI's return on the same evaluation episodes as
  a baseline and, on the right axis, the same scale as mean |flatness| per sample;
* ``traces.png|pdf`` — one episode of the best group's first seed against the PI from the
  same start, of the headline protocol (steady rolling from the handover, or the paper's
  from a coil start), on the true plant when there is one, else in the PNN (naming the
  logged coil it starts from): signed flatness per reference point beside the four actuator
  setpoints (rolling force, WR bending, IR bending, tilting) with their bounds;
* ``mean_std.png|pdf`` — mean and STD of |flatness| per reference point, PI against each
  group, and their % change against PI with 95 % intervals (paired bootstrap over episodes);
* ``reality_gap.png|pdf`` — every policy's return in the PNN against the true plant, with the
  Spearman rank correlation from 3 policies on; only when there is a true plant;
* ``disagreement.png|pdf`` — the PNN's disagreement along each group's rollouts against
  the disagreement at logged actions;
* ``runs.csv``, ``groups.csv``, ``improvement.csv`` and ``report.md``.

Statistics follow the rliable recommendations (Agarwal et al. 2021), computed with SciPy:
the interquartile mean (IQM) over seeds with a percentile bootstrap 95 % interval
(resampling seeds within each group: one task, so stratified = per group), and the
probability of improvement ``P(X > Y)`` between groups over pairs of seeds (and against the
PI: the share of seeds whose policy beats the PI on the same episodes). ``report.md`` adds
the yardsticks on the true plant and, for a mill's own data, the policies against its logged
behaviour and the behaviour clone of its controller.
"""

from __future__ import annotations

import json
import math
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402
from scipy import stats  # noqa: E402

from flatness import schema  # noqa: E402
from flatness.evaluate import generic_pi  # noqa: E402
from flatness.runs import RunDir, find_runs  # noqa: E402

FIGURES = ("learning_curves", "traces", "mean_std", "reality_gap", "disagreement")
# readable on a screen and printed: nothing below 9 pt
STYLE = {
    "font.size": 10,
    "axes.titlesize": 10,
    "axes.labelsize": 10,
    "xtick.labelsize": 9,
    "ytick.labelsize": 9,
    "legend.fontsize": 9,
    "figure.titlesize": 11,
}
PI_COLOR = "tab:gray"
LIMIT_COLOR = "tab:red"
PALETTE = (
    "tab:blue",
    "tab:orange",
    "tab:green",
    "tab:red",
    "tab:purple",
    "tab:brown",
    "tab:pink",
    "tab:olive",
    "tab:cyan",
)
SHORT = {
    "rolling_force_kN": "rolling force",
    "wr_bending_kN": "WR bending",
    "ir_bending_kN": "IR bending",
    "roll_tilt_mm": "tilting",
}
WHERE = {"pnn": "in the PNN model", "plant": "on the true plant"}
MODEL_WORDS = {"pnn": "PNN", "offset_free": "offset-free model"}


def model_word(runs: pd.DataFrame) -> str:
    """What the runs' learned model is called: ``PNN``, ``offset-free model``, or ``learned
    model`` where the runs used different ones."""
    names = set(runs["model"]) if "model" in runs else {"pnn"}
    return MODEL_WORDS.get(names.pop(), "learned model") if len(names) == 1 else "learned model"


def where_text(where: str, runs: pd.DataFrame) -> str:
    """``in the PNN model`` (or the runs' own model), ``on the true plant``."""
    if where != "pnn":
        return WHERE[where]
    word = model_word(runs)
    return f"in the {word} model" if word == "PNN" else f"in the {word}"


def _overrides(run: RunDir) -> list[str]:
    overrides = run.overrides()
    return [o for o in overrides if not o.startswith(("seed=", "hydra", "paths.", "resume"))]


def group_labels(runs: list[RunDir]) -> list[str]:
    """Each run's overrides that are not the same for every run (the seed left out)."""
    per_run = [_overrides(r) for r in runs]
    common = set.intersection(*(set(o) for o in per_run)) if per_run else set()
    labels = []
    for run, overrides in zip(runs, per_run, strict=True):
        kept = sorted(o for o in overrides if o not in common)
        labels.append(" ".join(kept) or run.summary()["algo"])
    return labels


def load_runs(runs: list[RunDir]) -> pd.DataFrame:
    rows = []
    for run, label in zip(runs, group_labels(runs), strict=True):
        s = run.summary()
        final = s["final"]
        headline = final.get("protocol")  # None: a run from before the protocols
        row: dict[str, Any] = {
            "run": str(run.path),
            "group": label,
            "algo": s["algo"],
            "seed": s["seed"],
            "steps": s["steps"],
            "model": (s.get("pnn") or {}).get("model", "pnn"),
        }
        setting = s.get("eval_setting") or {}
        row["curve_episodes"] = setting.get("curve_episodes")
        row["curve_pi_return"] = setting.get("curve_pi_return")
        row["horizon"] = row["curve_horizon"] = setting.get("steps")
        row["sample_period_s"] = run_signals(s)[1]
        row["protocol"] = headline or "paper"
        row["pi_generic"] = generic_pi(final)  # a mill's own data: the tool's generic PI
        own = (final.get("pnn") or {}).get("steady") or {}  # its own baselines: steady, PNN
        for i, v in enumerate(own.get("policy", {}).get("mean_abs", [])):
            row[f"own_policy_mean_{i + 1}"] = v
        for name in ("logged", "clone"):
            for i, v in enumerate(own.get("baselines", {}).get(name, {}).get("mean_abs", [])):
                row[f"own_{name}_mean_{i + 1}"] = v
        for where in ("pnn", "plant"):
            res = final.get(where)
            if not res:
                continue
            res = res.get(headline, res) if headline else res
            if "horizon" in res:
                row["horizon"] = res["horizon"]
                row["window"] = f"{res['steps'][0]}-{res['steps'][1]}"
            for i, g in enumerate(res.get("gap_closed", [])):
                row[f"{where}_gap_closed_{i + 1}"] = g
            for name, base in res.get("baselines", {}).items():
                for i, v in enumerate(base["mean_abs"]):
                    row[f"{where}_{name}_mean_{i + 1}"] = v
            row[f"{where}_return"] = res["policy"]["return"]
            row[f"{where}_pi_return"] = res["pi"]["return"]
            row[f"{where}_episodes"] = res.get("episodes")
            row["horizon"] = row["horizon"] or res.get("steps")
            ci = res.get("ci95", {})
            for i in range(schema.N_FLATNESS):
                row[f"{where}_mean_change_{i + 1}"] = res["mean_abs_change_pct"][i]
                row[f"{where}_std_change_{i + 1}"] = res["std_abs_change_pct"][i]
                row[f"{where}_policy_mean_{i + 1}"] = res["policy"]["mean_abs"][i]
                row[f"{where}_pi_mean_{i + 1}"] = res["pi"]["mean_abs"][i]
                row[f"{where}_policy_std_{i + 1}"] = res["policy"]["std_abs"][i]
                row[f"{where}_pi_std_{i + 1}"] = res["pi"]["std_abs"][i]
                for stat in ("mean", "std"):
                    if f"{stat}_abs_change_pct" in ci:  # paired bootstrap 95 % interval
                        lo, hi = ci[f"{stat}_abs_change_pct"][i]
                        row[f"{where}_{stat}_change_lo_{i + 1}"] = lo
                        row[f"{where}_{stat}_change_hi_{i + 1}"] = hi
        if "plant_return" in row:
            row["reality_gap"] = row["plant_return"] - row["pnn_return"]  # plant − PNN
        pnn = final.get("pnn", {})
        pnn = {**pnn.get("paper", pnn), "disagreement_logged": pnn.get("disagreement_logged")}
        if "disagreement_mean" in pnn.get("policy", {}):
            row["disagreement"] = pnn["policy"]["disagreement_mean"]
            row["disagreement_pi"] = pnn["pi"].get("disagreement_mean")
            row["disagreement_logged_p95"] = (pnn.get("disagreement_logged") or {}).get("p95")
            row["disagreement_reference"] = max(
                row["disagreement_logged_p95"] or 0.0, pnn["pi"].get("disagreement_p95", 0.0)
            )
        steady_model = (final.get("pnn") or {}).get("steady") or {}
        if "ood" in steady_model.get("policy", {}):
            row["ood_share"] = steady_model["policy"]["ood"]["share"]
            row["ood_share_pi"] = steady_model["pi"].get("ood", {}).get("share")
            row["ood_warning"] = steady_model.get("ood_warning")
        vs = own.get("versus", {}).get("clone")
        for i, v in enumerate(vs["mean_abs_change_pct"] if vs else []):
            lo, hi = vs["ci95"]["mean_abs_change_pct"][i]
            row[f"own_vs_clone_change_{i + 1}"] = v
            row[f"own_vs_clone_change_lo_{i + 1}"], row[f"own_vs_clone_change_hi_{i + 1}"] = lo, hi
        rows.append(row)
    return pd.DataFrame(rows)


def pi_name(runs: pd.DataFrame) -> str:
    """What the runs' PI is: the factory PI that made the simulated data, or, for a mill's
    own data, the tool's generic PI, which is not the mill's controller."""
    return pi_label("pi_generic" in runs and bool(runs["pi_generic"].any()))


def pi_label(generic: bool) -> str:
    """The PI's name in figures and tables (see :func:`pi_name`)."""
    return "generic PI (not the mill's)" if generic else "factory PI"


def run_signals(summary: dict[str, Any]) -> tuple[list[dict[str, Any]], float | None]:
    """The run's signals (tag in the mill's log, unit, bounds) and its sample period [s].

    From the summary's ``traces`` entry; a run from before it was stored falls back to its
    dataset's ``meta.json`` (when still there) and the schema."""
    tr = summary.get("traces") or {}
    if tr.get("signals"):
        return tr["signals"], tr.get("sample_period_s")
    meta_path = Path(summary.get("dataset", "")) / "meta.json"
    meta = json.loads(meta_path.read_text()) if meta_path.is_file() else {}
    columns = (meta.get("source", {}).get("config") or {}).get("columns") or {}
    bounds = {
        e["name"]: e
        for e in meta.get("schema", {}).get("flatness", [])
        + meta.get("schema", {}).get("actions", [])
    }
    signals = [
        {
            "name": sig.name,
            "kind": "flatness" if sig in schema.FLATNESS else "action",
            "tag": columns.get(sig.name) or sig.name,
            "unit": sig.unit,
            "low": bounds.get(sig.name, {}).get("low", sig.low),
            "high": bounds.get(sig.name, {}).get("high", sig.high),
            "description": sig.description,
        }
        for sig in schema.FLATNESS + schema.ACTUATORS
    ]
    return signals, meta.get("sample_period_s")


def natural_key(label: str) -> list[Any]:
    """Sort ``alpha=2.5`` before ``alpha=10``: numbers compare as numbers."""
    parts = re.split(r"(-?\d+(?:\.\d+)?)", label)
    return [(0, float(p)) if re.fullmatch(r"-?\d+(?:\.\d+)?", p) else (1, p) for p in parts]


def ordered_groups(runs: pd.DataFrame) -> list[str]:
    return sorted(runs["group"].unique(), key=natural_key)


def group_colors(runs: pd.DataFrame) -> dict[str, str]:
    """One colour per group, the same in every figure (grey is the PI's)."""
    return {g: PALETTE[i % len(PALETTE)] for i, g in enumerate(ordered_groups(runs))}


def iqm(x: np.ndarray) -> float:
    return float(stats.trim_mean(np.asarray(x, dtype=float), 0.25))


def iqm_interval(x: np.ndarray, seed: int = 0) -> tuple[float, float]:
    """Percentile bootstrap 95 % interval of the IQM over seeds (degenerate for one seed)."""
    x = np.asarray(x, dtype=float)
    if len(x) < 2 or np.allclose(x, x[0]):
        return float(x[0]), float(x[0])
    res = stats.bootstrap(
        (x,), iqm, n_resamples=2000, method="percentile", random_state=np.random.default_rng(seed)
    )
    return float(res.confidence_interval.low), float(res.confidence_interval.high)


def probability_of_improvement(x: np.ndarray, y: np.ndarray) -> float:
    """``P(X > Y)`` over all pairs of seeds, ties counting half (Mann-Whitney)."""
    x, y = np.asarray(x, float)[:, None], np.asarray(y, float)[None, :]
    return float(((x > y) + 0.5 * (x == y)).mean())


def group_table(runs: pd.DataFrame) -> pd.DataFrame:
    rows = []
    for name in ordered_groups(runs):
        g = runs[runs.group == name]
        row: dict[str, Any] = {"group": name, "seeds": len(g)}
        for where in ("pnn", "plant"):
            col = f"{where}_return"
            if col not in g or g[col].isna().all():
                continue
            lo, hi = iqm_interval(g[col].to_numpy())
            pi = g[f"{where}_pi_return"]
            row.update(
                {
                    f"{where}_return_iqm": iqm(g[col].to_numpy()),
                    f"{where}_ci_low": lo,
                    f"{where}_ci_high": hi,
                    f"{where}_pi_return": float(pi.mean()),
                    f"{where}_p_beats_pi": float((g[col] > pi).mean()),
                }
            )
            for i in range(schema.N_FLATNESS):
                row[f"{where}_mean_change_{i + 1}"] = float(
                    g[f"{where}_mean_change_{i + 1}"].mean()
                )
                row[f"{where}_std_change_{i + 1}"] = float(g[f"{where}_std_change_{i + 1}"].mean())
        rows.append(row)
    return pd.DataFrame(rows)


def improvement_table(runs: pd.DataFrame, where: str = "pnn") -> pd.DataFrame:
    """``P(row beats column)`` over seed pairs, between groups when there are at least two,
    and against the PI (column :func:`pi_name`: each seed's policy against the PI on
    the same episodes, ties counting half). Empty when ``where`` has no returns."""
    col = f"{where}_return"
    if col not in runs or runs[col].isna().all():
        return pd.DataFrame()
    groups = ordered_groups(runs)
    table = pd.DataFrame(index=pd.Index(groups, name="group"), dtype=float)
    if len(groups) >= 2:
        for b in groups:
            xb = runs.loc[runs.group == b, col].to_numpy()
            table[b] = [
                float("nan")
                if a == b
                else probability_of_improvement(runs.loc[runs.group == a, col].to_numpy(), xb)
                for a in groups
            ]
    beats = []
    for a in groups:
        g = runs[runs.group == a]
        x, y = g[col].to_numpy(float), g[f"{where}_pi_return"].to_numpy(float)
        beats.append(float(((x > y) + 0.5 * (x == y)).mean()))
    table[pi_name(runs)] = beats
    return table


# ------------------------------------------------------------------------------ figures
def _save(fig: Figure, out: Path, name: str) -> None:
    for ext in ("png", "pdf"):
        fig.savefig(out / f"{name}.{ext}", dpi=120)
    plt.close(fig)


def _unique(values: pd.Series) -> Any:
    """The one value of a column (None when it is missing, empty or not the same for all)."""
    v = values.dropna().unique() if values is not None else []
    return v[0] if len(v) == 1 else None


def _column(runs: pd.DataFrame, name: str) -> pd.Series:
    return runs[name] if name in runs else pd.Series(dtype=float)


def _seconds(steps: int | None, dt: float | None) -> str:
    return f" ({steps * dt:.3g} s)" if steps and dt else ""


def panel_title(sig: dict[str, Any]) -> str:
    """``tag: what it is``, e.g. ``flatness_1: reference point 1 (drive-side edge)``."""
    what = sig["description"].replace("flatness at ", "")
    return f"{sig['tag']}: {what}"


def _position(sig: dict[str, Any]) -> str:
    """Where across the strip width, short: ``DS edge`` (drive side), ``OS quarter``, ..."""
    m = re.search(r"\(([^)]*)\)", sig["description"])
    where = m.group(1) if m else sig["name"]
    return where.replace("drive-side", "DS").replace("operator-side", "OS")


def fig_learning_curves(runs: pd.DataFrame) -> Figure:
    """Return in the PNN against updates per group, with the PI's return on the same
    evaluation episodes as a horizontal baseline."""
    colors = group_colors(runs)
    episodes = _unique(_column(runs, "curve_episodes"))
    horizon = _unique(_column(runs, "curve_horizon")) or _unique(_column(runs, "horizon"))
    dt = _unique(_column(runs, "sample_period_s"))
    with plt.rc_context(STYLE):
        fig, ax = plt.subplots(figsize=(8.5, 4.8), layout="constrained")
        for name in ordered_groups(runs):
            g = runs[runs.group == name]
            curves = []
            for run in g["run"]:
                curves.append(RunDir(run).eval_curve())
            frame = pd.concat(curves, axis=1)
            mean = frame.mean(axis=1)
            n = frame.shape[1]
            label = name if n == 1 else f"{name}: mean ± std over {n} seeds"
            ax.plot(mean.index, mean.values, color=colors[name], marker="o", ms=3, label=label)
            if n > 1:
                std = frame.std(axis=1)
                ax.fill_between(
                    mean.index, mean - std, mean + std, color=colors[name], alpha=0.2, lw=0
                )
        pis = _column(runs, "curve_pi_return").dropna()
        if len(pis) and np.allclose(pis, pis.iloc[0]):
            ax.axhline(
                pis.iloc[0],
                color=PI_COLOR,
                ls="--",
                lw=1.5,
                label=f"{pi_name(runs)}, same episodes ({pis.iloc[0]:.1f})",
            )
        elif len(pis):  # the groups were evaluated on different episodes or models
            for name in ordered_groups(runs):
                v = runs.loc[runs.group == name, "curve_pi_return"].dropna()
                if len(v):
                    ax.axhline(
                        v.mean(),
                        color=colors[name],
                        ls="--",
                        lw=1,
                        label=f"{pi_name(runs)}, {name}'s episodes ({v.mean():.1f})",
                    )
        ax.set_xlabel("training progress [gradient updates]")
        ax.set_ylabel("return = −Σ mean |flatness| [I]")
        if horizon:
            h = float(horizon)
            sec = ax.secondary_yaxis("right", functions=(lambda r: -r / h, lambda m: -m * h))
            sec.set_ylabel("mean |flatness| per sample [I]")
        what = (
            f"{int(episodes)} episodes × {int(horizon)} samples{_seconds(horizon, dt)}, "
            "the same starts at every evaluation"
            if episodes and horizon
            else f"evaluation episodes {where_text('pnn', runs)}"
        )
        ax.set_title(
            f"Learning curves {where_text('pnn', runs)} of the mill (higher is better)\n{what}"
        )
        ax.grid(alpha=0.3)
        ax.legend(loc="best")
    return fig


def best_group(groups: pd.DataFrame) -> str:
    return str(groups.sort_values("pnn_return_iqm", ascending=False)["group"].iloc[0])


def fig_traces(run: Path, label: str) -> Figure | None:
    """One episode of ``run``'s policy against the PI from the same start: signed flatness
    per reference point (left) beside the actuator setpoints with their bounds (right), of
    the headline protocol (steady rolling where the run has its traces, else the paper's 50
    steps from a coil start). None when the run stored no traces (no comparison with PI)."""
    tr = RunDir(run).traces()
    if tr is None:
        return None
    summary = RunDir(run).summary()
    signals, dt = run_signals(summary)
    info = summary.get("traces") or {}
    where = "plant" if "plant_policy_flatness" in tr else "pnn"
    key, steady, first, head = _trace_window(tr, summary, where)
    k = int(info.get("episode", 0))
    unit, scale = ("s", dt) if dt else ("samples", 1.0)
    flat = {who: tr[f"{key}_{who}_flatness"][k] for who in ("pi", "policy")}
    n_episodes, horizon = tr[f"{key}_policy_flatness"].shape[:2]
    t = (first + np.arange(1, horizon + 1)) * scale  # flatness measured after each step
    if f"{key}_initial_observation" in tr:  # the common start, at t = first
        start = tr[f"{key}_initial_observation"][k, : schema.N_FLATNESS]
        flat = {who: np.vstack([start, v]) for who, v in flat.items()}
        t = (first + np.arange(0, horizon + 1)) * scale
    actions = (
        {who: tr[f"{key}_{who}_action"][k] for who in ("pi", "policy")}
        if f"{key}_policy_action" in tr
        else None
    )
    pi = pi_label(generic_pi(summary["final"]))
    style = {
        "pi": {"color": PI_COLOR, "label": pi, "lw": 1.6},
        "policy": {"color": PALETTE[0], "label": f"policy: {label}", "lw": 1.6},
    }
    flat_sigs = [s for s in signals if s["kind"] == "flatness"]
    act_sigs = [s for s in signals if s["kind"] == "action"]
    with plt.rc_context(STYLE):
        ncols = 2 if actions is not None else 1
        fig, axes = plt.subplots(
            4,
            ncols,
            figsize=(6.2 * ncols + 1, 10),
            sharex=True,
            squeeze=False,
            layout="constrained",
        )
        for ax in axes.flat:
            if head and head[1] > head[0]:
                ax.axvspan(
                    head[0] * scale,
                    head[1] * scale,
                    color="0.92",
                    lw=0,
                    label="head end: PI holds its presets",
                )
            ax.grid(alpha=0.3)
        for i, sig in enumerate(flat_sigs):
            ax = axes[i, 0]
            for who in ("pi", "policy"):
                ax.plot(t, flat[who][:, i], **style[who])
            ax.axhline(0, color="k", lw=0.6)
            ax.set_title(panel_title(sig))
            ax.set_ylabel(f"flatness [{sig['unit']}]")
        if actions is not None:
            ta = (first + np.arange(0, horizon + 1)) * scale  # setpoint k: from t_k to t_k+1
            _plot_setpoints(axes[:, 1], ta, actions, act_sigs, style)
        for ax in axes[-1]:
            ax.set_xlabel(f"time [{unit}]")
        _shared_legend(fig, axes)
        period = f", {horizon} samples × {dt:.3g} s" if dt else f", {horizon} samples"
        word = MODEL_WORDS.get((summary.get("pnn") or {}).get("model", "pnn"), "PNN")
        model = f"{word} model" if word == "PNN" else word
        head_line, coil = _trace_origin(where, info, dt, unit, first if steady else None, model)
        missing = "" if actions is not None else " (this run stored no actuator setpoints)"
        fig.suptitle(
            f"{head_line}\n{pi} against the policy, same start and noise{missing}"
            f"\n{coil}, episode {k + 1} of {n_episodes}{period}"
        )
    return fig


def _trace_window(tr, summary: dict[str, Any], where: str):
    """Which traced episode the figure shows: ``(traces key, steady?, the coil sample it
    starts at, the head end's samples or None)``; steady rolling where it is the headline and
    the run stored its traces (from the handover; in the PNN from the logged state's own
    sample), else the paper protocol's episode from a coil start."""
    final, info = summary["final"], summary.get("traces") or {}
    if final.get("protocol") == "steady" and f"{where}_steady_pi_flatness" in tr:
        first = final[where]["steady"]["steps"][0]  # the handover
        logged = ((info.get("steady") or {}).get("pnn") or {}).get("start")
        if where == "pnn" and logged:
            first = int(logged["step"])
        return f"{where}_steady", True, first, None
    res = final.get(where, {})
    res = res.get("paper", res)
    return where, False, 0, res.get("phases", {}).get("head", {}).get("steps")


def _plot_setpoints(axes, t, actions, signals, style) -> None:
    """Each actuator's setpoint of PI and policy as a step trace, with its bounds."""
    for j, (ax, sig) in enumerate(zip(axes, signals, strict=True)):
        for who in ("pi", "policy"):
            a = actions[who][:, j]
            ax.step(t, np.append(a, a[-1]), where="post", **style[who])
        for b in (sig["low"], sig["high"]):
            ax.axhline(b, color=LIMIT_COLOR, ls="--", lw=1, label="actuator bound")
        both = np.concatenate([actions["pi"][:, j], actions["policy"][:, j]])
        lo, hi = min(both.min(), sig["low"]), max(both.max(), sig["high"])
        ax.set_ylim(lo - 0.06 * (hi - lo), hi + 0.06 * (hi - lo))
        ax.set_title(f"{panel_title(sig)}, setpoint")
        ax.set_ylabel(f"{SHORT.get(sig['name'], sig['name'])} [{sig['unit']}]")


def _shared_legend(fig: Figure, axes) -> None:
    """One legend below the figure with every label of its panels, once each."""
    handles: dict[str, Any] = {}
    for ax in axes.flat:
        for h, lab in zip(*ax.get_legend_handles_labels(), strict=True):
            handles.setdefault(lab, h)
    fig.legend(list(handles.values()), list(handles), loc="outside lower center", ncol=len(handles))


def _trace_origin(
    where: str,
    info: dict[str, Any],
    dt: float | None,
    unit: str,
    handover: int | None = None,
    model: str = "PNN model",
):
    """The title's first line and where the traced episode comes from (``handover``: the
    sample where a steady-rolling episode starts; None: the paper's, from a coil start)."""
    steady = handover is not None
    protocol = "steady rolling" if steady else "from a coil start"
    if where == "plant":
        seed = (info.get("plant") or {}).get("start", {}).get("env_seed")
        coil = "a simulated coil" + (f" (MillEnv seed {seed})" if seed is not None else "")
        if steady:
            coil += f", every controller taking over at sample {handover} from the same PI head end"
        return f"One episode on the true plant (the simulated mill), {protocol}", coil
    start = ((info.get("steady") if steady else info) or {}).get("pnn", {}).get("start")
    if steady and not start:  # a run from before the steady episode's start was recorded
        return f"One episode in the {model} of the mill (a model rollout), {protocol}", (
            f"a logged test-coil state at sample >= {handover}"
        )
    if start:
        at = start["step"] * dt if dt else start["step"]
        coil = f"logged coil {start['coil_id']} from t = {at:.3g} {unit} into the coil"
        if steady:
            coil += ", every controller warm-started from the setpoints logged there"
    else:
        coil = "a logged coil start"
    return f"One episode in the {model} of the mill (a model rollout), {protocol}", coil


def _where(runs: pd.DataFrame) -> str:
    return "plant" if "plant_return" in runs and runs["plant_return"].notna().any() else "pnn"


def fig_mean_std(runs: pd.DataFrame, signals: list[dict[str, Any]]) -> Figure:
    """Mean and STD of |flatness| per reference point, PI against each group (top), and
    their % change against PI with the paired bootstrap 95 % intervals (bottom)."""
    where = _where(runs)
    names = ordered_groups(runs)
    colors = group_colors(runs)
    flat_sigs = [s for s in signals if s["kind"] == "flatness"]
    ticks = [f"{s['tag']}\n{_position(s)}" for s in flat_sigs]
    x = np.arange(schema.N_FLATNESS)
    episodes = _unique(_column(runs, f"{where}_episodes"))
    horizon = _unique(_column(runs, "horizon"))
    size = f", {int(episodes)} episodes × {int(horizon)} samples" if episodes and horizon else ""
    with plt.rc_context(STYLE):
        fig, axes = plt.subplots(2, 2, figsize=(12, 8), layout="constrained")
        width = 0.8 / (len(names) + 1)
        for col, (stat, word) in enumerate((("mean", "mean"), ("std", "STD"))):
            ax = axes[0, col]
            pi = [runs[f"{where}_pi_{stat}_{i + 1}"].mean() for i in range(schema.N_FLATNESS)]
            ax.bar(x, pi, width, label=pi_name(runs), color=PI_COLOR)
            for j, name in enumerate(names):
                g = runs[runs.group == name]
                v = [g[f"{where}_policy_{stat}_{i + 1}"].mean() for i in range(schema.N_FLATNESS)]
                ax.bar(x + (j + 1) * width, v, width, label=name, color=colors[name])
            ax.set_xticks(x + width * len(names) / 2, ticks)
            ax.set_ylabel(f"{word} of |flatness| [I]")
            ax.set_title(
                f"{word[0].upper() + word[1:]} of |flatness| {where_text(where, runs)}{size}"
            )
            ax.grid(axis="y", alpha=0.3)
            ax.legend(loc="best")
            _change_panel(axes[1, col], runs, where, stat, word, ticks)
    return fig


def _change_panel(
    ax, runs: pd.DataFrame, where: str, stat: str, word: str, ticks: list[str]
) -> None:
    """The % change of the ``stat`` of |flatness| against PI per group, with the paired
    bootstrap 95 % intervals as whiskers and the value on each bar."""
    names, colors = ordered_groups(runs), group_colors(runs)
    x = np.arange(schema.N_FLATNESS)
    w2 = 0.8 / len(names)
    intervals = False
    for j, name in enumerate(names):
        g = runs[runs.group == name]
        v = np.array([g[f"{where}_{stat}_change_{i + 1}"].mean() for i in range(schema.N_FLATNESS)])
        lo_cols = [f"{where}_{stat}_change_lo_{i + 1}" for i in range(schema.N_FLATNESS)]
        err = None
        if all(c in g for c in lo_cols) and g[lo_cols].notna().all().all():
            lo = np.array([g[c].min() for c in lo_cols])
            hi = np.array([g[c.replace("_lo_", "_hi_")].max() for c in lo_cols])
            err = np.vstack([np.clip(v - lo, 0, None), np.clip(hi - v, 0, None)])
            intervals = True
        xs = x + (j - (len(names) - 1) / 2) * w2
        bars = ax.bar(
            xs,
            v,
            w2,
            yerr=err,
            capsize=4,
            color=colors[name],
            label=name,
            error_kw={"lw": 1.2},
        )
        for b, val in zip(bars, v, strict=True):
            up = val < 0  # the label on the other side of zero than the bar
            ax.annotate(
                f"{val:+.0f} %",
                (b.get_x() + b.get_width() / 2, 0),
                xytext=(0, 3 if up else -3),
                textcoords="offset points",
                ha="center",
                va="bottom" if up else "top",
                fontsize=9,
            )
    ax.axhline(0, color="k", lw=0.8)
    lo, hi = ax.get_ylim()  # room for the labels on both sides of zero
    ax.set_ylim(min(lo, -0.12 * (hi - lo)), max(hi, 0.12 * (hi - lo)))
    ax.set_xticks(x, ticks)
    ax.set_ylabel(f"change of the {word} against PI [%]")
    seeds = runs.groupby("group").size().max()
    note = ""
    if intervals and seeds == 1:
        note = "\nwhiskers: 95 % interval, paired bootstrap over episodes"
    elif intervals:
        note = "\nwhiskers: outermost bounds of the seeds' 95 % intervals"
    ax.set_title(f"Change of the {word} against PI (< 0: flatter){note}")
    ax.grid(axis="y", alpha=0.3)
    if len(names) > 1:
        ax.legend(loc="best")


def reality_gap(runs: pd.DataFrame) -> dict[str, Any]:
    """Does the PNN rank the policies as the true plant does? (``available``: a true plant)."""
    if "plant_return" not in runs or runs["plant_return"].isna().all():
        return {"available": False}
    r = runs.dropna(subset=["plant_return"])
    rho = float("nan")
    if len(r) >= 3:
        rho = float(stats.spearmanr(r["pnn_return"], r["plant_return"]).statistic)
    best_pnn = r.loc[r["pnn_return"].idxmax()]
    best_plant = r.loc[r["plant_return"].idxmax()]
    return {
        "available": True,
        "spearman": rho,
        "n": len(r),
        "picked_by_pnn": best_pnn["run"],
        "best_on_plant": best_plant["run"],
        "picked_right": bool(best_pnn["run"] == best_plant["run"]),
        "picked_plant_return": float(best_pnn["plant_return"]),
        "best_plant_return": float(best_plant["plant_return"]),
        "mean_gap": float((r["plant_return"] - r["pnn_return"]).mean()),
        "model": model_word(runs),
    }


def _rho_text(gap: dict[str, Any]) -> str:
    if gap["n"] < 3:
        return f"Spearman ρ: needs ≥ 3 runs (here {gap['n']})"
    if not math.isfinite(gap["spearman"]):
        return f"Spearman ρ undefined: the returns are all tied ({gap['n']} policies)"
    return f"Spearman ρ = {gap['spearman']:.2f} over {gap['n']} policies"


def fig_reality_gap(runs: pd.DataFrame, gap: dict[str, Any]) -> Figure | None:
    """Each policy's return in the PNN against the true plant; None without a true plant."""
    if not gap["available"]:
        return None
    r = runs.dropna(subset=["plant_return"])
    colors = group_colors(runs)
    word = model_word(runs)
    with plt.rc_context(STYLE):
        fig, ax = plt.subplots(figsize=(6.5, 5.5), layout="constrained")
        for name in ordered_groups(r):
            g = r[r.group == name]
            ax.scatter(g["pnn_return"], g["plant_return"], label=name, s=30, color=colors[name])
        ax.scatter(
            r["pnn_pi_return"].mean(),
            r["plant_pi_return"].mean(),
            marker="*",
            s=160,
            color=PI_COLOR,
            edgecolor="k",
            label="factory PI",
            zorder=3,
        )
        limits = []
        for a, b in (("pnn_return", "pnn_pi_return"), ("plant_return", "plant_pi_return")):
            v = np.concatenate([r[a], r[b]])  # zoomed on the points: the ranking is the point
            pad = 0.08 * (v.max() - v.min() or abs(v.max()) or 1.0)
            limits.append((v.min() - pad, v.max() + pad))
        (x0, x1), (y0, y1) = limits
        if max(x0, y0) < min(x1, y1):  # the diagonal crosses the view (not for a large gap)
            ax.plot(
                [max(x0, y0), min(x1, y1)],
                [max(x0, y0), min(x1, y1)],
                "k--",
                lw=0.8,
                label=f"plant = {word}",
            )
        ax.set_xlim(*limits[0])
        ax.set_ylim(*limits[1])
        ax.set_xlabel(f"return {where_text('pnn', runs)} [I]")
        ax.set_ylabel("return on the true plant [I]")
        ax.set_title(
            f"Does the {word} rank policies as the plant does?\n{_rho_text(gap)}; mean "
            f"gap plant − {word} {gap['mean_gap']:+.1f} I"
        )
        ax.grid(alpha=0.3)
        ax.legend(loc="best")
    return fig


def ood_warnings(runs: pd.DataFrame) -> list[str]:
    """The out-of-data warnings of the runs' steady rollouts in the learned model
    (:mod:`flatness.ood`), one per run that has one."""
    if "ood_warning" not in runs:
        return []
    return [
        f"{r.group} seed {r.seed}: {r.ood_warning}"
        for r in runs.itertuples()
        if isinstance(r.ood_warning, str) and r.ood_warning
    ]


def fig_disagreement(runs: pd.DataFrame) -> tuple[Figure | None, list[str]]:
    """Mean PNN disagreement along each group's rollouts against the data's own 95th
    percentile; None when the runs stored no disagreement."""
    warnings: list[str] = []
    if "disagreement" not in runs or runs["disagreement"].isna().all():
        return None, warnings
    names = ordered_groups(runs)
    colors = group_colors(runs)
    means = [runs[runs.group == n]["disagreement"].mean() for n in names]
    ref = runs["disagreement_reference"].max()
    pi = runs["disagreement_pi"].mean()
    for n, m in zip(names, means, strict=True):
        if m > ref:
            warnings.append(
                f"{n}: mean disagreement {m:.3f} I exceeds the 95th percentile "
                f"on the data ({ref:.3f} I, logged actions and PI rollouts): "
                f"its {model_word(runs)} scores are less trustworthy"
            )
    with plt.rc_context(STYLE):
        fig, ax = plt.subplots(
            figsize=(max(6.0, 1.0 + 0.9 * len(names)), 4.2), layout="constrained"
        )
        ax.bar(
            range(len(names)),
            means,
            0.6,
            color=[colors[n] for n in names],
            label="policy rollouts (mean)",
        )
        ax.set_xlim(-0.7, len(names) - 0.3)
        ax.set_ylim(0, 1.45 * max(*means, ref, pi))  # room for the legend above the bars
        ax.axhline(ref, color=LIMIT_COLOR, ls="--", label="95th percentile on the data")
        ax.axhline(pi, color=PI_COLOR, ls=":", lw=2, label=f"{pi_name(runs)} rollouts (mean)")
        ax.set_xticks(
            range(len(names)),
            names,
            rotation=30 if len(names) > 3 else 0,
            ha="right" if len(names) > 3 else "center",
        )
        ax.set_ylabel(f"{model_word(runs)} disagreement [I]")
        ax.set_title(
            f"Model uncertainty along the evaluation rollouts {where_text('pnn', runs)}\n"
            "above the red line: the policy drives the model beyond the data"
        )
        ax.grid(axis="y", alpha=0.3)
        ax.legend(loc="upper center", ncol=2)
    return fig, warnings


# ------------------------------------------------------------------------------- report
def _fmt(v: Any) -> str:
    if isinstance(v, float | np.floating):
        return "–" if math.isnan(v) else f"{v:.3g}" if abs(v) < 1e4 else f"{v:.0f}"
    return str(v)


def markdown_table(df: pd.DataFrame, columns: list[str]) -> str:
    cols = [c for c in columns if c in df]
    lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    for _, r in df.iterrows():
        lines.append("| " + " | ".join(_fmt(r[c]) for c in cols) + " |")
    return "\n".join(lines)


def change_table(runs: pd.DataFrame, signals: list[dict[str, Any]]) -> str:
    """% change of mean / STD of |flatness| against PI per group, where and reference point,
    mean over seeds with the 95 % interval (the outermost over seeds)."""
    tags = [s["tag"] for s in signals if s["kind"] == "flatness"]
    lines = [
        "| group | where | statistic | " + " | ".join(tags) + " |",
        "|" + "---|" * (3 + len(tags)),
    ]
    for name in ordered_groups(runs):
        g = runs[runs.group == name]
        for where in ("pnn", "plant"):
            if f"{where}_return" not in g or g[f"{where}_return"].isna().all():
                continue
            for stat in ("mean", "std"):
                cells = []
                for i in range(1, schema.N_FLATNESS + 1):
                    cell = f"{g[f'{where}_{stat}_change_{i}'].mean():+.1f}"
                    lo, hi = f"{where}_{stat}_change_lo_{i}", f"{where}_{stat}_change_hi_{i}"
                    if lo in g and g[lo].notna().all():
                        cell += f" [{g[lo].min():+.1f}, {g[hi].max():+.1f}]"
                    cells.append(cell)
                lines.append(
                    f"| {name} | {where_text(where, runs)} | {stat.replace('std', 'STD')} | "
                    + " | ".join(cells)
                    + " |"
                )
    return "\n".join(lines)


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
    "oracle": "oracle: one-step MPC on the true plant (upper bound)",
    "hold": "holding the setpoints (lower bound)",
}


def _md_row(label: str, values) -> str:
    """One row of a Markdown table of per-state values."""
    return f"| {label} | " + " | ".join(_fmt(v) for v in values) + " |"


def _own_data_md(runs: pd.DataFrame, signals: list[dict[str, Any]]) -> list[str]:
    """A mill's own data (no true plant, no known controller): each group's policy beside
    the mill's logged behaviour and the behaviour clone of its controller in the learned
    model, steady rolling, and the policy's change against the clone."""
    if not bool(runs.get("pi_generic", pd.Series(dtype=bool)).any()):
        return []
    if "own_policy_mean_1" not in runs:  # the test coils were too short for steady rolling
        return []
    n = schema.N_FLATNESS
    md = [
        "## Against the mill's own controller (steady rolling in the learned model)",
        "",
        "The generic PI of `flatness.plant.pi` is not this mill's controller. The mill's "
        "baselines: its logged behaviour (the logged |flatness − target| over the same "
        "test-coil windows) and a behaviour clone of its logged controller (config `clone`, "
        "`eval.clone_steps` updates) played in the same learned model from the same states. "
        "Mean |flatness − target| [I]; the policies' rows are means over seeds; change "
        "against the clone [%] with the paired bootstrap 95 % interval (outermost over seeds).",
        "",
        "| | " + " | ".join(s["tag"] for s in signals if s["kind"] == "flatness") + " |",
        "|---" * (n + 1) + "|",
    ]

    for name, label in (("logged", "logged behaviour"), ("clone", "behaviour clone")):
        if f"own_{name}_mean_1" in runs:
            md.append(_md_row(label, [runs[f"own_{name}_mean_{i + 1}"].mean() for i in range(n)]))
    for name in ordered_groups(runs):
        g = runs[runs.group == name]
        md.append(_md_row(f"**{name}**", [g[f"own_policy_mean_{i + 1}"].mean() for i in range(n)]))
        if "own_vs_clone_change_1" in g and g["own_vs_clone_change_1"].notna().all():
            cells = [
                f"{g[f'own_vs_clone_change_{i}'].mean():+.1f} "
                f"[{g[f'own_vs_clone_change_lo_{i}'].min():+.1f}, "
                f"{g[f'own_vs_clone_change_hi_{i}'].max():+.1f}]"
                for i in range(1, n + 1)
            ]
            md.append(f"| {name}: change vs clone [%] | " + " | ".join(cells) + " |")
    return md + [""]


def _yardsticks_md(runs: pd.DataFrame) -> list[str]:
    """The headline protocol on the true plant: each group's policy beside the yardsticks
    (mean |flatness - target| per reference point, means over seeds) and the share of the
    PI -> oracle gap it closes."""
    if "plant_oracle_mean_1" not in runs:
        return []
    n = schema.N_FLATNESS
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
    for name in ("pi_quiet", "pi_retuned", "oracle", "hold"):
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
        if "plant_gap_closed_1" in g:
            gap = [g[f"plant_gap_closed_{i + 1}"].mean() for i in range(n)]
            md.append(_md_row(f"{name}: gap closed", gap))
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
