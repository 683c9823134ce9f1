"""``flatness-report DIR``: figures, tables and a Markdown report of one run or a sweep.

    flatness-report outputs/2026-12-13/10-00-00          # one run
    flatness-report outputs/multirun/2026-12-13/10-00-00 # a sweep (its job directories)

Runs are grouped by their overrides without the seed (``algo=cql``, ``algo.loss.alpha=20``,
...), so a group is one configuration over its seeds. Written to ``DIR/report/``:

* ``learning_curves.png|pdf`` — PNNEnv evaluation return against updates, mean ± std over
  seeds per group (paper Figs. 3, 4);
* ``traces.png|pdf`` — signed flatness per state, PI against the policy, one episode of the
  best group's first seed, on the true plant when there is one (Fig. 5);
* ``mean_std.png|pdf`` — mean and STD of |flatness| per state, PI against each group, with
  the % change (Figs. 6, 7);
* ``reality_gap.png|pdf`` — every policy's return in the PNN against the true plant, with
  the Spearman rank correlation (simulated mill only);
* ``disagreement.png|pdf`` — the PNN's disagreement along each group's rollouts against
  the disagreement at logged actions;
* ``runs.csv``, ``groups.csv``, ``improvement.csv`` and ``report.md``.

Statistics follow the rliable recommendations (Agarwal et al. 2021), computed with SciPy:
the interquartile mean (IQM) over seeds with a percentile bootstrap 95 % interval
(resampling seeds within each group: one task, so stratified = per group), and the
probability of improvement ``P(X > Y)`` between groups over pairs of seeds.
"""

from __future__ import annotations

import argparse
import json
import math
import re
import sys
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402
from scipy import stats  # noqa: E402

from flatness import schema  # noqa: E402

FIGURES = ("learning_curves", "traces", "mean_std", "reality_gap", "disagreement")


def find_runs(root: Path) -> list[Path]:
    """``root`` itself if it is a run, else its job directories that hold a summary."""
    if (root / "summary.json").is_file():
        return [root]
    runs = sorted((p.parent for p in root.glob("*/summary.json")), key=lambda p: str(p))
    return runs


def _overrides(run: Path) -> list[str]:
    status = run / "status.json"
    overrides = json.loads(status.read_text()).get("overrides", []) if status.is_file() else []
    return [o for o in overrides if not o.startswith(("seed=", "hydra", "paths.", "resume"))]


def group_labels(runs: list[Path]) -> list[str]:
    """Each run's overrides that are not the same for every run (the seed left out)."""
    per_run = [_overrides(r) for r in runs]
    common = set.intersection(*(set(o) for o in per_run)) if per_run else set()
    labels = []
    for run, overrides in zip(runs, per_run, strict=True):
        kept = sorted(o for o in overrides if o not in common)
        labels.append(" ".join(kept) or json.loads((run / "summary.json").read_text())["algo"])
    return labels


def load_runs(runs: list[Path]) -> pd.DataFrame:
    rows = []
    for run, label in zip(runs, group_labels(runs), strict=True):
        s = json.loads((run / "summary.json").read_text())
        final = s["final"]
        row: dict[str, Any] = {"run": str(run), "group": label, "algo": s["algo"],
                               "seed": s["seed"], "steps": s["steps"]}  # fmt: skip
        for where in ("pnn", "plant"):
            res = final.get(where)
            if not res:
                continue
            row[f"{where}_return"] = res["policy"]["return"]
            row[f"{where}_pi_return"] = res["pi"]["return"]
            for i in range(schema.N_FLATNESS):
                row[f"{where}_mean_change_{i + 1}"] = res["mean_abs_change_pct"][i]
                row[f"{where}_std_change_{i + 1}"] = res["std_abs_change_pct"][i]
                row[f"{where}_policy_mean_{i + 1}"] = res["policy"]["mean_abs"][i]
                row[f"{where}_pi_mean_{i + 1}"] = res["pi"]["mean_abs"][i]
                row[f"{where}_policy_std_{i + 1}"] = res["policy"]["std_abs"][i]
                row[f"{where}_pi_std_{i + 1}"] = res["pi"]["std_abs"][i]
        if "plant_return" in row:
            row["reality_gap"] = row["plant_return"] - row["pnn_return"]  # plant − PNN
        pnn = final.get("pnn", {})
        if "disagreement_mean" in pnn.get("policy", {}):
            row["disagreement"] = pnn["policy"]["disagreement_mean"]
            row["disagreement_pi"] = pnn["pi"].get("disagreement_mean")
            row["disagreement_logged_p95"] = pnn.get("disagreement_logged", {}).get("p95")
            row["disagreement_reference"] = max(row["disagreement_logged_p95"] or 0.0,
                                                pnn["pi"].get("disagreement_p95", 0.0))  # fmt: skip
        rows.append(row)
    return pd.DataFrame(rows)


