"""A measuring roll's zones, which a narrower strip leaves uncovered: masked from the strip's
width through the twin, the validation, the dataset and its reward, the statistics, the
factory PI's decomposition, the learned MPC's cost and the exported controller."""

from __future__ import annotations

import copy

import numpy as np
import pandas as pd
import pytest
import torch
from tensordict import TensorDict

from flatness.data.historian import DataError, HistorianSpec
from flatness.data.ingest import ingest
from flatness.data.validate import ValidationParams
from flatness.envs import MillEnv
from flatness.evaluation.rollout import error_stats, flatness_stats, next_flatness
from flatness.evaluation.statistics import group_change, paired_bootstrap
from flatness.plant.mill import MillParams, MillPlant
from flatness.plant.simulate import simulate_log
from flatness.plant.twin import legendre_basis, strip_error
from flatness.schema import ConfigError
from flatness.stand import STRIP_WIDTH, Stand, shipped

ROLL = shipped("measuring_roll")
SPLIT = {"train": 0.5, "val": 0.25, "test": 0.25}


def _ingest(tmp_path, frame: pd.DataFrame, name: str, *, layout: str = "wide", mdp="paper"):
    """The dataset of ``frame`` written as a Parquet export, read as the user's own."""
    path = tmp_path / f"{name}.parquet"
    frame.to_parquet(path)
    spec = HistorianSpec(layout=layout, value_column="v") if layout == "long" else HistorianSpec()
    out = tmp_path / name
    kwargs = {"history": 4} if mdp == "history" else {}
    meta, report = ingest(
        [path], spec, ValidationParams(), out, mdp=mdp, split_fractions=SPLIT, stand=ROLL, **kwargs
    )
    return TensorDict.load_memmap(out / "td"), meta, report


@pytest.fixture(scope="module")
def log():
    return simulate_log(num_coils=8, coil_length=60, seed=3, stand=ROLL)


def test_a_strip_covers_the_zones_its_width_reaches():
    """A zone is covered where its whole span lies on the strip: |position| + span / 2 at
    most half the width; the twin reports no value (NaN) exactly there and reads a covered
    zone at its centre's place on that strip, ``x = position_mm / (width / 2)``."""
    cover = ROLL.coverage(np.array([1000.0, 1352.0, 1351.0, np.nan]))
    assert cover.sum(-1).tolist() == [18, 26, 24, 0]  # 9 zones of 52 mm a side at 1000 mm
    assert cover[0, 4:22].all() and not cover[0, :4].any() and not cover[0, 22:].any()
    plant = MillPlant(MillParams(), batch_size=6, stand=ROLL, seed=1)
    y = plant.reset()
    assert torch.equal(torch.isnan(y), ~ROLL.coverage(plant.width_mm))
    c = torch.randn(6, plant.order, dtype=torch.float32)
    mm = torch.tensor([z.position_mm for z in ROLL.zones])
    x = mm / (plant.width_mm.unsqueeze(-1) / 2)
    want = torch.einsum("bk,bzk->bz", c, legendre_basis(x.clamp(-1, 1), plant.order))
    covered = plant.covered
    assert torch.allclose(plant.read(c)[covered], want[covered], atol=1e-5)
    assert (plant.read(c)[~covered] == 0).all()


