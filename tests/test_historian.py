"""A mill's own data: historian files, validation findings and policies, replay buffers."""

import json
import subprocess
import sys

import numpy as np
import pandas as pd
import pytest
import torch

from flatness import schema
from flatness.cli.compose import build, compose_config
from flatness.data.dataset import load_dataset
from flatness.data.historian import DataError
from flatness.data.mdp import build_transitions
from flatness.data.replay import make_replay_buffer
from flatness.data.validate import report_lines
from flatness.plant.simulate import simulate_log
from flatness.schema import ConfigError
from flatness.stand import paper

PAPER = paper()

SIGNALS = list(PAPER.flatness_names + PAPER.action_names)


def historian(tmp_path, path, *overrides):
    return compose_config(
        "data=historian",
        f"data.path={path}",
        "data.validation.min_coil_length=10",
        *overrides,
        cache_dir=tmp_path / "cache",
    )


@pytest.fixture(scope="module")
def log():
    """A clean historian-format log: 4 coils x 60 samples, columns as the schema names them."""
    return simulate_log(num_coils=4, coil_length=60, seed=11)[list(PAPER.log_columns)]


def write(df, path):
    if path.suffix == ".parquet":
        df.to_parquet(path, index=False)
    else:
        df.to_csv(path, index=False)
    return path


def assert_fails(tmp_path, path, match, *overrides, error=DataError):
    with pytest.raises(error, match=match) as info:
        build(historian(tmp_path, path, *overrides), report_dir=tmp_path)
    cache = tmp_path / "cache" / "dataset"
    assert not cache.exists() or not any(cache.iterdir()), "a dataset was written"
    return str(info.value)


def report_of(tmp_path, path, *overrides):
    out, meta, _ = build(historian(tmp_path, path, *overrides), report_dir=tmp_path)
    report = json.loads((out / "report.json").read_text())
    assert report == meta["validation"]
    return out, meta, report


# ------------------------------------------------------------------------- round trip
@pytest.mark.parametrize("mdp", ["paper", "history"])
def test_synthetic_log_through_historian_gives_identical_dataset(tmp_path, mdp):
    """One log, one dataset: the simulator's path and data=historian on its log.parquet, with
    nothing mapped by hand; on the history MDP the frames hold the actual positions the
    file has (a run reading 8 signals of a 12-signal frame would differ)."""
    common = [f"mdp={mdp}", "data.validation.min_coil_length=2"]
    if mdp == "history":
        common.append("mdp.history=4")
    synth, meta_s, _ = build(
        compose_config(
            "data.num_coils=6", "data.coil_length=50", *common, cache_dir=tmp_path / "cache"
        )
    )
    path = synth / "log.parquet"
    hist, meta_h, _ = build(
        compose_config("data=historian", f"data.path={path}", *common, cache_dir=tmp_path / "cache")
    )
    assert hist != synth
    a, _ = load_dataset(synth)
    b, _ = load_dataset(hist)
    assert (a == b).all()
    for key in ("split", "split_ranges", "normalisation", "content_hash", "coil_ids", "mdp"):
        assert meta_s[key] == meta_h[key], key
    assert meta_s["validation"]["columns"]["read"] == meta_h["validation"]["columns"]["read"]
    if mdp == "history":
        assert meta_h["mdp"]["frame"][-4:] == list(PAPER.actual_names)
        return
    # and the same transitions as the in-memory builder, up to the split order
    ref, coils = build_transitions(pd.read_parquet(path))
    order = torch.argsort(a["coil_id"] * 10_000 + a["step"])
    assert coils == meta_s["coil_ids"]
    assert (a[order] == ref).all()


def test_the_report_names_the_columns_not_read_and_not_used(tmp_path):
    """Nothing the file holds is left out without a word: a column no signal is read from,
    and signals the MDP does not observe, are in the report and on the screen."""
    log = simulate_log(num_coils=3, coil_length=40, seed=2)
    path = write(log.assign(SPEED_MPM=1.0), tmp_path / "log.parquet")
    _, meta, report = report_of(tmp_path, path)
    cols = report["columns"]
    assert cols["not_read"] == ["width_mm", "SPEED_MPM"]
    assert cols["not_used"] == list(PAPER.actual_names) and cols["not_used_by"] == "paper"
    assert cols["read"]["step"] == "step"
    assert not any(n in cols["read"] for n in PAPER.actual_names)
    text = "\n".join(report_lines(report))
    assert "not read: width_mm, SPEED_MPM" in text and "not observed by mdp=paper" in text
    # read by the MDPs that observe them
    _, _, report = report_of(tmp_path, path, "mdp=markov")
    assert report["columns"]["not_used"] == []
    assert report["columns"]["read"]["roll_tilt_mm_actual"] == "roll_tilt_mm_actual"
    # left unread on request
    _, _, report = report_of(tmp_path, path, "data.columns.step=null")
    assert "step" in report["columns"]["not_read"] and "step" not in report["columns"]["read"]


def _long(log: pd.DataFrame, labels: dict[str, str]) -> pd.DataFrame:
    """The log in the long layout: a row per zone and sample, the zone's label in ``zone``,
    its flatness in ``value``, every other column repeated on the sample's rows."""
    rest = [c for c in log.columns if c not in PAPER.flatness_names]
    long = log.melt(id_vars=rest, value_vars=list(labels), var_name="zone", value_name="value")
    long["zone"] = long["zone"].map(labels)
    long["order"] = long["zone"].map({v: i for i, v in enumerate(labels.values())})
    long = long.sort_values(["coil_id", "step", "order"], kind="stable").drop(columns="order")
    return long.reset_index(drop=True)


