"""benchmarks/studies/bench_mills.py: its counts on hand-made summaries with known answers (a
recommended controller the plant finds worse in one state is a false go; an out-of-data
warning withholds the recommendation), and a run on two small mills of the family."""

import json

import pytest

from benchmarks.studies import bench_mills

IDENT = {
    "actuators": ["rolling_force_kN", "wr_bending_kN", "ir_bending_kN", "roll_tilt_mm"],
    "gain_sensor": ["flatness_1"] * 4,
    "gain_rel_sd": [0.05] * 4,
    "independent_sd": [1.0] * 4,
    "range": [100.0] * 4,
    "coils": 80,
}


def summary(plant, gap, model, ood=None, spread=None):
    ident = IDENT if spread is None else {**IDENT, "gain_rel_sd": spread}
    ci = [[c - 3, c + 3] for c in model]
    return {
        "pnn": {"identifiability": ident},
        "final": {
            "plant": {"steady": {"mean_abs_change_pct": plant, "gap_closed": gap}},
            "pnn": {
                "steady": {
                    "mean_abs_change_pct": model,
                    "ci95": {"mean_abs_change_pct": ci},
                    "ood_warning": ood,
                }
            },
        },
    }


def test_the_counts_on_known_cases():
    rows = [
        # a win in every state, half the gap everywhere, recommended: the good case
        bench_mills.mill_row(summary([-30, -40, -10, -50], [0.6, 0.7, 0.5, 0.8], [-20] * 4)),
        # recommended (detuned: its intervals end within the verdict's margin of zero), yet the
        # plant finds it worse in one state: a false go
        bench_mills.mill_row(summary([-30, -40, +0.5, -50], [0.6, 0.7, -0.1, 0.8], [-5] * 4)),
        # the model sees a loss in one state: not recommended, so no false go
        bench_mills.mill_row(summary([+5, -40, -30, -50], [-0.1, 0.7, 0.5, 0.8], [1, -5, -5, -5])),
        # better everywhere in the model, but its rollouts leave the data: withheld
        bench_mills.mill_row(
            summary([+20, +1, -30, -50], [-0.3, -0.1, 0.5, 0.8], [-9] * 4, ood="WARNING ...")
        ),
        # a win just short of 10 % in one state; a gap just short of half in one
        bench_mills.mill_row(summary([-9.9, -40, -30, -50], [0.6, 0.49, 0.5, 0.8], [-20] * 4)),
        # a loosely determined gain: recommended with detuning, and worse on the plant in a
        # state: a false go all the same
        bench_mills.mill_row(
            summary([-30, +2, -30, -50], [0.6, -0.1, 0.5, 0.8], [-20] * 4, spread=[0.3] * 4)
        ),
        # a gain the log does not identify: withheld, however good the model finds it
        bench_mills.mill_row(
            summary([+9, -40, -30, -50], [-0.2, 0.7, 0.5, 0.8], [-20] * 4, spread=[0.9] * 4)
        ),
    ]
    assert [r["recommendation"] for r in rows] == (
        ["recommend", "recommend with detuning", "do not deploy", "do not deploy", "recommend"]
        + ["recommend with detuning", "do not deploy"]
    )
    assert [r["false_go"] for r in rows] == [False, True, False, False, False, True, False]
    assert [r["false_no_go"] for r in rows] == [False] * 7
    # intervals of +-3 around the model's change: none holds the plant's change
    assert bench_mills.coverage(rows) == (0, 28)
    assert bench_mills.tally(rows) == {
        "mills": 7, "path": "simulator", "win_every_state": 1, "gap_half": 1, "false_go": 2,
        "false_no_go": 0, "coverage": "0.00", "margin": "26.0",
    }  # fmt: skip
    # the margin: the 95th percentile of plant - upper end over the states (here the 27th of
    # 28 from below: the second largest, 26 on the fourth and the seventh mill alike)
    assert bench_mills.margin(rows) == 26.0
    # on 20 states of excess 0, 1, ..., 19 the 19th from below; where every interval holds
    # the plant's change with room to spare, none
    known = [{"interval": [[-10.0, -5.0 - e]], "change": [-5.0]} for e in range(20)]
    assert bench_mills.margin(known) == 18.0
    assert bench_mills.margin([{"interval": [[-9.0, -1.0]] * 4, "change": [-5.0] * 4}]) == 0.0
    assert bench_mills.margin([{"interval": None, "change": [-5.0] * 4}]) is None
    # the plant finds it >= 10 % better in every state, the tool says do not deploy: a false
    # no-go; just short of 10 % in a state it is none
    for plant, expected in (([-30, -40, -10, -50], True), ([-30, -40, -9.9, -50], False)):
        no = {**summary(plant, [0.6] * 4, [-20] * 4), "verdict": {"verdict": "do not deploy"}}
        row = bench_mills.mill_row(no)
        assert row["false_no_go"] is expected and not row["false_go"]
    # the user's path: the plant's answer given beside the summary, the interval the verdict
    # judged (against the clone), not the steady result's against the generic PI
    user = summary([+50] * 4, [-1] * 4, [+40] * 4)
    user["verdict"] = {
        "verdict": "recommend", "model_change_pct": [-20] * 4, "model_ci95": [[-25, -15]] * 4,
    }  # fmt: skip
    answer = {"mean_abs_change_pct": [-18, -30, -16, -24], "gap_closed": [0.6] * 4}
    row = bench_mills.mill_row(user, plant=answer)
    assert row["change"] == [-18, -30, -16, -24] and row["model"] == [-20] * 4
    assert bench_mills.coverage([row]) == (3, 4) and row["win"] and not row["false_go"]
    # a summary that holds its verdict is read as it is
    kept = {**summary([-30] * 4, [0.6] * 4, [-20] * 4), "verdict": {"verdict": "do not deploy"}}
    assert bench_mills.recommendation(kept) == "do not deploy"