def test_a_value_logged_off_the_strip_is_never_read(tmp_path, log):
    """Whatever a shapemeter writes beyond the strip's edge (a 0, a large number, text) the
    dataset is the one of the log with no value there: same observations, rewards and
    coverage; the report counts the values not read. A missing value at a covered zone is
    still a fault (naming the column)."""
    clean, meta, report = _ingest(tmp_path, log, "clean")
    off = ~ROLL.coverage(log[STRIP_WIDTH].to_numpy())
    assert off.any()
    noisy = log.copy()
    for k, zone in enumerate(ROLL.flatness_names):
        noisy.loc[off[:, k], zone] = 29.0  # inside the zone's range: only the width tells
    dirty, meta_d, report_d = _ingest(tmp_path, noisy, "dirty")
    assert (clean == dirty).all()
    assert meta["content_hash"] == meta_d["content_hash"]
    given = sum(c["values_not_read"] for c in report_d.off_strip.values())
    assert given == int(off.sum()) and not any(
        c["values_not_read"] for c in report.off_strip.values()
    )
    hole = log.copy()
    covered_row = int(np.flatnonzero(~off[:, 12])[5])
    hole.loc[covered_row, "zone_13"] = np.nan
    with pytest.raises(DataError, match=r"missing, NaN or Inf.*column zone_13"):
        _ingest(tmp_path, hole, "hole")


def test_the_reward_averages_over_the_covered_zones_and_the_rest_hold_the_target(tmp_path, log):
    """The dataset's reward is -mean |flatness - target| over the zones the strip covers
    (recomputed from the log's own values), a zone off the strip holds the target in the
    observation and its coverage is False; rolled narrower, the same flatness on the zones
    still covered gives the reward of those alone."""
    td, meta, _ = _ingest(tmp_path, log, "ds")
    obs, nxt = td["observation"][:, :26], td["next", "observation"][:, :26]
    cov, ncov = td["coverage"], td["next", "coverage"]
    assert not cov.all() and (obs[~cov] == 0).all() and (nxt[~ncov] == 0).all()
    want = -(nxt.abs() * ncov).sum(-1) / ncov.sum(-1)
    assert torch.allclose(td["next", "reward"].squeeze(-1), want)
    wide = log[log.coil_id == log.loc[log[STRIP_WIDTH].idxmax(), "coil_id"]].copy()
    assert ROLL.coverage(wide[STRIP_WIDTH].to_numpy()).all()
    narrow = wide.copy()
    narrow[STRIP_WIDTH], narrow["coil_id"] = 1000.0, 99  # the same readings, a narrower strip
    narrow["time_s"] += 1000.0
    both, meta2, _ = _ingest(tmp_path, pd.concat([wide, narrow], ignore_index=True), "narrow")
    raw = torch.tensor(wide[list(ROLL.flatness_names)].to_numpy()[1:], dtype=torch.float32)
    inside = torch.tensor(ROLL.coverage(np.array(1000.0)))
    for coil, zones in (
        (99, inside),
        (int(wide.coil_id.iloc[0]), torch.ones(26, dtype=torch.bool)),
    ):
        rows = both["coil_id"] == meta2["coil_ids"].index(coil)
        got = both["next", "reward"][rows].squeeze(-1)
        assert torch.allclose(got, -raw[:, zones].abs().mean(-1)[: len(got)], atol=1e-6), coil