@pytest.mark.parametrize("suffix", [".csv", ".parquet"])
def test_a_long_export_gives_the_same_dataset_as_the_wide_one(tmp_path, suffix):
    """One log, one dataset, whatever the layout: the simulator's log written as one row per
    zone and sample (zones by their own labels, read in chunks that cut samples apart) gives
    the transitions, split and normalisation of the wide file; a label that is no zone, a
    zone twice in a sample, a sample without a zone are each named."""
    wide_log = simulate_log(num_coils=5, coil_length=120, seed=3)
    wide = write(wide_log, tmp_path / f"wide{suffix}")
    labels = {"flatness_1": "DS", "flatness_2": "DQ", "flatness_3": "OQ", "flatness_4": "OS"}
    long = write(_long(wide_log, labels), tmp_path / f"long{suffix}")
    maps = [f"data.columns.{z}={label}" for z, label in labels.items()]
    layout = ["data.layout=long", "data.value_column=value", "data.chunk_rows=1001", *maps]
    a_path, meta_a, _ = report_of(tmp_path, wide, "mdp=history", "mdp.history=4")
    b_path, meta_b, _ = report_of(tmp_path, long, "mdp=history", "mdp.history=4", *layout)
    a, _ = load_dataset(a_path)
    b, _ = load_dataset(b_path)
    assert (a == b).all()
    for key in ("split", "normalisation", "content_hash", "coil_ids", "mdp", "stand"):
        assert meta_a[key] == meta_b[key], key
    assert meta_b["validation"]["rows_read"] == len(wide_log)  # samples, not file rows
    fails = tmp_path / "fails"  # no dataset of these may be written
    fails.mkdir()
    bad = _long(wide_log, labels)
    bad.loc[5, "zone"] = "XX"
    msg = assert_fails(fails, write(bad, tmp_path / f"bad{suffix}"), "zone 'XX'", *layout)
    assert "row 5" in msg and "data.columns.<zone>=<label>" in msg
    twice = _long(wide_log, labels)
    twice.loc[6, "zone"] = "DS"  # row 6 is sample 1's third zone (OQ)
    twice = write(twice, tmp_path / f"twice{suffix}")
    assert_fails(fails, twice, r"row 6: zone 'DS' twice", *layout)
    lacking = write(_long(wide_log, labels).drop(index=[9]), tmp_path / f"lacking{suffix}")
    assert_fails(fails, lacking, r"missing, NaN or Inf.*column (DQ|flatness_2)", *layout)


def test_a_log_is_read_against_the_stand_s_signals(tmp_path, log):
    """The columns are the stand's: a log without one of its signals is refused naming the
    signal and the key to map it with; a mapping or a unit of a signal the stand does not have
    is refused with the stand's names; a stand whose range the log leaves is a finding."""
    path = write(log.drop(columns=["ir_bending_kN"]), tmp_path / "no_ir.parquet")
    msg = assert_fails(tmp_path, path, r"data.columns.ir_bending_kN \(looked for 'ir_bending_kN'\)")
    assert "Map them with data.columns.<signal>=<column>" in msg
    whole = write(log, tmp_path / "log.parquet")
    for key in ("data.columns.strip_speed=SPEED", "data.units.strip_speed=2"):
        with pytest.raises(ConfigError, match=r"strip_speed: not a signal of stand 'paper'"):
            build(historian(tmp_path, whole, key), report_dir=tmp_path)
    narrow = "stand.actuators.wr_bending_kN.high=70"  # the log's bending goes above it
    assert_fails(tmp_path, whole, r"outside the stand's bounds.*column wr_bending_kN", narrow)


def test_csv_and_parquet_directory_and_units(tmp_path, log):
    d = tmp_path / "export"
    d.mkdir()
    mn = log.assign(rolling_force_kN=log.rolling_force_kN / 1000.0)  # logged in MN
    mn = mn.rename(columns={"rolling_force_kN": "RF_MN", "coil_id": "Coil"})
    write(mn[mn.Coil <= 2], d / "a.csv")
    write(mn[mn.Coil > 2], d / "b.parquet")
    msg = assert_fails(tmp_path, d, "data.columns.coil_id")
    assert "data.columns.rolling_force_kN" in msg
    _, meta, report = report_of(
        tmp_path,
        d,
        "data.columns.coil_id=Coil",
        "data.columns.rolling_force_kN=RF_MN",
        "data.units.rolling_force_kN=1000",
    )
    assert meta["n_coils"] == 4 and report["rows_kept"] == len(log)
    ref, _ = build_transitions(log)
    td, _ = load_dataset(tmp_path / "cache" / "dataset" / meta["source"]["config_key"])
    assert torch.allclose(td["action"].sort(0).values, ref["action"].sort(0).values)


def test_markov_observation_holds_actual_positions_of_the_same_step(tmp_path):
    log = simulate_log(num_coils=3, coil_length=40, seed=2)
    bare = write(log.drop(columns=list(PAPER.actual_names)), tmp_path / "bare.parquet")
    msg = assert_fails(tmp_path, bare, "needs", "mdp=markov", error=DataError)
    assert "rolling_force_kN_actual" in msg
    # mapped to a column the file lacks: named, not silently dropped
    msg = assert_fails(
        tmp_path, bare, "data.columns.roll_tilt_mm_actual", "data.columns.roll_tilt_mm_actual=T"
    )
    assert "'T'" in msg
    path = write(log, tmp_path / "log.parquet")
    out, meta, _ = report_of(tmp_path, path, "mdp=markov")  # read under their own names
    td, _ = load_dataset(out)
    assert td["observation"].shape[-1] == 8
    assert meta["mdp"]["observation"][4:] == list(PAPER.actual_names)
    rows = log.set_index(["coil_id", "step"])
    for k in (0, 17, len(td) - 1):
        coil = meta["coil_ids"][int(td["coil_id"][k])]
        row = rows.loc[(coil, int(td["step"][k]))]
        assert np.allclose(td["observation"][k, 4:].numpy(), row[list(PAPER.actual_names)])
        assert np.allclose(td["observation"][k, :4].numpy(), row[list(PAPER.flatness_names)])


