"""The statistics over seeds and groups (rliable's IQM with a bootstrap interval, the
probability of improvement), the reality gap between the learned model and the true plant,
and the out-of-data warnings.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pandas as pd
from scipy import stats

from flatness.report.frame import ordered_groups, zone_count
from flatness.report.style import model_word, pi_name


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


def t_interval(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Mean over seeds (axis 0) and the half-width of its 95 % Student-t interval (zero for
    one seed).

    >>> mean, half = t_interval([[1.0, 10.0], [3.0, 10.0]])
    >>> mean.tolist(), half.round(2).tolist()
    ([2.0, 10.0], [12.71, 0.0])
    """
    x = np.asarray(x, dtype=float)
    n, mean = len(x), x.mean(0)
    if n < 2:
        return mean, np.zeros_like(mean)
    return mean, stats.t.ppf(0.975, n - 1) * x.std(0, ddof=1) / math.sqrt(n)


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
            for i in range(zone_count(g)):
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


def best_group(groups: pd.DataFrame) -> str:
    return str(groups.sort_values("pnn_return_iqm", ascending=False)["group"].iloc[0])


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


def ood_warnings(runs: pd.DataFrame) -> list[str]:
    """The out-of-data warnings of the runs' steady rollouts in the learned model
    (:mod:`flatness.evaluation.ood`), one per run that has one."""
    if "ood_warning" not in runs:
        return []
    return [
        f"{r.group} seed {r.seed}: {r.ood_warning}"
        for r in runs.itertuples()
        if isinstance(r.ood_warning, str) and r.ood_warning
    ]