def test_zone_statistics_leave_out_the_zones_off_the_strip():
    """What the comparisons report per zone is over the samples whose strip covered it:
    means and STDs against a hand computation, NaN for a zone never covered; a zone group's
    change weighs each zone by its samples (a known answer); the bootstrap's interval of a
    state covered on half the episodes is that of those episodes."""
    g = torch.Generator().manual_seed(0)
    flat = torch.randn(6, 20, 3, generator=g).abs()
    cov = torch.ones(6, 20, 3, dtype=torch.bool)
    cov[:3, :, 1] = False  # zone 2 off the strip on the first three coils
    cov[:, :, 2] = False  # zone 3 never covered
    flat_off = torch.where(cov, flat, torch.full_like(flat, 50.0))  # garbage there
    rollout = TensorDict({("next", "flatness"): flat_off, ("next", "coverage"): cov}, [6, 20])
    rollout["next", "reward"] = torch.zeros(6, 20, 1)
    masked = next_flatness(rollout)
    stats = flatness_stats(rollout)
    assert stats["mean_abs"][0] == pytest.approx(float(flat[..., 0].mean()), rel=1e-6)
    assert stats["mean_abs"][1] == pytest.approx(float(flat[3:, :, 1].mean()), rel=1e-6)
    assert stats["std_abs"][1] == pytest.approx(float(flat[3:, :, 1].std()), rel=1e-5)
    assert np.isnan(stats["mean_abs"][2]) and torch.isnan(masked[..., 2]).all()
    assert stats["mean_abs_all"] == pytest.approx(float(flat[cov].mean()), rel=1e-6)
    # zone 1 has 120 samples, zone 2 60: (1 * 120 + 4 * 60) / (2 * 120 + 2 * 60) = 1
    change = group_change({"g": (0, 1, 2)}, [1.0, 4.0, float("nan")], [2.0, 2.0, 7.0], [120, 60, 0])
    assert change == {"g": 0.0}
    other = masked * 1.5
    ci = paired_bootstrap(masked, other, n_boot=200, seed=1)["mean_abs_change_pct"]
    alone = paired_bootstrap(masked[3:, :, 1:2], other[3:, :, 1:2], n_boot=200, seed=1)
    assert ci[1] == pytest.approx([-33.3333, -33.3333], abs=1e-3)
    assert alone["mean_abs_change_pct"][0] == pytest.approx(ci[1], abs=1e-3)
    assert error_stats(masked)["mean_abs"][:2] == pytest.approx(stats["mean_abs"][:2])


def test_the_factory_pi_decomposes_the_covered_zones_at_the_strip_s_width():
    """The setup model's decomposition of a measuring roll's zones recovers a profile's four
    components from the zones a strip covers, at their places on that strip, whatever the
    zones beyond its edges hold."""
    width = torch.tensor([1000.0, 1200.0, 1352.0])
    c = torch.tensor([[1.0, -2.0, 0.5, 3.0]] * 3)
    mm = torch.tensor([z.position_mm for z in ROLL.zones])
    y = torch.einsum("bk,bzk->bz", c, legendre_basis((mm / (width[:, None] / 2)).clamp(-1, 1)))
    y = torch.where(ROLL.coverage(width), y, torch.tensor(99.0))
    got = strip_error(ROLL, y, torch.zeros(26), width)
    assert torch.allclose(got, c, atol=1e-4)


def test_the_plant_env_fills_the_target_and_the_pi_rolls_the_measuring_roll():
    """On the plant a zone off the strip holds the target in the observation (as in a
    dataset), the env says which zones are covered and the strip's width, the reward is the
    covered zones' mean, and the factory PI keeps every setpoint inside its bounds."""
    from torchrl.envs import InitTracker, TransformedEnv

    from flatness.controllers.pi import PIController

    env = MillEnv(batch_size=4, stand=ROLL, seed=2, target=[0.5] * 26)
    pi = PIController(batch_size=4, stand=ROLL, seed=0, target=[0.5] * 26)
    roll = TransformedEnv(env, InitTracker()).rollout(40, pi, break_when_any_done=False)
    cov = roll["next", "coverage"]
    flat = roll["next", "flatness"]
    assert not cov.all() and (flat[~cov] == 0.5).all()
    want = -((flat - 0.5).abs() * cov).sum(-1) / cov.sum(-1)
    assert torch.allclose(roll["next", "reward"].squeeze(-1), want)
    assert torch.equal(roll[STRIP_WIDTH][:, 0, 0], env.plant.width_mm.float())
    low, high = ROLL.action_bounds()
    assert ((roll["action"] >= low) & (roll["action"] <= high)).all()


@pytest.mark.parametrize(
    "change, message",
    [
        ({"position": 0.5}, r"zone_01: give position \(normalised\) or position_mm"),
        ({"span_mm": None}, r"zone_01.span_mm is required"),
        ({"span_mm": 0.0}, r"zone_01.span_mm must be > 0"),
    ],
)
def test_a_measuring_roll_s_zone_is_described_by_its_place_and_span(change, message):
    d = copy.deepcopy(ROLL.to_dict())
    d["zones"]["zone_01"].update(change)
    d["zones"]["zone_01"] = {k: v for k, v in d["zones"]["zone_01"].items() if v is not None}
    with pytest.raises(ConfigError, match=message):
        Stand.from_dict(d)