def natural_key(label: str) -> list[Any]:
    """Sort ``alpha=2.5`` before ``alpha=10``: numbers compare as numbers."""
    parts = re.split(r"(-?\d+(?:\.\d+)?)", label)
    return [(0, float(p)) if re.fullmatch(r"-?\d+(?:\.\d+)?", p) else (1, p) for p in parts]


def ordered_groups(runs: pd.DataFrame) -> list[str]:
    return sorted(runs["group"].unique(), key=natural_key)


def iqm(x: np.ndarray) -> float:
    return float(stats.trim_mean(np.asarray(x, dtype=float), 0.25))


def iqm_interval(x: np.ndarray, seed: int = 0) -> tuple[float, float]:
    """Percentile bootstrap 95 % interval of the IQM over seeds (degenerate for one seed)."""
    x = np.asarray(x, dtype=float)
    if len(x) < 2 or np.allclose(x, x[0]):
        return float(x[0]), float(x[0])
    res = stats.bootstrap((x,), iqm, n_resamples=2000, method="percentile",
                          random_state=np.random.default_rng(seed))  # fmt: skip
    return float(res.confidence_interval.low), float(res.confidence_interval.high)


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
            row.update({f"{where}_return_iqm": iqm(g[col].to_numpy()), f"{where}_ci_low": lo,
                        f"{where}_ci_high": hi, f"{where}_pi_return": float(pi.mean()),
                        f"{where}_p_beats_pi": float((g[col] > pi).mean())})  # fmt: skip
            for i in range(schema.N_FLATNESS):
                row[f"{where}_mean_change_{i + 1}"] = float(
                    g[f"{where}_mean_change_{i + 1}"].mean()
                )
                row[f"{where}_std_change_{i + 1}"] = float(g[f"{where}_std_change_{i + 1}"].mean())
        rows.append(row)
    return pd.DataFrame(rows)


def improvement_table(runs: pd.DataFrame, where: str = "pnn") -> pd.DataFrame:
    col = f"{where}_return"
    groups = ordered_groups(runs)
    table = pd.DataFrame(index=groups, columns=groups, dtype=float)
    for a in groups:
        for b in groups:
            xa = runs.loc[runs.group == a, col].to_numpy()
            xb = runs.loc[runs.group == b, col].to_numpy()
            table.loc[a, b] = probability_of_improvement(xa, xb)
    return table


def _save(fig, out: Path, name: str) -> None:
    fig.tight_layout()
    for ext in ("png", "pdf"):
        fig.savefig(out / f"{name}.{ext}", dpi=120)
    plt.close(fig)


def plot_learning_curves(runs: pd.DataFrame, out: Path) -> None:
    fig, ax = plt.subplots(figsize=(7, 4))
    for name in ordered_groups(runs):
        g = runs[runs.group == name]
        curves = []
        for run in g["run"]:
            m = pd.read_csv(Path(run) / "metrics.csv")
            e = m[m["kind"] == "eval"][["step", "eval_return"]].set_index("step")["eval_return"]
            curves.append(e)
        frame = pd.concat(curves, axis=1)
        mean, std = frame.mean(axis=1), frame.std(axis=1).fillna(0)
        ax.plot(mean.index, mean.values, label=name)
        ax.fill_between(mean.index, mean - std, mean + std, alpha=0.2)
    ax.set_xlabel("updates")
    ax.set_ylabel("PNNEnv return (mean ± std over seeds)")
    ax.legend(fontsize=8)
    ax.set_title("Learning curves (paper Figs. 3, 4)")
    _save(fig, out, "learning_curves")


def best_group(groups: pd.DataFrame) -> str:
    return str(groups.sort_values("pnn_return_iqm", ascending=False)["group"].iloc[0])


def plot_traces(runs: pd.DataFrame, groups: pd.DataFrame, out: Path) -> str:
    name = best_group(groups)
    run = Path(runs[runs.group == name]["run"].iloc[0])
    tr = np.load(run / "eval_traces.npz")
    where = "plant" if "plant_policy_flatness" in tr else "pnn"
    fig, axes = plt.subplots(2, 2, figsize=(9, 5), sharex=True)
    for i, ax in enumerate(axes.flat):
        ax.plot(tr[f"{where}_pi_flatness"][0, :, i], label="PI", color="tab:gray")
        ax.plot(tr[f"{where}_policy_flatness"][0, :, i], label=name, color="tab:blue")
        ax.axhline(0, color="k", lw=0.5)
        ax.set_title(f"state {i + 1} ({schema.FLATNESS_NAMES[i]})", fontsize=9)
        ax.set_ylabel("flatness [I]")
    axes[-1, 0].set_xlabel("step")
    axes[-1, 1].set_xlabel("step")
    axes[0, 0].legend(fontsize=8)
    fig.suptitle(
        f"Flatness, PI vs policy, one episode ({'true plant' if where == 'plant' else 'PNN'})"
    )
    _save(fig, out, "traces")
    return where


