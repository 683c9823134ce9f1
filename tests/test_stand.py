"""The stand's description (flatness.stand): the paper's Table 1 as data, overrides, the
guards on a description a user writes, and its round trip through a dataset's meta."""

import copy

import pandas as pd
import pytest
import torch
import yaml

from flatness import schema
from flatness.cli.compose import compose_config
from flatness.cli.config import dataset_request_of
from flatness.evaluation.statistics import group_change
from flatness.schema import ConfigError
from flatness.stand import ZONE_GROUPS, Stand, paper, shipped, shipped_names


def test_the_paper_stand_is_table1():
    stand = paper()
    b = stand.bounds
    assert b["flatness_1"] == (-4.5, 21.0)
    assert b["flatness_4"] == (-20.0, 0.5)
    assert b["rolling_force_kN"] == (7056.0, 7448.0)
    assert b["roll_tilt_mm"] == (-0.01, 0.18)
    assert stand.log_columns[:3] == ("coil_id", "step", "time_s")
    assert stand.n_flatness == stand.n_actions == 4
    assert stand.positions == (-0.9, -0.6, 0.6, 0.9)
    assert stand.target == (0.0, 0.0, 0.0, 0.0)
    assert stand.disturbances == ()
    assert "paper" in shipped_names()


def test_bound_overrides_and_errors():
    stand = paper().with_bounds({"rolling_force_kN": [7000, 7600]})
    assert stand.bounds["rolling_force_kN"] == (7000.0, 7600.0)
    assert paper().bounds["rolling_force_kN"] == (7056.0, 7448.0)  # the shipped one unchanged
    low, _ = stand.action_bounds()
    assert float(low[0]) == 7000.0
    with pytest.raises(ConfigError, match=r"bounds.wr_bending_kN: low must be below high"):
        paper().with_bounds({"wr_bending_kN": [104, 65]})
    with pytest.raises(ConfigError, match=r"bounds.wr_bending_kN: low must be below high"):
        paper().with_bounds({"wr_bending_kN": [80, 80]})
    with pytest.raises(ConfigError, match=r"bounds.speed: unknown signal of stand 'paper'"):
        paper().with_bounds({"speed": [0, 1]})
    with pytest.raises(ConfigError, match=r"bounds.roll_tilt_mm must be a pair"):
        paper().with_bounds({"roll_tilt_mm": 3})


DROP = object()  # the key is removed
ZONE = {"position": 0.0, "unit": "I", "low": -1, "high": 1}
MEASURED = {"unit": "I", "low": 0, "high": 1}


@pytest.mark.parametrize(
    "path, value, message",
    [
        ("zones.flatness_2.position", 1.2, r"zones.flatness_2.position must lie in \[-1, 1\]"),
        ("zones.flatness_1.unit", DROP, r"stand.zones.flatness_1.unit is required"),
        ("actuators.wr_bending_kN.rate_limit", 0, r"wr_bending_kN.rate_limit must be > 0"),
        ("actuators.wr_bending_kN.low", 200.0, r"wr_bending_kN: low must be below high"),
        ("actuators.wr_bending_kN.gain", 1.0, r"wr_bending_kN: unknown key 'gain'"),
        ("zones.flatness_3.low", float("nan"), r"zones.flatness_3.low must be a finite number"),
        ("target", [0.0, 0.0, 0.0], r"stand.target must hold one value per zone \(4\)"),
        ("target", [0.0, 0.0, 0.0, 5.0], r"stand.target: 5.0 I for flatness_4 is outside"),
        ("disturbances.flatness_1", MEASURED, r"'flatness_1' is named in two roles"),
        ("zones.step", ZONE, r"'step' cannot name a signal"),
        ("actuators", {}, r"stand.actuators: a stand needs at least one"),
        ("rolls", 2, r"stand: unknown key 'rolls'"),
    ],
)
def test_a_bad_description_is_refused_naming_its_key(path, value, message):
    d = copy.deepcopy(paper().to_dict())
    *parents, last = path.split(".")
    node = d
    for key in parents:
        node = node[key]
    if value is DROP:
        node.pop(last)
    else:
        node[last] = value
    with pytest.raises(ConfigError, match=message):
        Stand.from_dict(d, "stand")


TRIM = {"unit": "kN", "low": -20, "high": 20, "rate_limit": 100, "reference": 0}