def test_a_stand_says_where_its_zones_are_once():
    d = copy.deepcopy(ROLL.to_dict())
    del d["nominal_width_mm"]
    with pytest.raises(ConfigError, match=r"stand.nominal_width_mm is required"):
        Stand.from_dict(d)
    d = copy.deepcopy(ROLL.to_dict())
    d["zones"]["zone_02"] = {"position": 0.1, "unit": "I", "low": -30.0, "high": 30.0}
    with pytest.raises(ConfigError, match=r"zones.zone_02: give every zone in mm"):
        Stand.from_dict(d)
    d = copy.deepcopy(shipped("agc").to_dict())
    d["nominal_width_mm"] = 1200.0
    with pytest.raises(ConfigError, match=r"nominal_width_mm: only a stand whose zones"):
        Stand.from_dict(d)
    assert Stand.from_dict(ROLL.to_dict()) == ROLL


def test_a_log_without_the_width_or_with_no_zone_covered_is_refused(tmp_path, log):
    """The width says which zones a sample covers: a measuring roll's log without it is
    refused naming the column and the key; one whose strips cover no zone at all (a width
    in metres) is refused naming the width's keys; a zone that no strip of the log reaches
    (a roll wider than the mill's widest strip) is said by its key and stays masked."""
    with pytest.raises((ConfigError, DataError), match=r"width_mm"):
        _ingest(tmp_path, log.drop(columns=[STRIP_WIDTH]), "nowidth")
    in_m = log.copy()
    in_m[STRIP_WIDTH] = in_m[STRIP_WIDTH] / 1000.0
    with pytest.raises(ConfigError, match=r"no row's strip covers any zone.*data.units.width_mm"):
        _ingest(tmp_path, in_m, "metres")
    narrow = log.copy()
    narrow[STRIP_WIDTH] = narrow[STRIP_WIDTH].clip(upper=1300.0)
    td, _, report = _ingest(tmp_path, narrow, "narrow_only")
    never = [w for w in report.warnings if "beyond the strip of every row" in w]
    assert [w.split(".")[2] for w in never] == ["zone_01", "zone_26"]
    assert not td["coverage"][:, [0, 25]].any()


@pytest.mark.parametrize("layout", ["wide", "long"])
def test_the_measuring_roll_s_export_gives_the_twin_s_dataset(tmp_path, log, layout):
    """One log, one dataset: the twin's log read back as a historian export, one column
    per zone with NaN off the strip or one row per zone and sample without rows there, is
    the dataset of the twin's own log."""
    own, meta, _ = _ingest(tmp_path, log, "own", mdp="history")
    frame = log
    if layout == "long":
        zones = list(ROLL.flatness_names)
        rest = [c for c in log.columns if c not in zones]
        long = log.melt(id_vars=rest, value_vars=zones, var_name="zone", value_name="v")
        long["order"] = long["zone"].map({z: i for i, z in enumerate(zones)})
        long = long.dropna(subset=["v"])  # a zone off the strip: no row at all
        frame = long.sort_values(["coil_id", "step", "order"], kind="stable").drop(columns="order")
        frame = frame.reset_index(drop=True)
    read, meta_r, _ = _ingest(tmp_path, frame, f"read_{layout}", layout=layout, mdp="history")
    assert (own == read).all()
    assert meta["content_hash"] == meta_r["content_hash"]