def test_increment_actions(tmp_path, log):
    path = write(log, tmp_path / "log.parquet")
    out, meta, _ = report_of(tmp_path, path, "mdp=history", "mdp.action=increment")
    td, _ = load_dataset(out)
    assert len(td) == 4 * 58 and meta["mdp"]["action_kind"] == "increment"
    rows = log.set_index(["coil_id", "step"])
    k = 5
    coil, step = meta["coil_ids"][int(td["coil_id"][k])], int(td["step"][k])
    want = rows.loc[(coil, step), SIGNALS[4:]].to_numpy() - rows.loc[(coil, step - 1), SIGNALS[4:]]
    assert np.allclose(td["action"][k].numpy(), want.to_numpy(np.float32), atol=1e-4)
    # the frame holds the setpoints in force (the previous row's), after the flatness
    previous = rows.loc[(coil, step - 1), SIGNALS[4:]].to_numpy(np.float32)
    assert np.allclose(td["observation"][k, 4:8].numpy(), previous, atol=1e-4)
    # scaled by the logged spread of the train increments, not by the actuators' range
    a, b = meta["split_ranges"]["train"]
    spread = np.percentile(np.abs(td["action"][a:b].numpy()), 99.0, axis=0)
    assert meta["normalisation"]["action"]["high"] == pytest.approx(spread.tolist(), rel=1e-5)
    assert meta["mdp"]["increment"]["spread"] == pytest.approx(spread.tolist(), rel=1e-5)


def test_increments_need_the_history_mdp(tmp_path, log):
    path = write(log, tmp_path / "log.parquet")
    msg = assert_fails(
        tmp_path,
        path,
        "mdp.action=increment needs mdp=history",
        "mdp.action=increment",
        error=ConfigError,
    )
    assert "setpoints in force" in msg


# --------------------------------------------------------------------- malformed files
def test_empty_file(tmp_path):
    (tmp_path / "empty.csv").write_text("")
    assert_fails(tmp_path, tmp_path / "empty.csv", "is empty")


def test_header_without_rows(tmp_path, log):
    path = write(log.iloc[:0], tmp_path / "none.csv")
    assert_fails(tmp_path, path, "has a header but no rows")


def test_truncated_parquet(tmp_path, log):
    path = write(log, tmp_path / "log.parquet")
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    assert_fails(tmp_path, path, "cannot read as Parquet")


def test_wrong_separator(tmp_path, log):
    path = tmp_path / "semicolon.csv"
    log.to_csv(path, index=False, sep=";")
    assert_fails(tmp_path, path, r"set data.csv_sep to ';'")


def test_wrong_decimal(tmp_path, log):
    path = tmp_path / "decimal.csv"
    log.to_csv(path, index=False, sep=";", decimal=",")
    msg = assert_fails(tmp_path, path, "text that is not a number", "data.csv_sep=';'")
    assert "data.csv_decimal to ','" in msg
    _, meta, _ = report_of(tmp_path, path, "data.csv_sep=';'", "data.csv_decimal=','")
    assert meta["validation"]["rows_kept"] == len(log)


def test_missing_coil_id_column(tmp_path, log):
    path = write(log.drop(columns=["coil_id"]), tmp_path / "nocoil.parquet")
    assert_fails(tmp_path, path, r"data.columns.coil_id \(looked for 'coil_id'\)")


def test_missing_file(tmp_path):
    assert_fails(tmp_path, tmp_path / "nope.csv", "does not exist")


def _broken(log, column, rows, value):
    bad = log.copy()
    bad[column] = bad[column].astype(object if isinstance(value, str) else bad[column].dtype)
    bad.loc[rows, column] = value
    return bad


@pytest.mark.parametrize("value", [np.nan, np.inf])
def test_nan_and_inf(tmp_path, log, value):
    path = write(_broken(log, "flatness_2", [10, 11, 12], value), tmp_path / "nan.parquet")
    msg = assert_fails(tmp_path, path, "3 missing, NaN or Inf")
    assert "row 10 column flatness_2" in msg and "data.validation.policy.nan" in msg
    out, meta, report = report_of(tmp_path, path, "data.validation.policy.nan=drop_rows")
    f = report["findings"]["nan"]
    assert f["count"] == 3 and f["rows_dropped"] == 3 and report["rows_kept"] == len(log) - 3
    # no transition crosses the dropped rows: coil 1 is in two pieces (10 and 47 samples)
    assert meta["n_transitions"] == (len(log) - 3) - 4 - 1
    assert report["coil_pieces"] == 5


def test_non_numeric_text(tmp_path, log):
    path = write(_broken(log, "wr_bending_kN", [30], "broken"), tmp_path / "text.csv")
    msg = assert_fails(tmp_path, path, "1 text that is not a number")
    assert "column wr_bending_kN (value broken)" in msg
    _, _, report = report_of(tmp_path, path, "data.validation.policy.non_numeric=drop_rows")
    assert report["findings"]["non_numeric"]["rows_dropped"] == 1


def test_out_of_bounds_and_unit_hint(tmp_path, log):
    path = write(log.assign(rolling_force_kN=log.rolling_force_kN / 1000), tmp_path / "mn.csv")
    msg = assert_fails(tmp_path, path, "outside the stand's bounds")
    assert (
        "data.units.rolling_force_kN=1000" in msg and "data.validation.policy.out_of_bounds" in msg
    )
    path = write(_broken(log, "ir_bending_kN", [5, 6], 250.0), tmp_path / "oob.parquet")
    _, meta, report = report_of(tmp_path, path, "data.validation.policy.out_of_bounds=clip")
    f = report["findings"]["out_of_bounds"]
    assert f["count"] == 2 and f["values_clipped"] == 2 and f["rows_dropped"] == 0
    assert meta["summary"]["ranges"]["ir_bending_kN"]["max"] == pytest.approx(180.0)


def test_duplicated_timestamps(tmp_path, log):
    bad = log.copy()
    bad.loc[20, "time_s"] = bad.loc[19, "time_s"]
    path = write(bad, tmp_path / "dup.parquet")
    assert_fails(tmp_path, path, "1 duplicated timestamp")
    _, _, report = report_of(tmp_path, path, "data.validation.policy.duplicate_time=drop_rows")
    assert report["findings"]["duplicate_time"]["rows_dropped"] == 1


def test_non_monotonic_timestamps(tmp_path, log):
    bad = log.copy()
    bad.loc[30:, "time_s"] -= 100.0  # a clock reset in coil 1 at row 30 (and later coils)
    bad.loc[60:, "time_s"] += 100.0
    path = write(bad, tmp_path / "back.parquet")
    assert_fails(tmp_path, path, "going back in time")
    _, meta, report = report_of(
        tmp_path, path, "data.validation.policy.non_monotonic_time=split_coil"
    )
    f = report["findings"]["non_monotonic_time"]
    assert f["coils_split"] == 1 and f["rows_dropped"] == 0 and report["coil_pieces"] == 5
    _, _, report = report_of(tmp_path, path, "data.validation.policy.non_monotonic_time=drop_rows")
    assert report["findings"]["non_monotonic_time"]["rows_dropped"] == 30


