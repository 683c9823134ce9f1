"""How the report looks and speaks: the figures' font sizes and colours, the short names of
the actuators, and the words for the learned model, the PI and where a score comes from.
"""

from __future__ import annotations

import re
from typing import Any

import pandas as pd

from flatness.report.frame import ordered_groups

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


def pi_name(runs: pd.DataFrame) -> str:
    """What the runs' PI is: the factory PI that made the simulated data, or, for a mill's
    own data, the tool's generic PI, which is not the mill's controller."""
    return pi_label("pi_generic" in runs and bool(runs["pi_generic"].any()))


def pi_label(generic: bool) -> str:
    """The PI's name in figures and tables (see :func:`pi_name`)."""
    return "generic PI (not the mill's)" if generic else "factory PI"


def group_colors(runs: pd.DataFrame) -> dict[str, str]:
    """One colour per group, the same in every figure (grey is the PI's)."""
    return {g: PALETTE[i % len(PALETTE)] for i, g in enumerate(ordered_groups(runs))}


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
