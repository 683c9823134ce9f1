"""flatness-report in the mill's language: units, tags, time, actuator traces, no empty or
NaN-titled figures; and the one-screen summary of flatness-train."""

from __future__ import annotations

import json
import re
import shutil

import numpy as np
import pandas as pd
import pytest
import torch
from helpers import train
from matplotlib.container import ErrorbarContainer
from matplotlib.figure import Figure

from flatness.cli.compose import compose_config
from flatness.cli.report import main
from flatness.controllers.pi import PIController
from flatness.envs import MillEnv
from flatness.evaluation import compare_with_pi, percent_change, trace_start
from flatness.evaluation.steady import CLONE_TOLERANCE_PCT, clone_fidelity, own_reference
from flatness.plant.simulate import simulate_log
from flatness.report import FIGURES, build, improvement_table
from flatness.stand import paper
from flatness.training import summary_lines

PAPER = paper()

SMOKE = [
    "logger=csv",
    "model.pnn.max_epochs=5",
    "model.quality.horizons=[1,10]",
    "model.quality.max_windows=500",
    "algo.networks.hidden_sizes=[64,64]",
    "train.steps=300",
    "train.eval_every=100",
    "train.checkpoint_every=300",
    "train.log_every=50",
    "eval.episodes=16",
    "eval.final_episodes=32",
    "eval.steady_horizon=100",
    "eval.clone_steps=300",
]
# a historian export whose columns carry the mill's own tag names
TAGS = {
    "coil_id": "COIL",
    "time_s": "TS",
    "flatness_1": "FLT_DS_EDGE",
    "flatness_2": "FLT_DS_QTR",
    "flatness_3": "FLT_OS_QTR",
    "flatness_4": "FLT_OS_EDGE",
    "rolling_force_kN": "S5_RF",
    "wr_bending_kN": "S5_WRB",
    "ir_bending_kN": "S5_IRB",
    "roll_tilt_mm": "S5_TILT",
}


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """A two-seed sweep on the simulated mill (``sweep/0`` doubles as the single run) and a
    run on a historian export with its own tag names (no true plant)."""
    tmp = tmp_path_factory.mktemp("report")
    sweep = tmp / "sweep"
    summaries = {}
    for seed in (0, 1):
        cfg = compose_config(
            "data.num_coils=20",
            "data.coil_length=200",
            f"seed={seed}",
            *SMOKE,
            cache_dir=tmp / "cache",
        )
        summaries[seed] = train(cfg, sweep / str(seed), progress=False)
    log = simulate_log(num_coils=20, coil_length=200, seed=5)[list(PAPER.log_columns)]
    log = log.drop(columns=["step"]).rename(columns=TAGS)
    log["COIL"] = "C" + log["COIL"].astype(str).str.zfill(5)
    log.to_csv(tmp / "mill.csv", index=False)
    columns = [f"data.columns.{k}={v}" for k, v in TAGS.items()]
    cfg = compose_config(
        "data=historian", f"data.path={tmp / 'mill.csv'}", *columns, *SMOKE, cache_dir=tmp / "cache"
    )
    summaries["historian"] = train(cfg, tmp / "historian", progress=False)
    cfg = compose_config(
        "data=historian",
        f"data.path={tmp / 'mill.csv'}",
        *columns,
        *SMOKE,
        "eval.protocol=paper",
        cache_dir=tmp / "cache",
    )
    summaries["historian_paper"] = train(cfg, tmp / "historian_paper", progress=False)
    return {
        "tmp": tmp,
        "run": sweep / "0",
        "sweep": sweep,
        "historian": tmp / "historian",
        "historian_paper": tmp / "historian_paper",
        "summaries": summaries,
    }


@pytest.fixture(scope="module")
def reports(runs):
    """The figures of each report, built once (closed at the end)."""
    built = {name: build(runs[name]) for name in ("run", "sweep", "historian")}
    yield built
    for rep in built.values():
        rep.close()


def _all_axes(fig: Figure):
    for ax in fig.axes:
        yield ax
        yield from ax.child_axes  # the secondary y axis of the learning curves


