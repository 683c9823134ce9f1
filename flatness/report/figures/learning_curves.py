"""The learning curves: the return in the learned model against gradient updates per group,
with the PI's return on the same episodes.
"""

from __future__ import annotations

import matplotlib.pyplot as plt
import numpy as np
import pandas as pd
from matplotlib.figure import Figure

from flatness.report.frame import _column, _unique, ordered_groups
from flatness.report.style import PI_COLOR, STYLE, _seconds, group_colors, pi_name, where_text
from flatness.runs import RunDir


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
