"""flatness-export: TorchScript and ONNX policies with normalisation, bounds, plausibility
checks, the logged rate limit and the safe action inside, checked against the policy in torch
(ONNX with onnxruntime) and on 10^5 random and adversarial input pairs."""

from __future__ import annotations

import contextlib
import io
import json
import subprocess
import sys

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from flatness.cli.export import main as export_main
from flatness.data.limits import operating_limits
from flatness.data.mdp import build_transitions
from flatness.export import ExportedController, export, exportable
from flatness.models import make_actor, make_tanh_normal_actor
from flatness.plant.simulate import simulate_log
from flatness.stand import paper
from flatness.training.policy import load_policy, save_policy

PAPER = paper()

LOW = torch.tensor([s.low for s in PAPER.actuators])
HIGH = torch.tensor([s.high for s in PAPER.actuators])
SPAN = HIGH - LOW
STATS = {"mean": [1.0, -0.5, 0.3, -2.0], "std": [1.5, 1.0, 0.8, 2.5]}
NETWORKS = {"hidden_sizes": [32, 32], "activation": "relu"}
LIMIT = 60.0  # data.validation.flatness_limit


@pytest.fixture(scope="module")
def limits():
    log = simulate_log(num_coils=6, coil_length=200, seed=3)
    td, _ = build_transitions(log)
    meta = {
        "split_ranges": {"train": [0, len(td)]},
        "stand": PAPER.to_dict(),
        "mdp": {"observation": list(PAPER.flatness_names), "action_kind": "absolute"},
    }
    return operating_limits(td, meta, flatness_limit=LIMIT)


def write_policy(path, limits=None, gain=3.0, stand=PAPER):
    torch.manual_seed(0)
    actor = make_actor(STATS, 4, **NETWORKS)
    with torch.no_grad():
        for p in actor.parameters():
            p.mul_(gain)  # spread the outputs over the range
    info = {"algo": "sql", "dataset_hash": "abc123"}
    if limits is not None:
        info["limits"] = limits
    save_policy(
        path, actor, "deterministic", NETWORKS, STATS, LOW, HIGH, info, PAPER.flatness_names,
        action_names=PAPER.action_names, stand=stand.to_dict(),
    )  # fmt: skip
    return path


@pytest.fixture()
def policy_file(tmp_path, limits):
    return write_policy(tmp_path / "policy.pt", limits)


def observations(n: int = 256) -> torch.Tensor:
    g = torch.Generator().manual_seed(1)
    obs = torch.randn(n, 4, generator=g) * 5
    obs[:8] *= 1e6  # absurd but finite readings
    obs[8, 1] = float("nan")
    obs[9, 3] = float("inf")
    obs[10] = float("-inf")
    obs[11, 0] = 1000.0  # finite but beyond the plausibility limit
    return obs


def export_cli(policy_file, *args, process=False):
    """flatness-export on these arguments: its exit code, stdout and stderr. In this process
    (its ``main``, as the console script calls it), or with ``process`` as a command."""
    argv = [str(policy_file), *args]
    if process:
        return subprocess.run(
            [sys.executable, "-m", "flatness.cli.export", *argv],
            capture_output=True,
            text=True,
            timeout=300,
        )
    out, err, code = io.StringIO(), io.StringIO(), 0
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            export_main(argv)
        except SystemExit as exit_:
            code = exit_.code if isinstance(exit_.code, int) else 1
    return subprocess.CompletedProcess(argv, code, out.getvalue(), err.getvalue())


def test_the_logged_limits_are_the_logs_own_rates_and_presets(limits):
    log = simulate_log(num_coils=6, coil_length=200, seed=3)
    log = log[log.step < log.step.max()]  # the last sample of a coil starts no transition
    steps = log.sort_values(["coil_id", "step"]).groupby("coil_id")
    change = steps[list(PAPER.action_names)].diff().abs().dropna().to_numpy()
    np.testing.assert_allclose(limits["max_rate"], np.percentile(change, 99.9, axis=0), rtol=1e-5)
    first = steps[list(PAPER.action_names)].first().to_numpy()
    np.testing.assert_allclose(limits["preset"], np.median(first, axis=0), rtol=1e-6)
    assert limits["observation"]["low"] == [-LIMIT] * 4 and limits["rate_samples"] == 6 * 198