def _texts(fig: Figure) -> list[str]:
    out = [fig.get_suptitle()]
    for ax in _all_axes(fig):
        out += [ax.title.get_text(), ax.get_xlabel(), ax.get_ylabel()]
        out += [t.get_text() for t in ax.get_xticklabels() + ax.get_yticklabels()]
        if ax.get_legend() is not None:
            out += [t.get_text() for t in ax.get_legend().get_texts()]
    for legend in fig.legends:
        out += [t.get_text() for t in legend.get_texts()]
    return out


def _categorical(ax) -> bool:
    labels = [t.get_text() for t in ax.get_xticklabels() if t.get_text()]
    return bool(labels) and not all(re.fullmatch(r"[−\-+\d.,e ]+", t) for t in labels)


# ------------------------------------------------------------------------------ summary
def test_summary_lines_give_the_real_episode_counts_of_curve_and_final(runs):
    summary = runs["summaries"][0]
    text = "\n".join(summary_lines(summary))
    assert "E episodes" not in text and "H steps" not in text
    curve = next(line for line in text.splitlines() if "learning curve" in line)
    assert "16 episodes × 50 steps" in curve and "factory PI on these episodes" in curve
    assert f"{summary['eval_setting']['curve_pi_return']:.1f}" in curve
    steady = [line for line in text.splitlines() if line.startswith("  steady rolling")]
    paper = [line for line in text.splitlines() if line.startswith("  paper protocol")]
    assert len(steady) == 2 and len(paper) == 2
    assert text.index(steady[0]) < text.index(paper[0])  # the headline first
    assert "32 episodes × 100 steps from logged test-coil states at sample >= 50" in steady[0]
    assert "32 episodes, samples 50-150 of the coil" in steady[1]
    assert all("32 episodes × 50 steps from coil starts" in line for line in paper)
    assert "not the curve's 16" in paper[0]
    for name in (
        "re-tuned PI",
        "oracle (one-step MPC, true state)",
        "holding the setpoints",
        "share of the PI->oracle gap closed",
    ):
        assert name in text


# ------------------------------------------------------------------------------ figures
@pytest.mark.parametrize("which", ["run", "sweep", "historian"])
def test_every_figure_has_units_on_its_axes_and_no_nan_or_paper_titles(reports, which):
    figures = {k: f for k, f in reports[which].figures.items() if f is not None}
    assert {"learning_curves", "traces", "mean_std", "disagreement"} <= set(figures)
    for name, fig in figures.items():
        for ax in _all_axes(fig):
            assert re.search(r"\[.+\]", ax.get_ylabel()), (name, ax.get_ylabel())
            if _categorical(ax) or not ax.get_xticklabels():
                continue
            siblings = ax.get_shared_x_axes().get_siblings(ax)  # shared x: the bottom row's
            assert any(re.search(r"\[.+\]", s.get_xlabel()) for s in siblings), (name, ax)
        for text in _texts(fig):
            assert not re.search(r"\bnan\b", text, re.IGNORECASE), (name, text)
            assert "Fig." not in text, (name, text)
        for ax in fig.axes:  # readable at a glance: nothing below 9 pt
            for t in [ax.title, ax.xaxis.label, ax.yaxis.label, *ax.get_xticklabels()]:
                assert not t.get_text() or t.get_fontsize() >= 9, (name, t.get_text())


def test_traces_show_flatness_beside_the_four_actuators_with_bounds_in_seconds(runs, reports):
    fig = reports["run"].figures["traces"]
    axes = np.array(fig.axes).reshape(4, 2)
    summary = runs["summaries"][0]
    signals = {s["name"]: s for s in summary["traces"]["signals"]}
    tr = np.load(runs["run"] / "eval_traces.npz")
    where = "plant_steady"  # the simulated mill: the true plant, the headline protocol
    for j, name in enumerate(PAPER.action_names):
        ax = axes[j, 1]
        assert name in ax.get_title() and f"[{PAPER.signals[name].unit}]" in ax.get_ylabel()
        lines = {ln.get_label(): ln for ln in ax.get_lines()}
        policy = next(ln for lab, ln in lines.items() if lab.startswith("policy"))
        np.testing.assert_allclose(policy.get_ydata()[:-1], tr[f"{where}_policy_action"][0, :, j])
        np.testing.assert_allclose(
            lines["factory PI"].get_ydata()[:-1], tr[f"{where}_pi_action"][0, :, j]
        )
        bounds = sorted(
            ln.get_ydata()[0] for ln in ax.get_lines() if ln.get_label() == "actuator bound"
        )
        assert bounds == pytest.approx([signals[name]["low"], signals[name]["high"]])
    for i, name in enumerate(PAPER.flatness_names):
        assert axes[i, 0].get_title().startswith(name) and "[I]" in axes[i, 0].get_ylabel()
    assert axes[-1, 0].get_xlabel() == "time [s]" == axes[-1, 1].get_xlabel()
    t = axes[0, 0].get_lines()[0].get_xdata()
    # steady rolling: samples 50-150 (eval.steady_horizon=100) of 0.2 s, from the handover on
    assert t[0] == pytest.approx(50 * 0.2) and t[-1] == pytest.approx(150 * 0.2)
    title = fig.get_suptitle()
    assert "MillEnv seed 1000" in title and "episode 1 of 32" in title
    assert "steady rolling" in title and "taking over at sample 50" in title
    np.testing.assert_allclose(  # the flatness at the handover, the same for both
        axes[0, 0].get_lines()[0].get_ydata()[0], tr["plant_steady_initial_observation"][0, 0]
    )