def plot_mean_std(runs: pd.DataFrame, out: Path) -> None:
    where = "plant" if "plant_return" in runs and runs["plant_return"].notna().any() else "pnn"
    names = ordered_groups(runs)
    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    width = 0.8 / (len(names) + 1)
    x = np.arange(schema.N_FLATNESS)
    for k, (stat, ax) in enumerate(zip(("mean", "std"), axes, strict=True)):
        pi = [runs[f"{where}_pi_{stat}_{i + 1}"].mean() for i in range(schema.N_FLATNESS)]
        ax.bar(x, pi, width, label="PI", color="tab:gray")
        for j, name in enumerate(names):
            g = runs[runs.group == name]
            v = [g[f"{where}_policy_{stat}_{i + 1}"].mean() for i in range(schema.N_FLATNESS)]
            bars = ax.bar(x + (j + 1) * width, v, width, label=name)
            for b, val, ref in zip(bars, v, pi, strict=True):
                ax.annotate(f"{100 * (val / ref - 1):+.0f}%", (b.get_x() + b.get_width() / 2,
                            b.get_height()), ha="center", va="bottom", fontsize=6)  # fmt: skip
        ax.set_xticks(x + width * len(names) / 2, [f"state {i + 1}" for i in x])
        ax.set_ylabel(f"{'mean' if k == 0 else 'STD'} of |flatness| [I]")
        ax.set_title(f"{'Mean (Fig. 6)' if k == 0 else 'STD (Fig. 7)'}, "
                     f"{'true plant' if where == 'plant' else 'PNN'}")  # fmt: skip
    axes[0].legend(fontsize=7)
    _save(fig, out, "mean_std")


def plot_reality_gap(runs: pd.DataFrame, out: Path) -> dict[str, Any]:
    fig, ax = plt.subplots(figsize=(5, 4.5))
    result: dict[str, Any] = {"available": False}
    if "plant_return" in runs and runs["plant_return"].notna().any():
        r = runs.dropna(subset=["plant_return"])
        for name in ordered_groups(r):
            g = r[r.group == name]
            ax.scatter(g["pnn_return"], g["plant_return"], label=name, s=18)
        rho = (
            stats.spearmanr(r["pnn_return"], r["plant_return"]).statistic
            if len(r) > 2
            else float("nan")
        )
        best_pnn = r.loc[r["pnn_return"].idxmax()]
        best_plant = r.loc[r["plant_return"].idxmax()]
        result = {"available": True, "spearman": float(rho), "n": len(r),
                  "picked_by_pnn": best_pnn["run"], "best_on_plant": best_plant["run"],
                  "picked_right": best_pnn["run"] == best_plant["run"],
                  "picked_plant_return": float(best_pnn["plant_return"]),
                  "best_plant_return": float(best_plant["plant_return"]),
                  "mean_gap": float((r["plant_return"] - r["pnn_return"]).mean())}  # fmt: skip
        lo = min(r["pnn_return"].min(), r["plant_return"].min())
        hi = max(r["pnn_return"].max(), r["plant_return"].max())
        ax.plot([lo, hi], [lo, hi], "k--", lw=0.7)
        ax.set_title(f"Reality gap: Spearman ρ = {rho:.2f} over {len(r)} policies", fontsize=9)
        ax.legend(fontsize=7)
    else:
        ax.text(0.5, 0.5, "no true plant for this data", ha="center", transform=ax.transAxes)
    ax.set_xlabel("return in the PNN model")
    ax.set_ylabel("return on the true plant")
    _save(fig, out, "reality_gap")
    return result


def plot_disagreement(runs: pd.DataFrame, out: Path) -> list[str]:
    fig, ax = plt.subplots(figsize=(6, 3.5))
    warnings = []
    if "disagreement" in runs:
        names = ordered_groups(runs)
        means = [runs[runs.group == n]["disagreement"].mean() for n in names]
        ax.bar(range(len(names)), means, color="tab:blue", label="policy rollouts")
        ref = runs["disagreement_reference"].max()
        pi = runs["disagreement_pi"].mean()
        ax.axhline(ref, color="tab:red", ls="--", label="95th pct. on the data (logged, PI)")
        ax.axhline(pi, color="tab:gray", ls=":", label="PI rollouts")
        ax.set_xticks(range(len(names)), names, rotation=30, ha="right", fontsize=7)
        for n, m in zip(names, means, strict=True):
            if m > ref:
                warnings.append(f"{n}: mean disagreement {m:.3f} I exceeds the 95th percentile "
                                f"on the data ({ref:.3f} I, logged actions and PI rollouts): "
                                "its PNN scores are less trustworthy")  # fmt: skip
        ax.legend(fontsize=7)
    ax.set_ylabel("PNN disagreement [I]")
    ax.set_title("Model uncertainty along evaluation rollouts", fontsize=9)
    _save(fig, out, "disagreement")
    return warnings


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return "nan" if math.isnan(v) else f"{v:.3g}" if abs(v) < 1e4 else f"{v:.0f}"
    return str(v)