def _roll_mpc(seed: int = 0, bounds: float | None = None):
    """A learned MPC of a random offset-free model of the measuring roll's stand (its frame:
    26 zones, 3 setpoints in force, the force), its cost over the covered zones."""
    from flatness.controllers.mpc import LearnedMPC, MPCParams
    from flatness.models.offset_free import OffsetFreeEnsemble, OffsetFreeParams

    params = OffsetFreeParams(lags=4, delay=1, ar_order=2, ensemble_size=2, num_elites=2)
    model = OffsetFreeEnsemble(params, False, 30, 26, 3, 1)
    g = torch.Generator().manual_seed(seed)
    model.B.copy_(0.05 * torch.randn(model.B.shape, generator=g))
    model.phi.copy_(0.1 * torch.randn(model.phi.shape, generator=g))
    low, high = ROLL.action_bounds()
    if bounds is not None:  # far bounds, no rate limit: the QP's box never binds
        low, high = low - bounds, high + bounds
    reach = [z.reach_mm for z in ROLL.zones]
    rate = torch.full((3,), 1e9) if bounds is not None else torch.tensor([2.0, 5.0, 0.01])
    mpc = LearnedMPC.from_model(
        model, MPCParams(horizon=5), low, high, rate, [0.2] * 26, 6, reach=reach
    )
    return mpc


def _roll_observation(n: int, width: torch.Tensor, seed: int = 1) -> torch.Tensor:
    """``n`` windows of 6 frames, the zones off a strip of ``width`` at the target 0.2."""
    g = torch.Generator().manual_seed(seed)
    low, high = ROLL.action_bounds()
    frames = torch.randn(n, 6, 30, generator=g)
    frames[..., 26:29] = low + (high - low) * torch.rand(n, 6, 3, generator=g)
    frames[..., 29] = 7252.0 + 50 * torch.randn(n, 6, generator=g)
    cov = ROLL.coverage(width)
    frames[..., :26] = torch.where(cov[:, None], frames[..., :26], torch.tensor(0.2))
    return frames.reshape(n, -1), cov


def test_the_mpc_weighs_the_covered_zones_only_against_a_brute_force_solve():
    """With its box far away the MPC's move is the minimiser of its quadratic cost over the
    zones the strip covers (normal equations solved directly, per row); what a zone off the
    strip holds changes nothing."""
    mpc = _roll_mpc(bounds=1e4)
    width = torch.tensor([1000.0, 1100.0, 1250.0, 1352.0])
    obs, cov = _roll_observation(4, width)
    action = mpc(obs, cov)
    error, previous, u_now = mpc.predicted_error(obs)
    span = mpc.high - mpc.low
    error = error + torch.einsum("ba,khaf->kbhf", (previous - u_now) / span, mpc.forced)
    e, G = error.double(), mpc.forced.double()
    for b in range(4):
        w = cov[b].double()
        scale = 1.0 / (e.shape[0] * mpc.horizon * w.sum())
        h = scale * torch.einsum("khaf,khcf,f->ac", G, G, w) + 1.0 * torch.eye(3).double()
        grad = scale * torch.einsum("khf,khaf,f->a", e[:, b], G, w)
        x = -torch.linalg.solve(h, grad)
        want = 2.0 * ((previous[b] + x.float() * span) - mpc.low) / span - 1.0
        assert torch.allclose(action[b], want, atol=2e-4), b
    poked = obs.reshape(4, 6, 30).clone()
    poked[..., :26] = torch.where(cov[:, None], poked[..., :26], torch.tensor(25.0))
    assert torch.equal(mpc(poked.reshape(4, -1), cov), action)