def test_gap(tmp_path, log):
    bad = log.copy()
    bad.loc[(bad.coil_id == 2) & (bad.step >= 25), "time_s"] += 5.0  # 25 periods missing
    path = write(bad, tmp_path / "gap.parquet")
    msg = assert_fails(tmp_path, path, "1 gap")
    assert "data.validation.policy.gap to split_coil" in msg
    _, meta, report = report_of(tmp_path, path, "data.validation.policy.gap=split_coil")
    assert report["findings"]["gap"]["coils_split"] == 1 and report["coil_pieces"] == 5
    assert meta["n_transitions"] == len(log) - 5


def test_short_coil(tmp_path, log):
    short = log[~((log.coil_id == 3) & (log.step >= 6))]
    path = write(short, tmp_path / "short.parquet")
    assert_fails(tmp_path, path, "1 coil piece")
    _, meta, report = report_of(tmp_path, path, "data.validation.policy.short_coil=drop_rows")
    assert report["findings"]["short_coil"]["rows_dropped"] == 6 and meta["n_coils"] == 3
    assert 3 not in meta["coil_ids"]


def test_stuck_sensor(tmp_path, log):
    bad = log.copy()
    rows = (bad.coil_id == 4) & bad.step.between(20, 49)
    bad.loc[rows, "flatness_3"] = 1.25
    path = write(bad, tmp_path / "stuck.parquet")
    msg = assert_fails(tmp_path, path, "1 stuck sensor", "data.validation.stuck_window=30")
    assert "column flatness_3" in msg
    drop = "data.validation.policy.stuck_sensor=drop_rows"
    _, meta, report = report_of(tmp_path, path, "data.validation.stuck_window=30", drop)
    assert report["findings"]["stuck_sensor"]["rows_dropped"] == 30 and report["coil_pieces"] == 5
    _, _, report = report_of(tmp_path, path, "data.validation.stuck_window=31")
    assert report["findings"]["stuck_sensor"]["count"] == 0


def test_interleaved_coils(tmp_path, log):
    bad = pd.concat(
        [log[log.coil_id == 1].iloc[:30], log[log.coil_id == 2], log[log.coil_id == 1].iloc[30:]]
    )
    path = write(bad, tmp_path / "interleaved.parquet")
    assert_fails(tmp_path, path, "not contiguous.*sort the export")


def test_findings_stream_across_chunks(tmp_path):
    """Coils longer than a chunk, findings near chunk edges: the same as in one chunk."""
    log = simulate_log(num_coils=5, coil_length=700, seed=1)[list(PAPER.log_columns)]
    log.loc[[999, 1000, 1001, 2500], "flatness_1"] = np.nan  # around the first chunk edge
    path = write(log, tmp_path / "long.parquet")
    outs = []
    for chunk in (1000, 1_000_000):
        out, meta, report = report_of(
            tmp_path, path, f"data.chunk_rows={chunk}", "data.validation.policy.nan=drop_rows"
        )
        outs.append((load_dataset(out)[0], meta["split"], report["coil_pieces"]))
    (a, split_a, pieces_a), (b, split_b, pieces_b) = outs
    assert (a == b).all() and split_a == split_b and pieces_a == pieces_b == 7


