"""Model uncertainty: the learned model's disagreement along each group's rollouts against
the disagreement on the data (and the warnings where a policy goes beyond it).
"""

from __future__ import annotations

import matplotlib.pyplot as plt
import pandas as pd
from matplotlib.figure import Figure

from flatness.report.frame import ordered_groups
from flatness.report.style import (
    LIMIT_COLOR,
    PI_COLOR,
    STYLE,
    group_colors,
    model_word,
    pi_name,
    where_text,
)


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