@pytest.mark.parametrize(
    "change, message",
    [
        ({"trims": "strip_speed"}, r"force_trim_kN.trims: 'strip_speed' is not a measured dist"),
        ({"low": 5.0}, r"force_trim_kN: a trim is a deviation from rolling_force_kN's own"),
        ({"reference": 30.0}, r"its reference inside them, got \[-20.0, 20.0\] and reference"),
        ({"position": 0.5}, r"force_trim_kN.trims: a trim has no position"),
    ],
)
def test_a_bad_trim_is_refused_naming_its_key(change, message):
    """A trim adds to another loop's setpoint: it names one of the stand's disturbances and
    bounds a deviation around zero."""
    d = copy.deepcopy(shipped("agc").to_dict())
    d["actuators"]["force_trim_kN"] = {**TRIM, "trims": "rolling_force_kN", **change}
    with pytest.raises(ConfigError, match=message):
        Stand.from_dict(d, "stand")
    d["actuators"]["force_trim_kN"] = {**TRIM, "trims": "rolling_force_kN"}
    d["actuators"]["second_trim_kN"] = {**TRIM, "trims": "rolling_force_kN"}
    with pytest.raises(ConfigError, match=r"rolling_force_kN is trimmed by force_trim_kN already"):
        Stand.from_dict(d, "stand")
    del d["actuators"]["second_trim_kN"]
    stand = Stand.from_dict(d, "stand")
    assert Stand.from_meta({"stand": stand.to_dict()}) == stand  # the trim in the record
    with pytest.raises(ConfigError, match=r"force_trim_kN: a trim is a deviation"):
        stand.with_bounds({"force_trim_kN": [5, 20]})  # the root bounds checked alike


def test_the_description_round_trips_through_the_meta():
    stand = paper().with_bounds({"ir_bending_kN": [80, 170]})
    assert Stand.from_meta({"stand": stand.to_dict()}) == stand
    assert shipped("paper") is paper()  # read once


def test_the_config_group_is_the_shipped_description():
    """``stand=paper`` composed by Hydra, overridden by key and by the root ``bounds``, is
    the description the code reads without Hydra, changed only where it was told."""
    cfg = compose_config(
        "stand.actuators.wr_bending_kN.rate_limit=20", "bounds.rolling_force_kN=[7000,7600]"
    )
    stand = dataset_request_of(cfg).stand
    assert stand.rate_limits == (500.0, 20.0, 60.0, 0.1)
    assert stand.bounds["rolling_force_kN"] == (7000.0, 7600.0)
    untouched = dataset_request_of(compose_config()).stand
    assert untouched == paper()


def test_a_disturbance_the_twin_cannot_measure_is_refused_by_name():
    cfg = compose_config("+stand.disturbances.strip_width_mm={unit: mm, low: 800, high: 2000}")
    with pytest.raises(ConfigError, match=r"stand.disturbances.strip_width_mm: the simulator"):
        dataset_request_of(cfg)  # the simulated log's stand, checked before any rolling


def test_action_scaling_roundtrip():
    low, high = paper().action_bounds()
    a = torch.stack([low, high, (low + high) / 2])
    s = schema.scale_action(a, low, high)
    assert torch.allclose(s[:, 0], torch.tensor([-1.0, 1.0, 0.0]))
    assert torch.allclose(schema.unscale_action(s, low, high), a)


def test_the_stand_s_values_reach_the_simulated_log_and_the_dataset(tmp_path):
    """What the stand says the simulator obeys, and the dataset records: an actuator's rate
    limit bounds its logged moves, a narrowed range its logged setpoints, and the meta's
    description is the one given (read back as it was written)."""
    from flatness.cli.compose import build_and_load

    cfg = compose_config(
        "data.num_coils=4",
        "data.coil_length=150",
        "stand.actuators.wr_bending_kN.rate_limit=5",
        "bounds.ir_bending_kN=[100,150]",
        cache_dir=tmp_path,
    )
    path, td, meta = build_and_load(cfg)
    stand = Stand.from_meta(meta)
    assert stand == dataset_request_of(cfg).stand
    assert stand.rate_limits[1] == 5.0 and stand.bounds["ir_bending_kN"] == (100.0, 150.0)
    log = pd.read_parquet(path / "log.parquet")
    moves = log.groupby("coil_id")["wr_bending_kN_actual"].diff().abs().dropna()
    assert moves.max() <= 5.0 * 0.2 + 1e-3  # the plant's rate limit, per 0.2 s sample
    assert moves.max() > 0.5  # and it does move, up to the limit
    ir = log["ir_bending_kN"]
    assert ir.min() >= 100.0 and ir.max() <= 150.0