def test_historian_run_names_the_mills_tags_and_coil_and_has_no_reality_gap(runs, reports):
    rep = reports["historian"]
    assert rep.figures["reality_gap"] is None and not rep.gap["available"]
    fig = rep.figures["traces"]
    titles = [ax.get_title() for ax in fig.axes]
    for name, tag in TAGS.items():
        if name in PAPER.signals:
            assert any(t.startswith(tag) for t in titles), (tag, titles)
    start = runs["summaries"]["historian"]["traces"]["steady"]["pnn"]["start"]  # headline
    assert re.fullmatch(r"C\d{5}", start["coil_id"]) and start["step"] >= 50
    assert f"logged coil {start['coil_id']}" in fig.get_suptitle()
    assert "steady rolling" in fig.get_suptitle()
    t = fig.axes[0].get_lines()[0].get_xdata()  # at the logged state's own sample time
    dt = runs["summaries"]["historian"]["traces"]["sample_period_s"]
    assert t[0] == pytest.approx(start["step"] * dt)
    ticks = [t.get_text() for t in rep.figures["mean_std"].axes[0].get_xticklabels()]
    assert ticks[0].startswith("FLT_DS_EDGE")
    out = runs["tmp"] / "historian-report"
    main([str(runs["historian"]), "--out", str(out)])
    assert not (out / "reality_gap.png").exists() and (out / "traces.png").is_file()
    md = (out / "report.md").read_text()
    assert "no reality-gap figure is drawn" in md and "![reality gap]" not in md
    assert not re.search(r"\bnan\b", md, re.IGNORECASE)