def test_the_exported_controller_reads_nan_as_off_the_strip():
    """The exported controller of a measuring roll's MPC, fed NaN at the zones a strip
    leaves (every frame), sets what the MPC sets on the filled observation with that
    coverage, within the bounds and the rate limit; NaN at a zone inside the strip, or in
    only some of a zone's frames, is no strip's coverage: invalid, the setpoints held."""
    from flatness.data.mdp import history_names, observation_names
    from flatness.export.graph import ExportablePolicy, strip_input

    mpc = _roll_mpc()
    names = list(history_names(observation_names("history", False, ROLL), 6))
    assert len(names) == 180
    low, high = ROLL.action_bounds()
    obs_low = torch.full((180,), -1e6)
    rate = torch.tensor([2.0, 5.0, 0.01])
    strip = strip_input(names, ROLL, [0.2] * 26, True)
    ctrl = ExportablePolicy(mpc, low, high, obs_low, -obs_low, (low + high) / 2, rate, strip=strip)
    width = torch.tensor([1000.0, 1200.0, 1352.0])
    obs, cov = _roll_observation(3, width)
    given = obs.reshape(3, 6, 30).clone()
    given[..., :26] = torch.where(cov[:, None], given[..., :26], torch.nan)
    previous = given[:, -1, 26:29]
    action, valid = ctrl(given.reshape(3, -1), previous)
    assert valid.all()
    want = low + 0.5 * (mpc(obs, cov) + 1) * (high - low)
    want = torch.minimum(torch.maximum(want, previous - rate), previous + rate)
    assert torch.allclose(action, want, atol=1e-5)
    inside = given.clone()
    inside[0, :, 13] = torch.nan  # a zone at the centre line: no strip leaves it
    inside[1, :2, 5] = torch.nan  # a covered zone missing in two frames
    action, valid = ctrl(inside.reshape(3, -1), previous)
    assert valid.tolist() == [False, False, True]
    assert torch.equal(action[:2], previous[:2])
    assert torch.isfinite(action).all()


def test_each_zone_s_model_is_fitted_on_the_coils_that_cover_it(tmp_path):
    """The offset-free model's response of a zone that some coils leave uncovered is the one
    fitted on those that cover it alone: the coils where it holds the target (no change,
    whatever the inputs did) do not enter its fit; its disturbance is fitted per sensor."""
    from flatness.models.offset_free import OffsetFreeParams, fit_offset_free

    log = simulate_log(num_coils=10, coil_length=80, seed=5, stand=ROLL)
    td, meta, _ = _ingest(tmp_path, log, "fit", mdp="history")
    params = OffsetFreeParams(
        lags=6, ar_order=2, skip_head=5, ensemble_size=1, num_elites=1, bootstrap=False
    )
    model, info = fit_offset_free(td, td, meta, params)
    assert info["disturbance"] == "diagonal"
    k = 2  # zone_03: covered on the wider coils only
    cov = td["coverage"][:, k]
    assert 0 < cov.float().mean() < 1
    alone, _ = fit_offset_free(td[cov], td[cov], meta, params)
    assert torch.allclose(model.B[0, ..., k], alone.B[0, ..., k], rtol=1e-3, atol=1e-6)
    assert not torch.allclose(model.B[0, ..., 12], alone.B[0, ..., 12], rtol=1e-3, atol=1e-6)