def test_the_exportable_module_is_the_policy_where_inputs_are_plausible(policy_file, limits):
    module = exportable(policy_file)
    obs = observations()
    previous = LOW + torch.rand(len(obs), 4) * SPAN
    action, valid = module(obs, previous)
    assert valid.tolist() == [i > 11 for i in range(len(obs))]
    ok = valid.nonzero().flatten()
    reference = load_policy(policy_file)(TensorDict({"observation": obs[ok]}, [len(ok)]))
    torch.testing.assert_close(action[ok], reference["action"])
    assert torch.equal(action[~valid], previous[~valid])  # failed sensors: hold
    assert ((action >= LOW) & (action <= HIGH)).all() and torch.isfinite(action).all()


def test_a_shapemeter_in_tension_stress_feeds_the_export_in_its_own_unit(tmp_path, limits):
    """A policy of a stand whose zones report tension stress (N/mm2, 210 GPa) reads I: its
    export takes what the shapemeter gives, -2.1 N/mm2 per I, and acts as the policy on the
    same flatness in I; the sidecar gives the zones' unit and plausible range in N/mm2."""
    values = PAPER.to_dict()
    for zone in values["zones"].values():
        zone.update(unit="N/mm2", modulus_GPa=210.0)
    stress = type(PAPER).from_dict(values)
    path = write_policy(tmp_path / "policy.pt", limits, stand=stress)
    module = exportable(path)
    flat = torch.randn(64, 4, generator=torch.Generator().manual_seed(2)) * 5
    previous = LOW + torch.rand(64, 4, generator=torch.Generator().manual_seed(3)) * SPAN
    action, valid = module(-2.1 * flat, previous)
    reference = load_policy(path)(TensorDict({"observation": flat}, [64]))
    assert valid.all()
    torch.testing.assert_close(action, reference["action"], rtol=1e-4, atol=1e-4)
    _, valid = module(flat.new_full((1, 4), -2.1 * 61.0), previous[:1])
    assert not valid.any()  # 61 I: beyond the plausible range, converted
    out = export(path, "onnx", tmp_path / "stress.onnx")
    side = json.loads(out.with_name(out.name + ".json").read_text())
    obs = side["inputs"]["observation"]
    assert obs["units"] == ["N/mm2"] * 4
    assert obs["plausible"]["flatness_1"] == pytest.approx([-2.1 * LIMIT, 2.1 * LIMIT])


def test_a_bad_previous_action_is_invalid_and_falls_back_to_the_preset(policy_file, limits):
    module = exportable(policy_file, max_rate=limits["max_rate"])
    preset = torch.tensor(limits["preset"])
    obs = torch.zeros(4, 4)
    previous = torch.stack([(LOW + HIGH) / 2] * 4)
    previous[0] = float("nan")  # every actuator unknown: the preset
    previous[1, 2] = HIGH[2] + 1.0  # one outside the bounds: preset there, hold the others
    previous[2, 3] = float("-inf")
    action, valid = module(obs, previous)
    assert valid.tolist() == [False, False, False, True]
    assert torch.equal(action[0], preset)
    assert torch.equal(action[1], torch.cat([previous[1, :2], preset[2:3], previous[1, 3:]]))
    assert torch.equal(action[2], torch.cat([previous[2, :3], preset[3:]]))
    assert ((action[3] - previous[3]).abs() <= torch.tensor(limits["max_rate"]) * 1.0001).all()