def test_a_mills_data_is_compared_with_its_own_controller_not_a_factory_pi(runs, reports):
    """Historian data: the logged behaviour and the behaviour clone of the logged controller
    are the baselines, on screen, in summary.json and in report.md; nothing there calls the
    tool's generic PI the factory PI."""
    summary = runs["summaries"]["historian"]
    final = summary["final"]
    assert final["pi"].startswith("generic PI")
    steady = final["pnn"]["steady"]
    # the job keeps the behaviour clone of a mill's own data: its comparison, its fidelity
    # to the logged behaviour on the same windows, the reference that follows, and the
    # out-of-data check against it
    assert "clone" in steady["baselines"] and "clone" in steady.get("versus", {})
    clone, logged = steady["baselines"]["clone"], steady["baselines"]["logged"]
    fidelity = steady["clone_fidelity"]
    assert fidelity["mean_abs_change_pct"] == percent_change(clone["mean_abs"], logged["mean_abs"])
    assert fidelity["faithful"] == all(
        c <= CLONE_TOLERANCE_PCT for c in fidelity["mean_abs_change_pct"]
    )
    assert final["reference"] == ("clone" if fidelity["faithful"] else "logged")
    check = steady["ood_check"]
    assert check["baseline"] == "clone" and check["baseline_share"] == clone["ood"]["share"]
    vs = steady["versus"]["clone"]
    for i in range(PAPER.n_flatness):
        expected = 100 * (steady["policy"]["mean_abs"][i] / clone["mean_abs"][i] - 1)
        assert vs["mean_abs_change_pct"][i] == pytest.approx(expected, rel=1e-6)
        lo, hi = vs["ci95"]["mean_abs_change_pct"][i]
        assert lo <= vs["mean_abs_change_pct"][i] <= hi
    # the clone's own row is against the PI; versus.clone is the policy against the clone
    for i in range(PAPER.n_flatness):
        expected = 100 * (clone["mean_abs"][i] / steady["pi"]["mean_abs"][i] - 1)
        assert clone["mean_abs_change_pct"][i] == pytest.approx(expected, rel=1e-6)
    assert all(np.isfinite(logged["mean_abs"]))
    text = "\n".join(summary_lines(summary))
    assert "factory PI" not in text and "factory-PI" not in text
    assert "behaviour clone of the logged controller" in text and "logged behaviour" in text
    assert "clone vs logged behaviour [%]" in text
    assert "generic PI (not the mill's controller)" in text
    for name in FIGURES:
        fig = reports["historian"].figures.get(name)
        if fig is not None:
            assert not any("factory PI" in t for t in _texts(fig)), name
    out = runs["tmp"] / "historian-own-report"
    main([str(runs["historian"]), "--out", str(out)])
    md = (out / "report.md").read_text()
    assert "## Against the mill's own controller" in md and "factory PI" not in md
    assert "| behaviour clone |" in md and "| logged behaviour |" in md and "change vs clone" in md
    cells = " | ".join(f"{v:+.1f}" for v in fidelity["mean_abs_change_pct"])
    assert f"| behaviour clone vs logged behaviour [%] (worst seed) | {cells} |" in md
    # a clone that plays worse than the log: the verdict against the logged behaviour, why
    poor = json.loads(json.dumps(summary))
    poor_steady = poor["final"]["pnn"]["steady"]
    poor_steady["baselines"]["clone"]["mean_abs"] = [1.2 * v for v in logged["mean_abs"]]
    poor_steady["clone_fidelity"] = clone_fidelity(poor_steady["baselines"]["clone"], logged)
    poor["final"]["reference"] = own_reference(poor_steady)
    assert poor["final"]["reference"] == "logged"
    text = "\n".join(summary_lines(poor))
    assert "the behaviour clone plays the mill's controller worse than the log" in text
    # without a clone the texts do not claim one
    no_clone = json.loads(json.dumps(summary))
    no_clone["final"]["reference"] = "logged"
    del no_clone["final"]["pnn"]["steady"]["versus"]
    del no_clone["final"]["pnn"]["steady"]["baselines"]["clone"]
    del no_clone["final"]["pnn"]["steady"]["clone_fidelity"]
    no_clone["final"]["pnn"]["steady"]["ood_warning"] = None  # it named the clone's share
    text = "\n".join(summary_lines(no_clone))
    assert "behaviour clone" not in text and "logged behaviour" in text
    # a historian run headlined by the paper protocol still reports its steady own baselines
    out = runs["tmp"] / "historian-paper-report"
    main([str(runs["historian_paper"]), "--out", str(out)])
    md = (out / "report.md").read_text()
    steady_paper = runs["summaries"]["historian_paper"]["final"]["pnn"]["steady"]
    section = md.split("## Against the mill's own controller")[1].split("## ")[0]
    assert "| behaviour clone |" in section and "change vs clone" in section
    assert f"| **sql** | {steady_paper['policy']['mean_abs'][0]:.3g} |" in section
    # the simulated mill keeps its factory PI, and trains no clone
    sim = runs["summaries"][0]["final"]
    assert sim["pi"].startswith("factory PI") and "clone" not in sim["pnn"]["steady"]["baselines"]


def test_summary_json_has_the_documented_paths(runs):
    final = runs["summaries"][0]["final"]
    for where in ("pnn", "plant"):
        for protocol in ("steady", "paper"):
            res = final[where][protocol]
            assert res["policy_mean_abs"] == res["policy"]["mean_abs"]
            assert res["pi_mean_abs"] == res["pi"]["mean_abs"]
            for key in ("steps", "mean_abs_change_pct", "std_abs_change_pct", "ci95"):
                assert key in res, (where, protocol, key)
    steady = final["plant"]["steady"]
    assert "policy_rate_limited" in steady["baselines"]  # the policy as its export runs it
    text = "\n".join(summary_lines(runs["summaries"][0]))
    assert "policy, export's rate limit" in text
    for name in ("pi_quiet", "pi_retuned", "oracle", "hold"):
        got = final["plant"]["baselines"][name]["steady"]["mean_abs"]
        assert got == steady["baselines"][name]["mean_abs"] and len(got) == 4
    assert len(steady["gap_closed"]) == 4


