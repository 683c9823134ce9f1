"""The traces: one episode of a policy against the PI from the same start, signed flatness
per reference point beside the actuator setpoints with their bounds (five zones or more, and
more than four actuators, as maps).
"""

from __future__ import annotations

import warnings
from pathlib import Path
from typing import Any

import matplotlib
import matplotlib.pyplot as plt
import numpy as np
from matplotlib.figure import Figure

from flatness.evaluation.results import generic_pi
from flatness.report.frame import run_signals
from flatness.report.style import (
    LIMIT_COLOR,
    MODEL_WORDS,
    PALETTE,
    PI_COLOR,
    STYLE,
    panel_title,
    pi_label,
)
from flatness.runs import RunDir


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
        start = tr[f"{key}_initial_observation"][k, : flat["pi"].shape[-1]]
        # a zone off the strip (a measuring roll's: no value on any step) has none at the
        # start either (the observation holds the target there)
        start = np.where(np.isnan(flat["pi"]).all(0), np.nan, start)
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
        maps = len(flat_sigs) >= MAP_ZONES
        many = actions is not None and len(act_sigs) > 4  # more than the panels: as maps
        fig, axes, timed = _grid(2 if actions is not None else 1, maps, many)
        for ax in axes.flat:
            if head and head[1] > head[0] and ax in timed:
                ax.axvspan(
                    head[0] * scale,
                    head[1] * scale,
                    color="0.92",
                    lw=0,
                    label="head end: PI holds its presets",
                )
            ax.grid(alpha=0.3)
        (_flatness_maps if maps else _flatness_lines)(fig, axes[:, 0], t, flat, flat_sigs, style)
        if actions is not None:
            ta = (first + np.arange(0, horizon + 1)) * scale  # setpoint k: from t_k to t_k+1
            if many:
                _setpoint_maps(fig, axes[:, 1], ta[:-1], actions, act_sigs, style)
            else:
                _plot_setpoints(axes[:, 1], ta, actions, act_sigs, style)
        for ax in axes[-1] if not maps else (axes[1, 0], *axes[-1, 1:]):
            if ax in timed:
                ax.set_xlabel(f"time [{unit}]")
        if many:
            axes[1, 1].set_xlabel(f"time [{unit}]")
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


MAP_ZONES = 5  # from this many zones on, the flatness is a map, zones across the width


def _grid(ncols: int, maps: bool, setpoint_maps: bool = False):
    """The figure's 4 x ``ncols`` panels and those whose x axis is time (shared): all of
    them, but the profiles across the width beside the flatness maps and the per-actuator
    panels beside the setpoints' maps."""
    fig, axes = plt.subplots(
        4,
        ncols,
        figsize=(6.2 * ncols + 1, 10),
        sharex=not (maps or setpoint_maps),
        squeeze=False,
        layout="constrained",
    )
    other = [axes[2, 0], axes[3, 0]] if maps else []
    other += [axes[2, 1], axes[3, 1]] if setpoint_maps else []
    timed = [ax for ax in axes.flat if all(ax is not o for o in other)]
    if maps or setpoint_maps:
        for ax in timed[1:]:
            ax.sharex(timed[0])
    return fig, axes, timed


def _flatness_lines(fig: Figure, axes, t, flat, signals, style) -> None:
    """The signed flatness of PI and policy at each of (at most four) zones."""
    for i, sig in enumerate(signals):
        ax = axes[i]
        for who in ("pi", "policy"):
            ax.plot(t, flat[who][:, i], **style[who])
        ax.axhline(0, color="k", lw=0.6)
        ax.set_title(panel_title(sig))
        ax.set_ylabel(f"flatness [{sig['unit']}]")