def adversarial_pairs(n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """``n`` (observation, previous_action) pairs: plausible rows, and rows with NaN, ±inf,
    1e30, ±3.4e38, values just beyond the limits, previous actions outside the bounds."""
    rng = np.random.default_rng(seed)
    low, high, span = LOW.numpy(), HIGH.numpy(), SPAN.numpy()
    obs = rng.normal(0.0, 8.0, (n, 4))
    special = np.array(
        [
            np.nan,
            np.inf,
            -np.inf,
            1e30,
            -1e30,
            3.4e38,
            -3.4e38,
            1000.0,
            LIMIT,
            -LIMIT,
            LIMIT * 1.0001,
            -LIMIT * 1.0001,
            1e-45,
            0.0,
        ]
    )
    mask = rng.random((n, 4)) < 0.08
    obs[mask] = rng.choice(special, mask.sum())
    prev = low + rng.random((n, 4)) * span
    kinds = rng.integers(0, 8, (n, 4))
    bad = rng.random((n, 4)) < 0.08
    outside = np.where(
        kinds % 2 == 0, low - span * rng.random((n, 4)), high + span * rng.random((n, 4))
    )
    prev_special = np.select(
        [kinds == 0, kinds == 1, kinds == 2, kinds == 3, kinds == 4, kinds == 5],
        [
            np.full((n, 4), np.nan),
            np.full((n, 4), np.inf),
            np.full((n, 4), -1e30),
            np.full((n, 4), 1e30),
            low - 1e-3 * span,
            high + 1e-3 * span,
        ],
        outside,
    )
    prev[bad] = prev_special[bad]
    edge = rng.random((n, 4)) < 0.03  # exactly at the bounds
    prev[edge] = np.where(
        rng.random(edge.sum()) < 0.5,
        np.broadcast_to(low, (n, 4))[edge],
        np.broadcast_to(high, (n, 4))[edge],
    )
    with np.errstate(over="ignore"):
        return obs.astype(np.float32), prev.astype(np.float32)


@pytest.mark.parametrize("fmt", ["torchscript", "onnx"])
def test_any_input_gives_a_finite_bounded_rate_limited_action_and_flags_the_implausible(
    policy_file, limits, fmt, tmp_path
):
    out = export(policy_file, fmt, tmp_path / f"exported.{fmt}")
    controller = ExportedController(out)
    obs, prev = adversarial_pairs(100_000)
    action, valid = controller(obs, prev)
    low, high, span = LOW.numpy(), HIGH.numpy(), SPAN.numpy()
    rate = np.array(limits["max_rate"], dtype=np.float32)
    with np.errstate(invalid="ignore"):
        obs_ok = (np.abs(obs) <= LIMIT).all(-1)  # False for NaN
        tol = np.float32(1e-5) * (HIGH - LOW).numpy()
        prev_in = (prev >= low - tol) & (prev <= high + tol)
    prev_ok = prev_in.all(-1)
    assert 0.3 < obs_ok.mean() < 0.9 and 0.3 < prev_ok.mean() < 0.9  # both kinds are there
    assert np.isfinite(action).all()
    assert ((action >= low) & (action <= high)).all()
    assert np.array_equal(valid, obs_ok & prev_ok)
    held = np.clip(prev, low, high)
    safe = np.where(prev_in, held, np.float32(limits["preset"]))
    assert np.array_equal(action[~valid], safe[~valid])
    step = np.abs(action - held)[prev_ok]
    assert (step <= rate * (1 + 1e-6) + 1e-6 * span).all(), step.max(0)
    assert (step.max(0) > 0.99 * rate).all()  # the limit is reached: it is what binds


@pytest.mark.parametrize("fmt", ["torchscript", "onnx"])
def test_export_files_match_torch_and_carry_their_sidecar(policy_file, fmt, tmp_path):
    out = tmp_path / f"exported.{fmt}"
    res = export_cli(  # as a command
        policy_file,
        *("--format", fmt, "--output", str(out), "--max-rate", "20", "2", "5", "0.01"),
        process=True,
    )
    assert res.returncode == 0, res.stderr[-2000:]
    side = json.loads((tmp_path / f"exported.{fmt}.json").read_text())
    assert side["inputs"]["observation"]["signals"] == list(PAPER.flatness_names)
    assert side["inputs"]["observation"]["dtype"] == "float32"
    assert side["inputs"]["observation"]["plausible"]["flatness_1"] == [-LIMIT, LIMIT]
    assert side["outputs"]["action"]["units"] == ["kN", "kN", "kN", "mm"]
    assert side["bounds"]["rolling_force_kN"] == pytest.approx([7056, 7448])
    assert side["max_rate"]["roll_tilt_mm"] == pytest.approx(0.01)
    assert side["max_rate_source"] == "--max-rate" and side["dataset_hash"] == "abc123"
    module = exportable(policy_file, [20, 2, 5, 0.01])
    obs = observations()
    previous = LOW + torch.rand(len(obs), 4) * SPAN
    want, want_valid = module(obs, previous)
    got, got_valid = ExportedController(out)(obs.numpy(), previous.numpy())
    assert np.array_equal(got_valid, want_valid.numpy())
    # compared in units of each actuator's range (the force is ~7,000 kN: float32 rounding
    # of the physical value alone is ~5e-4 kN)
    diff = np.abs((got - want.numpy()) / SPAN.numpy()).max()
    assert diff <= 1e-5, diff
    assert (np.abs(got - previous.numpy()) <= np.array([20, 2, 5, 0.01]) + 1e-4).all()


def test_the_default_rate_limit_is_the_logged_one_and_none_turns_it_off(
    policy_file, limits, tmp_path
):
    res = export_cli(policy_file, "--output", str(tmp_path / "a.onnx"))
    assert res.returncode == 0, res.stderr[-2000:]
    side = json.loads((tmp_path / "a.onnx.json").read_text())
    assert list(side["max_rate"].values()) == pytest.approx(limits["max_rate"])
    assert side["max_rate_source"].startswith("p99.9 of the logged setpoint change")
    assert side["preset"]["wr_bending_kN"] == pytest.approx(limits["preset"][1])
    res = export_cli(policy_file, "--output", str(tmp_path / "b.onnx"), "--max-rate", "none")
    assert res.returncode == 0, res.stderr[-2000:]
    side = json.loads((tmp_path / "b.onnx.json").read_text())
    assert side["max_rate"] is None
    free = ExportedController(tmp_path / "b.onnx")
    limited = ExportedController(tmp_path / "a.onnx")
    obs, prev = np.full((1, 4), 5.0), LOW.numpy()[None]
    big = np.abs(free(obs, prev)[0] - prev)
    small = np.abs(limited(obs, prev)[0] - prev)
    assert (big > small).any() and (small <= np.array(limits["max_rate"]) * 1.0001).all()


def test_inputs_of_the_wrong_dtype_or_shape_are_refused_by_name(policy_file, tmp_path):
    for fmt in ("onnx", "torchscript"):
        controller = ExportedController(export(policy_file, fmt, tmp_path / f"p.{fmt}"))
        obs = np.zeros((3, 4))  # float64: cast
        a64, v64 = controller(obs, np.tile(LOW.numpy().astype(np.float64), (3, 1)))
        a32, v32 = controller(obs.astype(np.float32), np.tile(LOW.numpy(), (3, 1)))
        assert np.array_equal(a64, a32) and v64.all()
        one, ok = controller([0.0, 1.0, -1.0, 0.0], LOW.tolist())  # one row
        assert one.shape == (4,) and bool(ok)
        shape = r"observation must have shape \[batch, 4\] or \[4\] "
        names = r"\(flatness_1, flatness_2, flatness_3, flatness_4\), got \[3, 5\]"
        with pytest.raises(ValueError, match=shape + names):
            controller(np.zeros((3, 5)), np.zeros((3, 4)))
        with pytest.raises(ValueError, match="previous_action must hold real numbers"):
            controller(np.zeros((1, 4)), np.array([["a", "b", "c", "d"]]))
        with pytest.raises(ValueError, match="observation has 2 rows, previous_action 1"):
            controller(np.zeros((2, 4)), np.zeros((1, 4)))
    scripted = torch.jit.load(str(tmp_path / "p.torchscript"))  # its own checks, no wrapper
    with pytest.raises(Exception, match=r"observation must have shape \[batch, 4\]"):
        scripted(torch.zeros(2, 3), torch.zeros(2, 4))
    a, v = scripted(torch.zeros(2, 4, dtype=torch.float64), LOW.double().expand(2, 4))
    assert a.dtype == torch.float32 and v.all()


def test_export_never_overwrites_the_policy_file(policy_file):
    before = policy_file.read_bytes()
    res = export_cli(policy_file, "--format", "torchscript")
    assert res.returncode == 0, res.stderr[-2000:]
    assert policy_file.read_bytes() == before
    assert (policy_file.parent / "policy.torchscript.pt").is_file()
    res = export_cli(policy_file, "--format", "torchscript", "--output", str(policy_file))
    assert res.returncode == 2 and "is the policy file itself" in res.stderr
    assert policy_file.read_bytes() == before
    missing = policy_file.parent / "no-such-dir" / "p.pt"
    res = export_cli(policy_file, "--format", "torchscript", "--output", str(missing))
    assert res.returncode == 2 and "no-such-dir does not exist" in res.stderr, res.stderr


def test_export_errors_name_what_to_change(policy_file, tmp_path):
    res = export_cli(tmp_path / "nowhere")
    assert res.returncode == 2 and "no policy file" in res.stderr
    res = export_cli(policy_file, "--max-rate", "1", "2")
    assert res.returncode == 2 and "--max-rate needs 4 finite values > 0" in res.stderr
    res = export_cli(policy_file, "--preset", "1", "2", "3", "4")
    assert res.returncode == 2 and "outside the bounds" in res.stderr
    old = write_policy(tmp_path / "old.pt")  # written before limits were stored
    res = export_cli(old)
    assert res.returncode == 2 and "no stored rate limit" in res.stderr
    assert "--max-rate none" in res.stderr
    res = export_cli(old, "--max-rate", "none")
    assert res.returncode == 2 and "no preset stored with the policy; give --preset" in res.stderr
    res = export_cli(old, "--max-rate", "none", "--preset", "7250", "85", "130", "0.08")
    assert res.returncode == 0, res.stderr[-2000:]
    torch.manual_seed(0)
    path = tmp_path / "cql.pt"
    save_policy(
        path,
        make_tanh_normal_actor(STATS, 4, **NETWORKS),
        "tanh_normal",
        NETWORKS,
        STATS,
        LOW,
        HIGH,
    )
    res = export_cli(path)
    assert res.returncode == 2 and "export takes deterministic actors" in res.stderr