def test_learning_curves_have_the_pi_baseline_on_the_same_episodes(runs, reports):
    fig = reports["run"].figures["learning_curves"]
    pi = runs["summaries"][0]["eval_setting"]["curve_pi_return"]
    lines = [ln for ln in fig.axes[0].get_lines() if ln.get_label().startswith("factory PI")]
    assert len(lines) == 1 and lines[0].get_ydata()[0] == pytest.approx(pi)
    assert "16 episodes × 50 samples (10 s)" in fig.axes[0].get_title()


def test_mean_std_change_bars_carry_the_bootstrap_intervals(runs, reports):
    fig = reports["run"].figures["mean_std"]
    ci = runs["summaries"][0]["final"]["plant"]["steady"]["ci95"]  # the headline's
    for ax, stat in zip(fig.axes[2:], ("mean", "std"), strict=True):
        (whiskers,) = [c for c in ax.containers if isinstance(c, ErrorbarContainer)]
        segments = whiskers.lines[2][0].get_segments()  # one vertical line per bar
        got = [sorted((s[0][1], s[1][1])) for s in segments]
        np.testing.assert_allclose(got, ci[f"{stat}_abs_change_pct"], atol=1e-4)


def test_sweep_of_two_seeds_reports_without_nan_and_without_a_self_comparison(runs, reports):
    rep = reports["sweep"]
    gap = rep.figures["reality_gap"]
    assert gap is not None and "needs ≥ 3 runs" in gap.axes[0].get_title()
    assert list(rep.groups["seeds"]) == [2]
    table = rep.improvement["pnn"]
    assert list(table.columns) == ["factory PI"]  # one group: nothing to compare it with
    out = runs["sweep"] / "report"
    shutil.rmtree(out, ignore_errors=True)
    main([str(runs["sweep"])])
    for name in FIGURES:
        assert (out / f"{name}.png").stat().st_size > 1000, name
    md = (out / "report.md").read_text()
    assert "Spearman ρ: needs ≥ 3 runs (here 2)" in md and "E episodes" not in md
    assert not re.search(r"\bnan\b", md, re.IGNORECASE)
    assert "16 episodes × 50 samples (10 s)" in md and "32 episodes" in md
    # per zone group across the width: the change of the group's mean, as the summary has it
    groups = {"quarters": (1, 2), "edges": (0, 3)}
    changes = {}
    for seed in (0, 1):
        for where in ("pnn", "plant"):
            res = runs["summaries"][seed]["final"][where]["steady"]
            want = {
                n: 100 * (sum(res["policy"]["mean_abs"][i] for i in idx)
                          / sum(res["pi"]["mean_abs"][i] for i in idx) - 1)
                for n, idx in groups.items()
            }  # fmt: skip
            assert res["zone_groups"] == pytest.approx(want), (seed, where)
            changes.setdefault(where, []).append(want["edges"])
    rows = md.splitlines()
    edges = [row for row in rows if "on the true plant" in row and row.startswith("| **")]
    plant = changes["plant"]
    shown = f"{sum(plant) / 2:+.1f} [{min(plant):+.1f}, {max(plant):+.1f}]"
    assert "## Per zone group across the width" in md and shown in edges[-1]


def test_improvement_table_compares_groups_only_when_there_are_two():
    runs = pd.DataFrame(
        {
            "group": ["a", "a", "b", "b"],
            "pnn_return": [1.0, 2.0, 3.0, 0.0],
            "pnn_pi_return": [1.5, 1.5, 1.5, 1.5],
        }
    )
    table = improvement_table(runs)
    assert list(table.columns) == ["a", "b", "factory PI"]
    assert np.isnan(table.loc["a", "a"]) and table.loc["a", "b"] == 0.5
    assert list(table["factory PI"]) == [0.5, 0.5]
    one = improvement_table(runs[runs.group == "a"])
    assert list(one.columns) == ["factory PI"]
    assert improvement_table(runs, "plant").empty


