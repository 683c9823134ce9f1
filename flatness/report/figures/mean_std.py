"""Mean and STD of |flatness| per reference point, the PI against each group, and their
% change against the PI with the paired bootstrap 95 % intervals.
"""

from __future__ import annotations

from typing import Any

import matplotlib.pyplot as plt
import numpy as np
import pandas as pd
from matplotlib.figure import Figure

from flatness.report.frame import _column, _unique, _where, ordered_groups, zone_count
from flatness.report.style import PI_COLOR, STYLE, _position, group_colors, pi_name, where_text


def fig_mean_std(runs: pd.DataFrame, signals: list[dict[str, Any]]) -> Figure:
    """Mean and STD of |flatness| per reference point, PI against each group (top), and
    their % change against PI with the paired bootstrap 95 % intervals (bottom)."""
    where = _where(runs)
    names = ordered_groups(runs)
    colors = group_colors(runs)
    flat_sigs = [s for s in signals if s["kind"] == "flatness"]
    ticks = [f"{s['tag']}\n{_position(s)}" for s in flat_sigs]
    zones = len(flat_sigs) or zone_count(runs)
    x = np.arange(zones)
    episodes = _unique(_column(runs, f"{where}_episodes"))
    horizon = _unique(_column(runs, "horizon"))
    size = f", {int(episodes)} episodes × {int(horizon)} samples" if episodes and horizon else ""
    with plt.rc_context(STYLE):
        fig, axes = plt.subplots(2, 2, figsize=(12, 8), layout="constrained")
        width = 0.8 / (len(names) + 1)
        for col, (stat, word) in enumerate((("mean", "mean"), ("std", "STD"))):
            ax = axes[0, col]
            pi = [runs[f"{where}_pi_{stat}_{i + 1}"].mean() for i in range(zones)]
            ax.bar(x, pi, width, label=pi_name(runs), color=PI_COLOR)
            for j, name in enumerate(names):
                g = runs[runs.group == name]
                v = [g[f"{where}_policy_{stat}_{i + 1}"].mean() for i in range(zones)]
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
    zones = len(ticks)
    x = np.arange(zones)
    w2 = 0.8 / len(names)
    intervals = False
    for j, name in enumerate(names):
        g = runs[runs.group == name]
        v = np.array([g[f"{where}_{stat}_change_{i + 1}"].mean() for i in range(zones)])
        lo_cols = [f"{where}_{stat}_change_lo_{i + 1}" for i in range(zones)]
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
