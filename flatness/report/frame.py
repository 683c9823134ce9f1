"""The runs as a DataFrame: one row per run (its group, scores, changes against the PI,
disagreement, out-of-data share), read from each run's ``summary.json``, and the run's
signals.
"""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any

import pandas as pd

from flatness.evaluation.results import generic_pi, trace_signals
from flatness.evaluation.steady import fidelity_note
from flatness.evaluation.verdict import verdict_lines
from flatness.runs import RunDir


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
        row.update(_own_columns(own, final.get("reference")))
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
            for name, c in res.get("zone_groups", {}).items():  # across the width
                row[f"{where}_group_change_{name}"] = c
            for name, base in res.get("baselines", {}).items():
                for i, v in enumerate(base["mean_abs"]):
                    row[f"{where}_{name}_mean_{i + 1}"] = v
            row[f"{where}_return"] = res["policy"]["return"]
            row[f"{where}_pi_return"] = res["pi"]["return"]
            row[f"{where}_episodes"] = res.get("episodes")
            row["horizon"] = row["horizon"] or res.get("steps")
            ci = res.get("ci95", {})
            for i in range(len(res["mean_abs_change_pct"])):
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
        plant_steady = (final.get("plant") or {}).get("steady")
        row.update(_versus_columns(plant_steady, "teacher", "plant"))  # a distilled policy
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
        row.update(_trust_columns(s))
        row.update(_versus_columns(own, "clone", "own"))  # a mill's own data: its clone
        rows.append(row)
    return pd.DataFrame(rows)


def _own_columns(own: dict[str, Any], reference: str | None) -> dict[str, Any]:
    """A mill's own baselines in steady rolling in the model (``own``: ``final.pnn.steady``):
    the policy's, the logged behaviour's and the clone's mean |flatness - target| per state,
    the clone's fidelity to the logged behaviour [%] and what the verdict is against
    (``reference``: ``final.reference``, clone or logged)."""
    out: dict[str, Any] = {"reference": reference}
    for i, v in enumerate(own.get("policy", {}).get("mean_abs", [])):
        out[f"own_policy_mean_{i + 1}"] = v
    for name in ("logged", "clone"):
        for i, v in enumerate(own.get("baselines", {}).get(name, {}).get("mean_abs", [])):
            out[f"own_{name}_mean_{i + 1}"] = v
    fidelity = own.get("clone_fidelity")  # the clone against the logged behaviour [%]
    for i, v in enumerate((fidelity or {}).get("mean_abs_change_pct", [])):
        out[f"own_clone_fidelity_{i + 1}"] = v
    if fidelity is not None:
        out["clone_faithful"] = fidelity["faithful"]
        out["clone_note"] = fidelity_note(fidelity)
    return out


def _trust_columns(summary: dict[str, Any]) -> dict[str, Any]:
    """What tells how far to trust the run's model scores: the out-of-data share and warning
    of its steady rollouts, and the verdict from the log (:mod:`flatness.evaluation.verdict`)
    with its plan's lines."""
    out: dict[str, Any] = {}
    steady_model = (summary["final"].get("pnn") or {}).get("steady") or {}
    if "ood" in steady_model.get("policy", {}):
        out["ood_share"] = steady_model["policy"]["ood"]["share"]
        out["ood_share_pi"] = steady_model["pi"].get("ood", {}).get("share")
        check = steady_model.get("ood_check") or {}  # the baseline the share is held against
        out["ood_baseline"] = check.get("baseline")
        out["ood_share_baseline"] = check.get("baseline_share")
        out["ood_warning"] = steady_model.get("ood_warning")
    v = summary.get("verdict")
    if v is not None:
        out["verdict"] = v["text"]
        out["verdict_lines"] = verdict_lines(v)[1:]
    return out


def _versus_columns(res: dict[str, Any] | None, name: str, where: str) -> dict[str, float]:
    """The policy against baseline ``name`` (``res["versus"][name]``: the behaviour clone of
    a mill's own data, the teacher of a distilled policy): the change per state with its
    paired bootstrap interval, as ``<where>_vs_<name>_change[_lo|_hi]_<i>``; nothing when
    the run has no such comparison."""
    vs = (res or {}).get("versus", {}).get(name)
    out: dict[str, float] = {}
    for i, v in enumerate(vs["mean_abs_change_pct"] if vs else []):
        lo, hi = vs["ci95"]["mean_abs_change_pct"][i]
        key = f"{where}_vs_{name}_change"
        out[f"{key}_{i + 1}"], out[f"{key}_lo_{i + 1}"], out[f"{key}_hi_{i + 1}"] = v, lo, hi
    return out


def run_signals(summary: dict[str, Any]) -> tuple[list[dict[str, Any]], float | None]:
    """The run's signals (tag in the mill's log, unit, bounds) and its sample period [s].

    From the summary's ``traces`` entry; a run from before it was stored falls back to its
    dataset's ``meta.json`` (when still there)."""
    tr = summary.get("traces") or {}
    if tr.get("signals"):
        return tr["signals"], tr.get("sample_period_s")
    meta_path = Path(summary.get("dataset", "")) / "meta.json"
    meta = json.loads(meta_path.read_text()) if meta_path.is_file() else {}
    if "stand" not in meta:
        return [], meta.get("sample_period_s")
    return trace_signals(meta), meta.get("sample_period_s")


def zone_count(runs: pd.DataFrame) -> int:
    """How many flatness zones the runs' per-zone columns (``<where>_..._<i>``) cover."""
    found = [
        int(m.group(1))
        for c in runs.columns
        if (m := re.search(r"_(?:mean_change|policy_mean|pi_mean)_(\d+)$", str(c)))
    ]
    return max(found, default=0)


def natural_key(label: str) -> list[Any]:
    """Sort ``alpha=2.5`` before ``alpha=10``: numbers compare as numbers."""
    parts = re.split(r"(-?\d+(?:\.\d+)?)", label)
    return [(0, float(p)) if re.fullmatch(r"-?\d+(?:\.\d+)?", p) else (1, p) for p in parts]


def ordered_groups(runs: pd.DataFrame) -> list[str]:
    return sorted(runs["group"].unique(), key=natural_key)


def _unique(values: pd.Series) -> Any:
    """The one value of a column (None when it is missing, empty or not the same for all)."""
    v = values.dropna().unique() if values is not None else []
    return v[0] if len(v) == 1 else None


def _column(runs: pd.DataFrame, name: str) -> pd.Series:
    return runs[name] if name in runs else pd.Series(dtype=float)


def _where(runs: pd.DataFrame) -> str:
    return "plant" if "plant_return" in runs and runs["plant_return"].notna().any() else "pnn"