# --------------------------------------------------------------------------- evaluation
def test_compare_with_pi_stores_the_actions_and_start_of_the_traced_episodes():
    pi = PIController(batch_size=4, seed=7)
    _, traces = compare_with_pi(
        lambda s: MillEnv(4, coil_length=100, seed=s), pi, 30, pi_seed=7, env_seed=3
    )
    low, high = PAPER.action_bounds()
    for who in ("policy", "pi"):
        a = traces[f"{who}_action"]
        assert a.shape == (4, 30, PAPER.n_actions)
        assert ((a >= low - 1e-4) & (a <= high + 1e-4)).all()
    assert torch.equal(traces["policy_action"], traces["pi_action"])  # PI against itself
    assert traces["initial_observation"].shape == (4, PAPER.n_flatness)


def test_trace_start_finds_the_logged_coil_of_an_initial_state():
    view = {
        "observation": torch.tensor([[0.0, 1], [2, 3], [2, 3]]),
        "coil_id": torch.tensor([0, 1, 2]),
        "step": torch.tensor([0, 0, 5]),
    }
    meta = {"coil_ids": ["A7", "B2", "C9"]}
    assert trace_start(view, meta, torch.tensor([2.0, 3])) == {"coil_id": "B2", "step": 0}
    assert trace_start(view, meta, torch.tensor([9.0, 9])) is None
    assert json.dumps(trace_start(view, meta, torch.tensor([0.0, 1])))  # JSON for the summary


# ------------------------------------------------------------- runs over seeds: --seeds
def _seed_run(root, name, plant, model, level, ood=False, teacher=None):
    """A run directory whose summary holds the steady comparison the seed table reads: the
    change against the PI on the plant and in the model per state [%], the policy's mean
    |flatness - target| (the yardsticks: the PI at 1.0, the re-tuned PI at 0.5, the oracle at
    0.25), and, when given, the change against its teacher."""
    steady = {
        "mean_abs_change_pct": plant,
        "gap_closed": [0.5] * 4,
        "policy_mean_abs": level,
        "pi_mean_abs": [1.0] * 4,
        "baselines": {"pi_retuned": {"mean_abs": [0.5] * 4}, "oracle": {"mean_abs": [0.25] * 4}},
    }
    if teacher is not None:
        steady["versus"] = {"teacher": {"mean_abs_change_pct": teacher}}
    final = {"plant": {"steady": steady}, "pnn": {"steady": {"mean_abs_change_pct": model}}}
    final["pnn"]["steady"]["ood_warning"] = "out of the data" if ood else None
    run = root / name
    run.mkdir()
    (run / "summary.json").write_text(json.dumps({"final": final}))
    return str(run)


def test_the_seed_table_of_a_small_sweep(tmp_path, capsys):
    """Two configurations of two seeds: the rows' means, 95 % t-intervals (t(0.975, 1) =
    12.706: a spread of +-1 gives +-13), ranges, sign checks and flags; the yardsticks; the
    teacher line of the one that has a teacher; the pairing, seed by seed."""
    model = [-5, -5, +5, -5]  # the sign of state 3 against the plant's
    a = [
        _seed_run(tmp_path, "a0", [-21, -40, -10, -50], model, [0.5] * 4, True, [1, 2, 3, 4]),
        _seed_run(tmp_path, "a1", [-19, -40, -10, -50], model, [0.5] * 4, False, [3, 2, 3, 6]),
    ]
    b = [
        _seed_run(tmp_path, "b0", [+10, -20, -20, -20], [+5, -5, -5, -5], [1.0] * 4),
        _seed_run(tmp_path, "b1", [+10, -20, -20, -20], [+5, -5, -5, -5], [1.0] * 4),
    ]
    main(["--seeds", f"A={','.join(a)}", f"B={','.join(b)}", "--paired", "A:B"])
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].startswith("| configuration | seeds | vs PI, true plant [%] |")
    assert lines[2] == (
        "| A | 2 | -20 [-33, -7] -40 [-40, -40] -10 [-10, -10] -50 [-50, -50] | "
        "-21…-19, -40…-40, -10…-10, -50…-50 | +0.50 +0.50 +0.50 +0.50 | "
        "0.500 0.500 0.500 0.500 | +0 +0 +0 +0 | -5 -5 +5 -5 (sign disagrees in state 3) | 1/2 |"
    )
    assert lines[3] == (
        "| B | 2 | +10 [+10, +10] -20 [-20, -20] -20 [-20, -20] -20 [-20, -20] | "
        "+10…+10, -20…-20, -20…-20, -20…-20 | +0.50 +0.50 +0.50 +0.50 | "
        "1.000 1.000 1.000 1.000 | +100 +100 +100 +100 | +5 -5 -5 -5 (sign agrees in every "
        "state) | 0/2 |"
    )
    assert lines[4] == (
        "yardsticks (I): factory PI 1.000 / 1.000 / 1.000 / 1.000; "
        "re-tuned PI 0.500 / 0.500 / 0.500 / 0.500; oracle 0.250 / 0.250 / 0.250 / 0.250"
    )
    assert lines[5] == (
        "A against its teacher (the learned MPC of the same seed) [%]: +2.0 [-10.7, +14.7] "
        "+2.0 [+2.0, +2.0] +3.0 [+3.0, +3.0] +5.0 [-7.7, +17.7]; worst seed +3.0 +2.0 +3.0 +6.0"
    )
    assert lines[6] == (
        "A against B, seed by seed [%]: -50.0 [-50.0, -50.0] -50.0 [-50.0, -50.0] "
        "-50.0 [-50.0, -50.0] -50.0 [-50.0, -50.0]"
    )
    assert len(lines) == 7


