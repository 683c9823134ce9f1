"""The report's figures, one module per family (each ``fig_*`` returns a matplotlib Figure,
or None where the runs have nothing to draw), and how a figure is saved.

* :mod:`.learning_curves` — the return in the learned model against gradient updates;
* :mod:`.traces` — one episode of a policy against the PI, flatness and setpoints;
* :mod:`.mean_std` — mean / STD of |flatness| and their % change against the PI;
* :mod:`.reality_gap` — return in the learned model against the true plant;
* :mod:`.disagreement` — the learned model's disagreement along the rollouts.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib.pyplot as plt
from matplotlib.figure import Figure

from flatness.report.figures.disagreement import fig_disagreement
from flatness.report.figures.learning_curves import fig_learning_curves
from flatness.report.figures.mean_std import fig_mean_std
from flatness.report.figures.reality_gap import fig_reality_gap
from flatness.report.figures.traces import fig_traces

__all__ = [
    "FIGURES",
    "drawn",
    "fig_disagreement",
    "fig_learning_curves",
    "fig_mean_std",
    "fig_reality_gap",
    "fig_traces",
]

FIGURES = ("learning_curves", "traces", "mean_std", "reality_gap", "disagreement")


def drawn(out: Path) -> list[str]:
    """The figures of :data:`FIGURES` that a report written to ``out`` drew."""
    return [n for n in FIGURES if (out / f"{n}.png").is_file()]


def _save(fig: Figure, out: Path, name: str) -> None:
    for ext in ("png", "pdf"):
        fig.savefig(out / f"{name}.{ext}", dpi=120)
    plt.close(fig)
