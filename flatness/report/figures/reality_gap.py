"""The reality gap: each policy's return in the learned model against the true plant."""

from __future__ import annotations

from typing import Any

import matplotlib.pyplot as plt
import numpy as np
import pandas as pd
from matplotlib.figure import Figure

from flatness.report.aggregate import _rho_text
from flatness.report.frame import ordered_groups
from flatness.report.style import PI_COLOR, STYLE, group_colors, model_word, where_text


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