def test_the_seed_table_names_what_it_cannot_read(tmp_path, capsys):
    """A directory without a summary and a pairing of unequal configurations stop with exit
    code 2 and a message naming the file or the labels; a summary without the steady
    comparison names the key."""
    run = _seed_run(tmp_path, "r0", [-10] * 4, [-10] * 4, [0.5] * 4)
    cases = [
        (["--seeds", f"A={run},{tmp_path / 'nothing'}"], "nothing/summary.json"),
        (["--seeds", f"A={run}", f"B={run}", "--paired", "A:B"], "A has 1, B has 1"),
        (["--seeds", f"A={run}", "--paired", "A:C"], "no configuration 'C'"),
    ]
    (tmp_path / "paper").mkdir()
    (tmp_path / "paper" / "summary.json").write_text(json.dumps({"final": {"plant": {}}}))
    cases.append((["--seeds", f"A={tmp_path / 'paper'}"], "no final.plant.steady"))
    for argv, message in cases:
        with pytest.raises(SystemExit) as end:
            main(argv)
        assert end.value.code == 2, argv
        assert message in capsys.readouterr().err, argv
    bad = [["--seeds", "A"], ["--seeds", f"A={run}", f"A={run}"], [run, "--paired", "A:B"], []]
    for argv in bad:  # not LABEL=RUN, a label twice, --paired without --seeds, nothing
        with pytest.raises(SystemExit) as end:
            main(argv)
        assert end.value.code == 2, argv


def test_more_actuators_than_panels_are_drawn_as_maps_none_left_out():
    """A stand of more than four actuators (spray zones): every actuator's setpoint is in the
    maps, in % of its own range, and in the per-actuator panels, none dropped."""
    import matplotlib.pyplot as plt

    from flatness.report.figures.traces import _grid, _setpoint_maps

    names = [f"spray_{j}" for j in range(7)]
    signals = [{"name": n, "low": 0.0, "high": 100.0 + 10 * j} for j, n in enumerate(names)]
    rng = np.random.default_rng(0)
    actions = {w: rng.uniform(0, 100, size=(30, 7)) for w in ("pi", "policy")}
    style = {w: {"color": "k", "label": w, "lw": 1} for w in ("pi", "policy")}
    fig, axes, timed = _grid(2, False, True)
    _setpoint_maps(fig, axes[:, 1], np.arange(30) * 0.2, actions, signals, style)
    span = np.array([s["high"] - s["low"] for s in signals])
    for ax, who in zip(axes[:2, 1], ("pi", "policy"), strict=True):
        shown = np.asarray(ax.collections[0].get_array()).reshape(7, 30)
        np.testing.assert_allclose(shown, (100 * actions[who] / span).T)
        assert [t.get_text() for t in ax.get_yticklabels()] == names
    means = axes[2, 1].get_lines()[1].get_ydata()
    np.testing.assert_allclose(means, (100 * actions["policy"] / span).mean(0))
    assert axes[2, 1] not in timed and axes[0, 1] in timed
    plt.close(fig)