def markdown_table(df: pd.DataFrame, columns: list[str]) -> str:
    cols = [c for c in columns if c in df]
    lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    for _, r in df.iterrows():
        lines.append("| " + " | ".join(_fmt(r[c]) for c in cols) + " |")
    return "\n".join(lines)


def report(root: Path, out: Path | None = None) -> Path:
    """Write the report of the run or sweep in ``root``; returns the report directory."""
    runs_dirs = find_runs(root)
    if not runs_dirs:
        raise FileNotFoundError(
            f"{root}: no run found (a run directory holds summary.json; a sweep directory "
            "holds job directories that do); is the run finished?"
        )
    out = out or root / "report"
    out.mkdir(parents=True, exist_ok=True)
    runs = load_runs(runs_dirs)
    groups = group_table(runs)
    improvement = improvement_table(runs)
    runs.to_csv(out / "runs.csv", index=False)
    groups.to_csv(out / "groups.csv", index=False)
    improvement.to_csv(out / "improvement.csv")
    plot_learning_curves(runs, out)
    where = plot_traces(runs, groups, out)
    plot_mean_std(runs, out)
    gap = plot_reality_gap(runs, out)
    warnings = plot_disagreement(runs, out)

    md = [f"# flatness report: {root}", "",
          f"{len(runs)} run(s) in {len(groups)} group(s). Returns are of 50-step-style "
          "evaluation episodes (`eval.horizon`) from coil starts; higher is better.", "",
          "## Scores (IQM over seeds, percentile bootstrap 95 % interval)", "",
          markdown_table(groups, ["group", "seeds", "pnn_return_iqm", "pnn_ci_low", "pnn_ci_high",
                                  "pnn_pi_return", "pnn_p_beats_pi", "plant_return_iqm",
                                  "plant_ci_low", "plant_ci_high", "plant_pi_return",
                                  "plant_p_beats_pi"]), "",
          "## Change of mean / STD of |flatness| against PI, per state [%]", "",
          markdown_table(groups, ["group"] + [f"{w}_{s}_change_{i}" for w in ("pnn", "plant")
                                              for s in ("mean", "std") for i in range(1, 5)]),
          "", "## Probability of improvement (row beats column, PNN return, over seed pairs)", "",
          markdown_table(improvement.reset_index().rename(columns={"index": "group"}),
                         ["group", *improvement.columns]), "",
          "## Figures", "", "![learning curves](learning_curves.png)", "",
          f"![traces](traces.png) (best group by PNN IQM, {where})", "",
          "![mean and STD](mean_std.png)", "", "![reality gap](reality_gap.png)", "",
          "![disagreement](disagreement.png)", "", "## Reality gap", ""]  # fmt: skip
    if gap["available"]:
        verdict = "would have picked the policy that is best on the true plant" if gap[
            "picked_right"] else (f"would NOT have picked the best policy: its pick scores "
                                  f"{gap['picked_plant_return']:.1f} on the true plant, the best "
                                  f"{gap['best_plant_return']:.1f}")  # fmt: skip
        md.append(f"Across {gap['n']} policies the PNN's ranking agrees with the true plant's "
                  f"with Spearman ρ = {gap['spearman']:.2f}; the PNN {verdict}. Mean gap "
                  f"(plant − PNN return): {gap['mean_gap']:+.1f}.")  # fmt: skip
    else:
        md.append("No true plant for this data (a mill's own log): the PNN is all there is.")
    md += ["", "## Model uncertainty", ""]
    calm = "No policy drives the PNN beyond the disagreement seen at logged actions."
    md += [f"- WARNING {w}" for w in warnings] or [calm]
    (out / "report.md").write_text("\n".join(md) + "\n")
    (out / "reality_gap.json").write_text(json.dumps(gap, indent=1, default=str))
    return out


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(prog="flatness-report", description=__doc__.splitlines()[0])
    ap.add_argument("dir", type=Path, help="a run directory or a multirun (sweep) directory")
    ap.add_argument("--out", type=Path, default=None, help="default: DIR/report")
    args = ap.parse_args(argv)
    try:
        out = report(args.dir, args.out)
    except FileNotFoundError as err:
        print(f"flatness-report: {err}", file=sys.stderr)
        sys.exit(2)
    print(f"flatness-report: {out}/report.md and figures {', '.join(FIGURES)} (PNG, PDF)")


if __name__ == "__main__":
    main()