@pytest.mark.slow
def test_the_measuring_roll_runs_end_to_end_and_its_export_reads_nan_off_the_strip(tmp_path):
    """``stand=measuring_roll`` through ``flatness-train experiment=recommended`` as a user
    runs it: the plant's per-zone figures have no value where no coil's strip reached, the
    zone groups are those figures' sample-weighed change, and the exported ONNX controller,
    fed the log's own rows with NaN off the strip, answers valid setpoints inside its
    bounds."""
    import json

    import onnxruntime as ort
    from helpers import cli

    from flatness.data.dataset import load_dataset
    from flatness.envs.offset_free_env import context_windows
    from flatness.export import export

    args = ["experiment=recommended", "stand=measuring_roll", "data.num_coils=16"]
    args += ["data.coil_length=200", "eval.final_episodes=4", "eval.steady_horizon=80"]
    done = cli(
        *args, "hydra.run.dir=run", f"paths.cache_dir={tmp_path}/c", cwd=tmp_path, timeout=900
    )
    assert done.returncode == 0, done.stderr[-3000:]
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    steady = summary["final"]["plant"]["steady"]
    assert len(steady["mean_abs_change_pct"]) == 26 and set(steady["zone_groups"]) == {
        "centre",
        "quarters",
        "edges",
    }
    report = (tmp_path / "run" / "report" / "report.md").read_text()
    assert "nan" not in report.lower()  # a zone no strip reached: "–", never a number
    onnx = export(tmp_path / "run" / "policy.pt")
    side = json.loads(onnx.with_name(onnx.name + ".json").read_text())
    entry = next(p for p in (tmp_path / "c" / "dataset").iterdir() if (p / "meta.json").is_file())
    td, meta = load_dataset(entry)
    window = int(meta["mdp"]["history"])
    assert len(side["inputs"]["observation"]["signals"]) == window * len(meta["mdp"]["frame"])
    rows = torch.arange(window + 10, len(td), 97)
    frames = context_windows(td, rows, window)  # [n, window, frame], oldest first
    cov = td["coverage"][rows]
    frames[..., :26] = torch.where(cov[:, None], frames[..., :26], torch.nan)
    obs = frames.reshape(len(rows), -1).numpy()
    assert np.isnan(obs).any()
    low, high = (t.numpy() for t in ROLL.action_bounds())
    previous = np.tile((low + high) / 2, (len(obs), 1)).astype(np.float32)
    session = ort.InferenceSession(str(onnx))
    action, valid = session.run(None, {"observation": obs, "previous_action": previous})
    assert np.isfinite(action).all() and ((action >= low) & (action <= high)).all()
    assert valid.all()


@pytest.mark.parametrize("kind", ["pnn", "offset_free"])
def test_a_model_env_holds_its_start_s_coverage(kind):
    """The learned models' envs on a measuring roll's stand: each episode keeps the coverage
    and width of the start it drew; a zone off the strip holds the target in every emitted
    observation (whatever the model predicts there), the reward and the disagreement are the
    covered zones' means, and the factory PI reads the strip's width."""
    from torchrl.envs.utils import check_env_specs

    from flatness.envs import PNNEnv
    from flatness.envs.offset_free_env import OffsetFreeEnv
    from flatness.models.offset_free import OffsetFreeEnsemble, OffsetFreeParams
    from flatness.models.pnn import PNNEnsemble, PNNParams

    n, width = 5, torch.tensor([1000.0, 1100.0, 1200.0, 1300.0, 1352.0])
    covered = ROLL.coverage(width)
    low, high = ROLL.action_bounds()
    common = {"batch_size": n, "horizon": 6, "draw": "in_order", "target": [0.3] * 26}
    common.update(coverage=(covered, width), seed=0)
    if kind == "pnn":
        model = PNNEnsemble(27, 3, PNNParams(ensemble_size=3, num_elites=2, hidden_sizes=[16]))
        pool = torch.cat((torch.zeros(n, 26), torch.full((n, 1), 7252.0)), -1)
        env = PNNEnv(model, pool, (low, high), disturbances=1, **common)
    else:
        params = OffsetFreeParams(lags=3, ar_order=1, ensemble_size=2, num_elites=2)
        model = OffsetFreeEnsemble(params, False, 30, 26, 3, 1)
        model.B.normal_(0.0, 0.1)
        pool = torch.cat(
            (torch.zeros(n, 26), (low + high).expand(n, 3) / 2, torch.full((n, 1), 7252.0)), -1
        )
        env = OffsetFreeEnv(model, pool, (low, high), **common)
    check_env_specs(env)
    roll = env.rollout(6, break_when_any_done=False)
    assert (roll["flatness"][:, 0][~covered] == 0.3).all()  # the start's too
    flat, cov = roll["next", "flatness"], roll["next", "coverage"]
    assert torch.equal(cov, covered[:, None].expand_as(cov))
    assert (flat[~cov] == 0.3).all() and (flat[cov] != 0.3).any()
    want = -((flat - 0.3).abs() * cov).sum(-1) / cov.sum(-1)
    assert torch.allclose(roll["next", "reward"].squeeze(-1), want)
    assert torch.equal(roll[STRIP_WIDTH][:, 0, 0], width)
