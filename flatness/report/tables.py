"""The Markdown tables: a DataFrame's columns, one row of per-reference-point values, and the
% change of mean / STD of |flatness| against the PI.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pandas as pd

from flatness.report.frame import ordered_groups
from flatness.report.style import where_text
from flatness.training.summary import figure_text


def _fmt(v: Any) -> str:
    if isinstance(v, float | np.floating):
        return "–" if math.isnan(v) else f"{v:.3g}" if abs(v) < 1e4 else f"{v:.0f}"
    return str(v)


def signed(v: float) -> str:
    """A signed change to one decimal, "–" where there is none (a zone off every strip)."""
    return figure_text(v, "+.1f")


def markdown_table(df: pd.DataFrame, columns: list[str]) -> str:
    cols = [c for c in columns if c in df]
    lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    for _, r in df.iterrows():
        lines.append("| " + " | ".join(_fmt(r[c]) for c in cols) + " |")
    return "\n".join(lines)


def _md_row(label: str, values) -> str:
    """One row of a Markdown table of per-state values."""
    return f"| {label} | " + " | ".join(_fmt(v) for v in values) + " |"


def change_table(runs: pd.DataFrame, signals: list[dict[str, Any]]) -> str:
    """% change of mean / STD of |flatness| against PI per group, where and reference point,
    mean over seeds with the 95 % interval (the outermost over seeds)."""
    tags = [s["tag"] for s in signals if s["kind"] == "flatness"]
    zones = len(tags)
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
                for i in range(1, zones + 1):
                    cell = signed(g[f"{where}_{stat}_change_{i}"].mean())
                    lo, hi = f"{where}_{stat}_change_lo_{i}", f"{where}_{stat}_change_hi_{i}"
                    if lo in g and g[lo].notna().all():
                        cell += f" [{signed(g[lo].min())}, {signed(g[hi].max())}]"
                    cells.append(cell)
                lines.append(
                    f"| {name} | {where_text(where, runs)} | {stat.replace('std', 'STD')} | "
                    + " | ".join(cells)
                    + " |"
                )
    return "\n".join(lines)