def test_cli_exit_code_and_report_file(tmp_path, log):
    path = write(_broken(log, "flatness_1", [3], np.nan), tmp_path / "nan.parquet")
    run = tmp_path / "run"
    out = subprocess.run(
        [
            sys.executable,
            "-m",
            "flatness.cli.data",
            "data=historian",
            f"data.path={path}",
            f"paths.cache_dir={tmp_path}/cache",
            f"hydra.run.dir={run}",
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert out.returncode == 3, out.stderr
    assert "the data failed validation" in out.stderr and "Traceback" not in out.stderr
    report = json.loads((run / "validation_report.json").read_text())
    assert report["status"] == "error" and report["findings"]["nan"]["first"][0]["row"] == 3
    assert "wrote no dataset" in report["note"]  # its row counts are not a dataset's


# ----------------------------------------------------------------------- replay buffer
def test_replay_buffer_split_and_seed(tmp_path):
    path, meta, _ = build(
        compose_config("data.num_coils=10", "data.coil_length=40", cache_dir=tmp_path / "cache")
    )
    code_of = {c: i for i, c in enumerate(meta["coil_ids"])}
    for split in ("train", "val", "test"):
        rb = make_replay_buffer(path, split, batch_size=64, seed=3)
        assert len(rb) == meta["split_transitions"][split]
        batch = rb.sample()
        allowed = torch.tensor([code_of[c] for c in meta["split"][split]])
        assert torch.isin(batch["coil_id"], allowed).all()
        assert batch["observation"].shape == (64, 4) and batch["next", "reward"].shape == (64, 1)
    a = make_replay_buffer(path, "train", 32, seed=5).sample()
    b = make_replay_buffer(path, "train", 32, seed=5).sample()
    c = make_replay_buffer(path, "train", 32, seed=6).sample()
    assert (a == b).all() and not (a["index"] == c["index"]).all()
    with pytest.raises(ConfigError, match="split must be one of"):
        make_replay_buffer(path, "holdout")
    # scaled actions, as the losses take them: the stored actions stay physical
    scaled = make_replay_buffer(path, "train", 32, seed=5, scale_actions=True).sample()
    low, high = (torch.tensor(meta["normalisation"]["action"][k]) for k in ("low", "high"))
    torch.testing.assert_close(scaled["action"], schema.scale_action(a["action"], low, high))
    assert scaled["action"].abs().max() <= 1 and (scaled["observation"] == a["observation"]).all()
    td, _ = load_dataset(path)
    assert td["action"][:, 0].min() > 1000  # rolling force in kN, untouched


def test_all_findings_reported_together(tmp_path, log):
    bad = log.assign(rolling_force_kN=log.rolling_force_kN / 1000)  # every row out of bounds
    bad.loc[5, "flatness_1"] = np.nan
    bad.loc[40, "time_s"] = bad.loc[39, "time_s"]
    path = write(bad, tmp_path / "many.csv")
    msg = assert_fails(tmp_path, path, "failed validation")
    assert "missing, NaN or Inf" in msg and "outside the stand's bounds" in msg
    assert "duplicated timestamp" in msg and "row 40 (line 42) column time_s" in msg
    report = json.loads((tmp_path / "validation_report.json").read_text())
    assert report["status"] == "error" and report["findings"]["out_of_bounds"]["count"] == 239


def test_historian_needs_a_path(tmp_path):
    with pytest.raises(ConfigError, match="data.path is required"):
        build(compose_config("data=historian", cache_dir=tmp_path / "cache"))


def test_few_coils_still_fill_every_split(tmp_path, log):
    path = write(log[log.coil_id <= 3], tmp_path / "three.parquet")
    _, meta, _ = report_of(tmp_path, path)
    assert [len(meta["split"][k]) for k in ("train", "val", "test")] == [1, 1, 1]


# ------------------------------------------------- a mill's own export, as a mill writes it
# Its tag names, ISO timestamps, force in MN, tilt in µm, extra columns, `;` and `,`.
MILL_TAGS = {
    "coil_id": "COIL_NO",
    "time_s": "TIMESTAMP",
    "flatness_1": "FLT_DS_EDGE",
    "flatness_2": "FLT_DS_QTR",
    "flatness_3": "FLT_OS_QTR",
    "flatness_4": "FLT_OS_EDGE",
    "rolling_force_kN": "RF_MN",
    "wr_bending_kN": "WRB_KN",
    "ir_bending_kN": "IRB_KN",
    "roll_tilt_mm": "TILT_UM",
}
MILL_COLUMNS = [f"data.columns.{k}={v}" for k, v in MILL_TAGS.items()]
MILL_UNITS = ["data.units.rolling_force_kN=1000", "data.units.roll_tilt_mm=0.001"]
MILL = ["data.csv_sep=';'", "data.csv_decimal=','", *MILL_COLUMNS, *MILL_UNITS]


def mill_frame(log, day=1):
    """``log`` as the mill's historian exports it, starting on 2026-12-<day> 06:00."""
    start = pd.Timestamp(f"2026-12-{day:02d}T06:00:00")
    stamp = start + pd.to_timedelta(log.time_s.round(6), unit="s")
    return pd.DataFrame(
        {
            "TIMESTAMP": stamp.dt.strftime("%Y-%m-%dT%H:%M:%S.%f").str[:-3].to_numpy(),
            "STAND": "S5",
            "COIL_NO": [f"C{day:02d}{c:04d}" for c in log.coil_id],
            "LINE_SPEED_MPM": 612.5,
            **{MILL_TAGS[n]: log[n].to_numpy() for n in PAPER.flatness_names},
            "RF_MN": (log.rolling_force_kN / 1000).to_numpy(),
            "WRB_KN": log.wr_bending_kN.to_numpy(),
            "IRB_KN": log.ir_bending_kN.to_numpy(),
            "TILT_UM": (log.roll_tilt_mm * 1000).to_numpy(),
            "STRIP_TEMP_C": 41.0,
        }
    )


def write_mill_csv(frame, path, cells=None, decimal=","):
    """Write ``frame`` as the mill does (``;``, decimal comma); ``cells``: {(row, column):
    text} written over the file's own text, as a historian writes a bad value."""
    frame.to_csv(path, sep=";", decimal=decimal, index=False)
    if cells:
        lines = path.read_text().splitlines()
        header = lines[0].split(";")
        for (row, column), text in cells.items():
            fields = lines[row + 1].split(";")
            fields[header.index(column)] = text
            lines[row + 1] = ";".join(fields)
        path.write_text("\n".join(lines) + "\n")
    return path


@pytest.mark.parametrize("decimal", [",", "."])
def test_one_text_cell_flags_only_its_row_in_both_decimal_modes(tmp_path, log, decimal):
    path = write_mill_csv(
        mill_frame(log), tmp_path / "mill.csv", {(30, "WRB_KN"): "Bad Input"}, decimal
    )
    mode = [*MILL, f"data.csv_decimal='{decimal}'"]
    msg = assert_fails(tmp_path, path, "1 text that is not a number", *mode)
    assert "row 30 (line 32) column WRB_KN (value Bad Input)" in msg
    assert "csv_decimal" not in msg  # the decimal mark is not the cause
    _, meta, report = report_of(
        tmp_path, path, *mode, "data.validation.policy.non_numeric=drop_rows"
    )
    f = report["findings"]["non_numeric"]
    assert f["count"] == 1 and f["rows_dropped"] == 1 and report["rows_kept"] == len(log) - 1
    assert meta["summary"]["ranges"]["wr_bending_kN"]["min"] > 60  # the numbers read as numbers


def daily_files(tmp_path, slow_day=None):
    """Four daily files of 2 coils each, the mill's format; ``slow_day`` logged at 0.4 s."""
    d = tmp_path / "export"
    d.mkdir()
    for day in range(1, 5):
        log = simulate_log(num_coils=2, coil_length=60, seed=day)[list(PAPER.log_columns)]
        if day == slow_day:
            log = log[log.step % 2 == 0]  # every other sample: 0.4 s
        write_mill_csv(mill_frame(log, day), d / f"mill_2026-12-{day:02d}.csv")
    return d


def test_a_file_at_another_sample_period_is_found(tmp_path):
    d = daily_files(tmp_path, slow_day=3)
    slow = str(d / "mill_2026-12-03.csv")
    msg = assert_fails(tmp_path, d, "2 coil.s. .or a coil.s rows in one file. logged", *MILL)
    assert f"first at {slow} row 0 (line 2) column TIMESTAMP" in msg
    assert "(value sample period 0.4 s, expected 0.2 s)" in msg
    assert "data.validation.policy.sample_period to drop_rows" in msg
    _, meta, report = report_of(
        tmp_path, d, *MILL, "data.validation.policy.sample_period=drop_rows"
    )
    f = report["findings"]["sample_period"]
    assert f["count"] == 2 and f["rows_dropped"] == 60 and meta["n_coils"] == 6
    assert report["file_sample_periods_s"][slow] == pytest.approx(0.4)
    assert report["sample_period_s"] == pytest.approx(0.2)
    assert "mill_2026-12-01.csv" in report["sample_period_from"]
    assert all(not c.startswith("C03") for c in meta["coil_ids"])


@pytest.mark.parametrize("stretch, found", [(1.15, True), (1.02, False)])
def test_the_sample_period_tolerance_is_a_share_of_the_period(tmp_path, stretch, found):
    """A file logged 15 % slower (0.23 s: 0.03 s off, less than the 5 % tolerance read as
    seconds would allow) is found; one 2 % off is not."""
    d = tmp_path / "export"
    d.mkdir()
    for day in range(1, 4):
        log = simulate_log(num_coils=2, coil_length=60, seed=day)[list(PAPER.log_columns)]
        if day == 2:
            log = log.assign(time_s=log.time_s * stretch)
        write_mill_csv(mill_frame(log, day), d / f"mill_2026-12-{day:02d}.csv")
    if found:
        msg = assert_fails(tmp_path, d, "2 coil.s. .or a coil.s rows in one file. logged", *MILL)
        assert "mill_2026-12-02.csv row 0 (line 2) column TIMESTAMP" in msg
        assert f"(value sample period {0.2 * stretch:.6g} s, expected 0.2 s)" in msg
    else:
        _, meta, report = report_of(tmp_path, d, *MILL)
        assert report["findings"]["sample_period"]["count"] == 0 and meta["n_coils"] == 6


def test_a_coil_that_runs_on_into_a_file_at_another_period_is_found(tmp_path):
    """Coil 2 has its first 60 samples in one file at 0.2 s and its next 60 in the next file
    at 0.4 s (every other sample), where coil 3 follows at 0.4 s: coil 2's median step is
    0.2 s and a 0.4 s step is no gap (< max_gap_periods); only a check per file finds it."""
    d = tmp_path / "export"
    d.mkdir()
    log = simulate_log(num_coils=3, coil_length=120, seed=4)[list(PAPER.log_columns)]
    in_first = (log.coil_id == 1) | ((log.coil_id == 2) & (log.step < 60))
    first, rest = log[in_first], log[~in_first & (log.step % 2 == 0)]
    write_mill_csv(mill_frame(first), d / "mill_2026-12-01.csv")
    write_mill_csv(mill_frame(rest), d / "mill_2026-12-02.csv")
    second = str(d / "mill_2026-12-02.csv")
    msg = assert_fails(tmp_path, d, "2 coil.s. .or a coil.s rows in one file. logged", *MILL)
    assert f"first at {second} row 0 (line 2) column TIMESTAMP" in msg
    _, meta, report = report_of(
        tmp_path, d, *MILL, "data.validation.policy.sample_period=drop_rows"
    )
    f = report["findings"]["sample_period"]
    assert f["count"] == 2 and f["rows_dropped"] == len(rest)
    assert report["rows_kept"] == len(first) and meta["n_coils"] == 2  # coil 3: all at 0.4 s
    assert report["file_sample_periods_s"][second] == pytest.approx(0.4)


def test_a_first_file_at_another_period_names_the_typical_one(tmp_path):
    d = daily_files(tmp_path, slow_day=1)
    msg = assert_fails(tmp_path, d, "6 coil.s. .or a coil.s rows in one file. logged", *MILL)
    assert "expected 0.4 s" in msg and "set data.validation.sample_period_s=0.2" in msg
    chosen = [*MILL, "data.validation.sample_period_s=0.2"]
    msg = assert_fails(tmp_path, d, "2 coil.s. .or a coil.s rows in one file. logged", *chosen)
    assert "mill_2026-12-01.csv row 0" in msg and "(data.validation.sample_period_s)" in msg


def test_clipping_a_whole_signal_stops_as_a_unit_error(tmp_path, log):
    path = write_mill_csv(mill_frame(log), tmp_path / "mill.csv")
    no_tilt_unit = [*MILL[:-1], "data.validation.policy.out_of_bounds=clip"]  # µm read as mm
    msg = assert_fails(tmp_path, path, "looks like a unit error", *no_tilt_unit)
    assert f"would clip {len(log)} of the {len(log)} values (100.0%) of column 'TILT_UM'" in msg
    assert "set data.units.roll_tilt_mm=0.001" in msg and "1000x too large" in msg
    assert "the bounds are [-0.01, 0.18] mm" in msg
    assert "data.validation.max_fix_fraction (now 0.05)" in msg
    report = json.loads((tmp_path / "validation_report.json").read_text())
    assert report["status"] == "error" and report["too_many_fixes"][0]["signal"] == "roll_tilt_mm"
    # dropping instead: the same; and a factor set wrong by hand is corrected from it
    drop = [*MILL[:-1], "data.units.roll_tilt_mm=0.1"]
    drop.append("data.validation.policy.out_of_bounds=drop_rows")
    msg = assert_fails(tmp_path, path, "would drop the rows of", *drop)
    assert "set data.units.roll_tilt_mm=0.001." in msg and "100x too large" in msg
    # asked for: the limit raised, every value clipped and counted
    _, _, report = report_of(tmp_path, path, *no_tilt_unit, "data.validation.max_fix_fraction=1")
    assert report["findings"]["out_of_bounds"]["values_clipped"] == len(log)
    # a spike is still clipped without a stop
    spiky = write_mill_csv(
        mill_frame(_broken(log, "ir_bending_kN", [5], 900.0)), tmp_path / "s.csv"
    )
    _, _, report = report_of(tmp_path, spiky, *MILL, "data.validation.policy.out_of_bounds=clip")
    assert (
        report["findings"]["out_of_bounds"]["values_clipped"] == 1 and not report["too_many_fixes"]
    )


def test_the_fix_limit_is_a_share_of_the_files_own_rows(tmp_path):
    """One file of four with 10 % of a signal clipped stops the run (2.5 % of all the rows
    would not), naming that file; the same fixes spread evenly over the files do not."""
    d = tmp_path / "export"
    d.mkdir()
    for day in range(1, 5):
        log = simulate_log(num_coils=2, coil_length=60, seed=day)[list(PAPER.log_columns)]
        if day == 3:  # 12 of its 120 values out of bounds
            log = _broken(log.reset_index(drop=True), "ir_bending_kN", list(range(5, 65, 5)), 900.0)
        write_mill_csv(mill_frame(log, day), d / f"mill_2026-12-{day:02d}.csv")
    clip = [*MILL, "data.validation.policy.out_of_bounds=clip"]
    msg = assert_fails(tmp_path, d, "would clip 12 of the 120 values .10.0%.", *clip)
    assert "mill_2026-12-03.csv" in msg and "max_fix_fraction (now 0.05)" in msg
    spread = tmp_path / "spread"
    spread.mkdir()
    for day in range(1, 5):  # 3 of each file's 120 values (2.5 %): no stop
        log = simulate_log(num_coils=2, coil_length=60, seed=day)[list(PAPER.log_columns)]
        log = _broken(log.reset_index(drop=True), "ir_bending_kN", [7, 37, 97], 900.0)
        write_mill_csv(mill_frame(log, day), spread / f"mill_2026-12-{day:02d}.csv")
    _, _, report = report_of(tmp_path / "b", spread, *clip)
    assert report["findings"]["out_of_bounds"]["values_clipped"] == 12
    assert not report["too_many_fixes"]


def test_dropped_duplicate_rows_do_not_split_the_coil(tmp_path, log):
    frame = mill_frame(log)
    rows = list(range(70, 80))  # coil 2: ten samples each exported twice
    dup = pd.concat([frame, frame.iloc[rows]]).sort_index(kind="stable").reset_index(drop=True)
    path = write_mill_csv(dup, tmp_path / "dup.csv")
    msg = assert_fails(tmp_path, path, "10 duplicated timestamp", *MILL)
    assert "10 of them are exact copies of the previous row" in msg
    _, ref, _ = report_of(tmp_path, write_mill_csv(frame, tmp_path / "clean.csv"), *MILL)
    _, meta, report = report_of(
        tmp_path, path, *MILL, "data.validation.policy.duplicate_time=drop_rows"
    )
    assert report["findings"]["duplicate_time"]["rows_dropped"] == 10
    assert report["findings"]["short_coil"]["count"] == 0 and report["coil_pieces"] == 4
    assert meta["content_hash"] == ref["content_hash"]  # the very transitions of the clean file
    # a same-time row with other values: dropped, the coil stays whole too
    other = dup.copy()
    other.loc[71, "WRB_KN"] += 1.0
    path = write_mill_csv(other, tmp_path / "dup2.csv")
    _, meta, report = report_of(
        tmp_path, path, *MILL, "data.validation.policy.duplicate_time=drop_rows"
    )
    assert report["coil_pieces"] == 4 and meta["n_transitions"] == ref["n_transitions"]


def test_timestamps_in_findings_as_the_file_wrote_them(tmp_path, log):
    frame = mill_frame(log)
    frame.loc[40, "TIMESTAMP"] = frame.loc[39, "TIMESTAMP"]
    path = write_mill_csv(frame, tmp_path / "mill.csv")
    msg = assert_fails(tmp_path, path, "1 duplicated timestamp", *MILL)
    assert f"column TIMESTAMP (value {frame.loc[39, 'TIMESTAMP']})" in msg
    assert "2026-12-01T06:00:07.800" in msg and "179" not in msg  # no epoch seconds
    # a Parquet datetime column: ISO 8601
    pq = frame.assign(TIMESTAMP=pd.to_datetime(frame.TIMESTAMP))
    path = write(pq, tmp_path / "mill.parquet")
    msg = assert_fails(tmp_path, path, "1 duplicated timestamp", *MILL[2:])
    assert "column TIMESTAMP (value 2026-12-01T06:00:07.800)" in msg


def test_files_are_read_in_name_order_with_a_warning_when_not_time_order(tmp_path):
    d = tmp_path / "export"
    d.mkdir()
    for day, name in ((1, "b_first_day.csv"), (2, "a_second_day.csv")):
        log = simulate_log(num_coils=2, coil_length=40, seed=day)[list(PAPER.log_columns)]
        write_mill_csv(mill_frame(log, day), d / name)
    _, _, report = report_of(tmp_path, d, *MILL)
    assert [p.rsplit("/", 1)[-1] for p in report["files"]] == [
        "a_second_day.csv",
        "b_first_day.csv",
    ]
    (warning,) = report["warnings"]
    assert "b_first_day.csv starts at 2026-12-01T06:00:00" in warning and "name order" in warning


def test_files_out_of_time_order_are_named_when_they_interleave_a_coil(tmp_path):
    """Daily files named so that name order is not time order, with a coil running on over
    midnight: its rows are not contiguous, and the message says why (the file order)."""
    d = tmp_path / "export"
    d.mkdir()
    log = simulate_log(num_coils=3, coil_length=60, seed=2)[list(PAPER.log_columns)]
    day_one = (log.coil_id == 1) | ((log.coil_id == 2) & (log.step < 30))
    write_mill_csv(mill_frame(log[day_one]), d / "mill_30-11-2026.csv")
    write_mill_csv(mill_frame(log[~day_one]), d / "mill_01-12-2026.csv")  # read first
    msg = assert_fails(tmp_path, d, "whose rows are not contiguous", *MILL)
    assert "warning: " in msg and "mill_30-11-2026.csv starts at 2026-12-01T06:00:00" in msg
    assert "read in name order; if that is not their time order, rename them" in msg


def test_readme_documents_the_data_keys():
    from dataclasses import fields
    from pathlib import Path

    from flatness.data.validate import POLICIES, ValidationParams

    readme = (Path(__file__).parents[1] / "README.md").read_text()
    section = readme.split("## Your own mill's data", 1)[1].split("\n## ", 1)[0]
    for key in ("csv_sep", "csv_decimal", "csv_encoding", "chunk_rows", "name order"):
        assert key in section, key
    for f in fields(ValidationParams):
        assert f"`data.validation.{f.name}" in section, f.name
    for kind in POLICIES:
        assert f"| `{kind}` |" in section, kind


def test_flatness_outside_range_counts_only_the_rows_kept(tmp_path, log):
    """A spike of 500 I dropped by drop_rows is not among the values 'kept, counted'."""
    clean = write_mill_csv(mill_frame(log), tmp_path / "clean.csv")
    _, _, ref = report_of(tmp_path / "a", clean, *MILL)
    spiked = mill_frame(log)
    spiked.loc[17, "FLT_DS_EDGE"] = 500.0
    path = write_mill_csv(spiked, tmp_path / "spiked.csv")
    _, _, report = report_of(
        tmp_path / "b", path, *MILL, "data.validation.policy.out_of_bounds=drop_rows"
    )
    assert report["findings"]["out_of_bounds"]["rows_dropped"] == 1
    outside = dict(ref["flatness_outside_range"])
    outside["flatness_1"] -= int(not -4.5 <= log.flatness_1.iloc[17] <= 21.0)  # row 17 gone
    assert report["flatness_outside_range"] == outside


def test_a_numeric_value_in_a_finding_reads_as_in_the_file_not_as_float32_noise(tmp_path, log):
    frame = mill_frame(log)
    frame.loc[5, "WRB_KN"] = 123.456789  # beyond the 104 kN bound
    path = write_mill_csv(frame, tmp_path / "mill.csv")
    msg = assert_fails(tmp_path, path, "outside", *MILL)
    assert "row 5 (line 7) column WRB_KN (value 123.45679)" in msg  # not 123.45678710937500


@pytest.mark.parametrize("layout", ["wide", "long"])
def test_the_wide_stand_s_export_gives_the_twin_s_own_dataset(tmp_path, layout):
    """One log, one dataset on a stand of 24 zones, 11 actuators (8 spray zones) and the
    force under gauge control: its simulated log read back as a historian export, one
    column per zone or one row per zone and sample, with nothing but the stand given, is the
    simulator path's dataset."""
    from flatness.stand import shipped

    wide = shipped("wide")
    common = ["stand=wide", "mdp=history", "mdp.history=4", "data.validation.min_coil_length=2"]
    synth, meta_s, _ = build(
        compose_config(
            "data.num_coils=4", "data.coil_length=40", *common, cache_dir=tmp_path / "cache"
        )
    )
    path = synth / "log.parquet"
    extra = []
    if layout == "long":
        log = pd.read_parquet(path)
        labels = {z: z for z in wide.flatness_names}
        rest = [c for c in log.columns if c not in labels]
        long = log.melt(id_vars=rest, value_vars=list(labels), var_name="zone", value_name="v")
        long["order"] = long["zone"].map({z: i for i, z in enumerate(labels)})
        long = long.sort_values(["coil_id", "step", "order"], kind="stable").drop(columns="order")
        path = tmp_path / "long.parquet"
        long.reset_index(drop=True).to_parquet(path)
        extra = ["data.layout=long", "data.value_column=v"]
    hist, meta_h, _ = build(
        compose_config(
            "data=historian", f"data.path={path}", *common, *extra, cache_dir=tmp_path / "cache"
        )
    )
    a, _ = load_dataset(synth)
    b, _ = load_dataset(hist)
    assert (a == b).all()
    for key in ("split", "normalisation", "content_hash", "coil_ids", "mdp", "stand"):
        assert meta_s[key] == meta_h[key], key
    assert meta_h["mdp"]["frame"][-1] == "rolling_force_kN"
    assert len(meta_h["mdp"]["frame"]) == 24 + 11 + 11 + 1


STRESS = [
    o
    for z in ("flatness_1", "flatness_2", "flatness_3", "flatness_4")
    for o in (f"stand.zones.{z}.unit=N/mm2", f"+stand.zones.{z}.modulus_GPa=210")
]


def test_a_shapemeter_in_tension_stress_gives_the_dataset_in_i(tmp_path):
    """A stand whose shapemeter reports tension stress (N/mm2, the strip's modulus given):
    its twin logs the zones as the mill does, -2.1 N/mm2 per I at 210 GPa (a longer fibre
    carries less tension); read back, the simulator path's dataset and the historian
    export's are the four-zone twin's in I; the record keeps what the shapemeter reports."""
    common = ["stand=agc", "mdp=history", "mdp.history=4", "data.validation.min_coil_length=2"]
    sim = ["data.num_coils=4", "data.coil_length=60"]
    cache = tmp_path / "cache"
    plain, meta_i, _ = build(compose_config(*common, *sim, cache_dir=cache))
    stress, meta_s, _ = build(compose_config(*common, *sim, *STRESS, cache_dir=cache))
    log_i, log_s = pd.read_parquet(plain / "log.parquet"), pd.read_parquet(stress / "log.parquet")
    zones = ["flatness_1", "flatness_2", "flatness_3", "flatness_4"]
    assert np.allclose(log_s[zones], -2.1 * log_i[zones], rtol=1e-5, atol=1e-5)
    others = [c for c in log_i.columns if c not in zones]
    assert log_s[others].equals(log_i[others])
    a, _ = load_dataset(plain)
    b, _ = load_dataset(stress)
    for key in ("observation", ("next", "observation"), "action", ("next", "reward")):
        assert torch.allclose(a[key], b[key], rtol=1e-5, atol=1e-5), key
    zone = meta_s["stand"]["zones"]["flatness_1"]
    assert zone["unit"] == "N/mm2" and zone["modulus_GPa"] == 210
    hist, meta_h, _ = build(
        compose_config(
            "data=historian", f"data.path={stress / 'log.parquet'}", *common, *STRESS,
            cache_dir=cache,
        )
    )  # fmt: skip
    c, _ = load_dataset(hist)
    assert (b == c).all() and meta_h["stand"] == meta_s["stand"]
    for mean, where in ((150.0, "outside"), (30.0, "inside")):  # kept the mean tension
        absolute = log_s.assign(**{z: log_s[z] + mean for z in zones})  # beyond / inside range
        absolute.to_parquet(tmp_path / f"absolute{mean:g}.parquet")
        message = r"deviation from the strip's mean tension" if where == "outside" else (
            r"average \+30\.\d+ N/mm2 across the width in the median row"
        )  # fmt: skip
        with pytest.raises(DataError, match=message):
            build(
                compose_config(
                    "data=historian", f"data.path={tmp_path / f'absolute{mean:g}.parquet'}",
                    *common, *STRESS, cache_dir=cache,
                )
            )  # fmt: skip