def _flatness_maps(fig: Figure, axes, t, flat, signals, style) -> None:
    """Where four lines no longer serve: the flatness of PI and policy as maps (zones
    across the width against time, one colour scale), the mean |flatness| across the width
    over the episode, and the profile across the width at its first and last sample; a
    zone off the strip (a measuring roll's, NaN) grey in the maps, left out of the lines."""
    pos = np.array([s.get("position", i) for i, s in enumerate(signals)], dtype=float)
    unit = signals[0]["unit"]
    finite = [np.abs(v)[np.isfinite(v)] for v in flat.values()]
    lim = max((float(v.max()) for v in finite if v.size), default=0.0) or 1.0
    cmap = matplotlib.colormaps["RdBu_r"].with_extremes(bad="0.8")
    for ax, who in zip(axes[:2], ("pi", "policy"), strict=True):
        mesh = ax.pcolormesh(t, pos, flat[who].T, cmap=cmap, vmin=-lim, vmax=lim, shading="nearest")
        ax.set_title(f"{style[who]['label']}: flatness across the width")
        ax.set_ylabel("position across the width [-]")
    fig.colorbar(mesh, ax=list(axes[:2]), label=f"flatness [{unit}]", shrink=0.8)
    for who in ("pi", "policy"):
        kw = {k: v for k, v in style[who].items() if k != "lw"}
        with np.errstate(all="ignore"), warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # a zone never covered: NaN
            mean = np.nanmean(np.abs(flat[who]), 0)
        axes[2].plot(pos, mean, marker=".", **kw)
        axes[3].plot(pos, flat[who][0], ls=":", color=kw["color"])
        axes[3].plot(pos, flat[who][-1], marker=".", **kw)
    axes[2].set_title("mean |flatness| across the width over the episode")
    axes[2].set_ylabel(f"|flatness| [{unit}]")
    axes[3].set_title("the profile at the episode's first sample (dotted) and its last")
    axes[3].set_ylabel(f"flatness [{unit}]")
    axes[2].sharex(axes[3])
    axes[3].set_xlabel("position across the width [-] (drive side -1, operator side +1)")


def _plot_setpoints(axes, t, actions, signals, style) -> None:
    """Each actuator's setpoint of PI and policy as a step trace, with its bounds (at most
    four; a stand of fewer leaves the other panels empty)."""
    for ax in axes[len(signals) :]:
        ax.set_axis_off()
    for j, (ax, sig) in enumerate(zip(axes[: len(signals)], signals, strict=True)):
        for who in ("pi", "policy"):
            a = actions[who][:, j]
            ax.step(t, np.append(a, a[-1]), where="post", **style[who])
        for b in (sig["low"], sig["high"]):
            ax.axhline(b, color=LIMIT_COLOR, ls="--", lw=1, label="actuator bound")
        both = np.concatenate([actions["pi"][:, j], actions["policy"][:, j]])
        lo, hi = min(both.min(), sig["low"]), max(both.max(), sig["high"])
        ax.set_ylim(lo - 0.06 * (hi - lo), hi + 0.06 * (hi - lo))
        ax.set_title(f"{panel_title(sig)}, setpoint")
        ax.set_ylabel(f"{sig.get('label') or sig['name']} [{sig['unit']}]")


def _setpoint_maps(fig: Figure, axes, t, actions, signals, style) -> None:
    """Where one panel per actuator no longer serves: each actuator's setpoint of PI and
    policy as maps (actuators against time, in % of each one's range), and per actuator its
    mean and its standard deviation over the episode, in % of its range."""
    low = np.array([s["low"] for s in signals], dtype=float)
    span = np.array([s["high"] for s in signals], dtype=float) - low
    pct = {who: 100.0 * (np.asarray(a, dtype=float) - low) / span for who, a in actions.items()}
    names = [s.get("label") or s["name"] for s in signals]
    rows = np.arange(len(signals))
    for ax, who in zip(axes[:2], ("pi", "policy"), strict=True):
        mesh = ax.pcolormesh(
            t, rows, pct[who].T, cmap="viridis", vmin=0, vmax=100, shading="nearest"
        )
        ax.set_yticks(rows, names, fontsize=9)
        ax.set_title(f"{style[who]['label']}: setpoints")
    fig.colorbar(mesh, ax=list(axes[:2]), label="setpoint [% of its range]", shrink=0.8)
    for who in ("pi", "policy"):
        kw = {k: v for k, v in style[who].items() if k != "lw"}
        axes[2].plot(rows, pct[who].mean(0), marker="o", ls="", **kw)
        axes[3].plot(rows, pct[who].std(0), marker="o", ls="", **kw)
    axes[2].set_title("mean setpoint over the episode")
    axes[2].set_ylabel("[% of its range]")
    axes[3].set_title("its standard deviation over the episode (the moves)")
    axes[3].set_ylabel("[% of its range]")
    for ax in axes[2:]:
        ax.set_xticks(rows, names, rotation=45, ha="right", fontsize=9)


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