def test_a_user_s_own_wider_stand_runs_end_to_end(tmp_path):
    """A stand described in the user's own config dir (eight zones across the width, the
    paper's actuators) through ``flatness-train experiment=recommended`` as a user runs it:
    every per-zone figure has its eight zones, the report draws the flatness as a map, and the
    exported controller reads the eight zones by name and unit."""
    import json

    from helpers import cli

    from flatness.export import export

    d = copy.deepcopy(paper().to_dict())
    positions = [-0.9, -0.7, -0.45, -0.15, 0.15, 0.45, 0.7, 0.9]
    zone = dict(d["zones"]["flatness_1"], low=-25.0, high=25.0)
    d["name"] = "wide8"
    d["zones"] = {f"zone_{i + 1}": dict(zone, position=x) for i, x in enumerate(positions)}
    d["target"] = [0.0] * 8
    (tmp_path / "conf" / "stand").mkdir(parents=True)
    (tmp_path / "conf" / "stand" / "wide8.yaml").write_text(yaml.safe_dump(d, sort_keys=False))
    args = ["--config-dir", str(tmp_path / "conf"), "experiment=recommended", "stand=wide8"]
    args += ["data.num_coils=12", "data.coil_length=160", "eval.final_episodes=4"]
    args += ["eval.steady_horizon=80", "hydra.run.dir=run", f"paths.cache_dir={tmp_path}/c"]
    done = cli(*args, cwd=tmp_path, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    steady = summary["final"]["plant"]["steady"]
    assert len(steady["policy"]["mean_abs"]) == len(steady["mean_abs_change_pct"]) == 8
    assert (tmp_path / "run" / "report" / "traces.png").is_file()
    onnx = export(tmp_path / "run" / "policy.pt")
    side = json.loads(onnx.with_name(onnx.name + ".json").read_text())
    obs = side["inputs"]["observation"]
    zones = {n.split("[")[0]: u for n, u in zip(obs["signals"], obs["units"], strict=True)}
    zones = {n: u for n, u in zones.items() if n.startswith("zone_")}
    assert zones == dict.fromkeys(d["zones"], "I")
    assert side["outputs"]["action"]["signals"] == list(paper().action_names)


def test_zone_groups_across_the_width():
    """Zones are grouped by |position|: the paper's reference points into quarters (±0.6)
    and edges (±0.9), no centre; the wide stand's 24 zones symmetrically into each group,
    every zone in one; a group's change is that of its mean |flatness - target| (zones
    weighed alike), not the mean of its zones' % changes."""
    assert paper().zone_groups() == {"quarters": (1, 2), "edges": (0, 3)}
    wide = shipped("wide")
    groups = wide.zone_groups()
    assert list(groups) == ["centre", "quarters", "edges"]
    assert sorted(i for idx in groups.values() for i in idx) == list(range(wide.n_flatness))
    for name, idx in groups.items():
        where = sorted(round(wide.positions[i], 6) for i in idx)
        assert where == sorted(-x for x in where), name  # symmetric about the centre
        assert all(abs(x) < b for x in where for n, b in ZONE_GROUPS if n == name)
    change = group_change({"both": (0, 1), "one": (1,)}, [2.0, 3.0], [1.0, 3.0])
    assert change == {"both": 25.0, "one": 0.0}  # (2 + 3) / (1 + 3): +25 %, not +50 %


@pytest.mark.parametrize(
    "zone, message",
    [
        ({"unit": "N/mm2"}, r"flatness_2.modulus_GPa is required \(> 0\) for a zone in tension"),
        ({"unit": "MPa", "modulus_GPa": 0}, r"flatness_2.modulus_GPa is required"),
        ({"modulus_GPa": 210}, r"flatness_2.modulus_GPa: a zone in I needs no modulus"),
        ({"unit": "kN"}, r"flatness_2.unit: a zone reports I or tension stress"),
    ],
)
def test_a_zone_reports_i_or_tension_stress_with_its_modulus(zone, message):
    d = copy.deepcopy(paper().to_dict())
    d["zones"]["flatness_2"].update(zone)
    with pytest.raises(ConfigError, match=message):
        Stand.from_dict(d, "stand")
    d["zones"]["flatness_2"].update(unit="MPa", modulus_GPa=200)
    stand = Stand.from_dict(d, "stand")
    assert stand.zones[1].unit == "N/mm2" and stand.zones[1].to_i == -0.5
    assert stand.zones[0].to_i == 1.0 and Stand.from_meta({"stand": stand.to_dict()}) == stand