@pytest.mark.slow  # about three minutes: two small mills, each run on both paths
def test_the_benchmark_runs_on_two_small_mills_on_both_paths(tmp_path, capsys):
    smoke = ["data.num_coils=20", "data.coil_length=200", "eval.steady_horizon=140"]
    smoke += ["eval.episodes=16", "eval.final_episodes=32", "model.quality.horizons=[1,10]"]
    argv = ["--mills", "2", "--first-seed", "1000", "--out", str(tmp_path), "--path", "both"]
    counts = bench_mills.main([*argv, "--", *smoke])
    out = capsys.readouterr().out.strip().splitlines()
    last = [line for line in out if line.startswith("mills=")]
    assert last == [" ".join(f"{k}={v}" for k, v in counts[p].items()) for p in bench_mills.PATHS]
    assert out[-1].startswith("mills=2 path=historian ")
    assert {counts[p]["mills"] for p in bench_mills.PATHS} == {2}
    for seed in (1000, 1001):
        sim = tmp_path / f"mill_{seed}"
        assert bench_mills._drawn(sim)["seed"] == seed
        summary = json.loads((sim / "summary.json").read_text())
        assert summary["algo"] == "mpc"
        user = json.loads((sim / "historian" / "summary.json").read_text())
        # the user's path knows only the file: no plant, the generic PI, the clone
        assert "plant" not in user["final"] and user["final"]["pi"] != summary["final"]["pi"]
        assert "clone" in user["final"]["pnn"]["steady"]["versus"]
        assert user["dataset"] != summary["dataset"]
        # one log, one dataset, hence one controller: the plant's answer is the same
        assert bench_mills._same_dataset(sim, sim / "historian")
        plant = json.loads((sim / "historian" / "plant.json").read_text())
        assert plant["mean_abs_change_pct"] == pytest.approx(
            summary["final"]["plant"]["steady"]["mean_abs_change_pct"], abs=1e-6
        )
    # a second call reads the runs instead of training them again
    assert bench_mills.main([*argv, "--", *smoke]) == counts
