"""flatness-export: TorchScript and ONNX policies with normalisation, bounds and the safe
behaviour inside, checked against the policy in torch (ONNX with onnxruntime)."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from flatness import schema
from flatness.export import exportable
from flatness.models import make_actor, make_tanh_normal_actor
from flatness.policy import load_policy, save_policy

LOW = torch.tensor([s.low for s in schema.ACTUATORS])
HIGH = torch.tensor([s.high for s in schema.ACTUATORS])
SPAN = HIGH - LOW
STATS = {"mean": [1.0, -0.5, 0.3, -2.0], "std": [1.5, 1.0, 0.8, 2.5]}
NETWORKS = {"hidden_sizes": [32, 32], "activation": "relu"}


@pytest.fixture()
def policy_file(tmp_path):
    torch.manual_seed(0)
    actor = make_actor(STATS, 4, **NETWORKS)
    with torch.no_grad():
        for p in actor.parameters():
            p.mul_(3.0)  # spread the outputs over the range
    path = tmp_path / "policy.pt"
    save_policy(path, actor, "deterministic", NETWORKS, STATS, LOW, HIGH,
                {"algo": "sql", "dataset_hash": "abc123"})  # fmt: skip
    return path


def observations(n: int = 256) -> torch.Tensor:
    g = torch.Generator().manual_seed(1)
    obs = torch.randn(n, 4, generator=g) * 5
    obs[:8] *= 1e6  # absurd but finite readings
    obs[8, 1] = float("nan")
    obs[9, 3] = float("inf")
    obs[10] = float("-inf")
    return obs


def export_cli(policy_file, *args):
    return subprocess.run([sys.executable, "-m", "flatness.export", str(policy_file), *args],
                          capture_output=True, text=True, timeout=300)  # fmt: skip


def test_the_exportable_module_is_the_policy_where_observations_are_finite(policy_file):
    module = exportable(policy_file)
    obs = observations()
    previous = LOW + torch.rand(len(obs), 4) * SPAN
    action, valid = module(obs, previous)
    assert valid.tolist() == [i not in (8, 9, 10) for i in range(len(obs))]
    ok = valid.nonzero().flatten()
    reference = load_policy(policy_file)(TensorDict({"observation": obs[ok]}, [len(ok)]))
    torch.testing.assert_close(action[ok], reference["action"])
    assert torch.equal(action[~valid], previous[~valid])  # failed sensors: hold
    assert ((action >= LOW) & (action <= HIGH)).all() and torch.isfinite(action).all()


@pytest.mark.parametrize("fmt", ["torchscript", "onnx"])
def test_export_files_match_torch_and_carry_their_sidecar(policy_file, fmt, tmp_path):
    out = tmp_path / f"exported.{fmt}"
    res = export_cli(policy_file, "--format", fmt, "--output", str(out), "--max-rate",
                     "20", "2", "5", "0.01")  # fmt: skip
    assert res.returncode == 0, res.stderr[-2000:]
    side = json.loads((tmp_path / f"exported.{fmt}.json").read_text())
    assert side["inputs"]["observation"]["signals"] == list(schema.FLATNESS_NAMES)
    assert side["outputs"]["action"]["units"] == ["kN", "kN", "kN", "mm"]
    assert side["bounds"]["rolling_force_kN"] == pytest.approx([7056, 7448])
    assert side["max_rate"]["roll_tilt_mm"] == 0.01 and side["dataset_hash"] == "abc123"
    module = exportable(policy_file, [20, 2, 5, 0.01])
    obs = observations()
    previous = LOW + torch.rand(len(obs), 4) * SPAN
    want, want_valid = module(obs, previous)
    if fmt == "torchscript":
        loaded = torch.jit.load(str(out))
        got, got_valid = loaded(obs, previous)
        got, got_valid = got.numpy(), got_valid.numpy()
    else:
        import onnxruntime

        session = onnxruntime.InferenceSession(str(out), providers=["CPUExecutionProvider"])
        got, got_valid = session.run(
            None, {"observation": obs.numpy(), "previous_action": previous.numpy()}
        )
    assert np.array_equal(got_valid, want_valid.numpy())
    # compared in units of each actuator's range (the force is ~7,000 kN: float32 rounding
    # of the physical value alone is ~5e-4 kN)
    diff = np.abs((got - want.numpy()) / SPAN.numpy()).max()
    assert diff <= 1e-5, diff
    assert np.isfinite(got).all()
    assert (np.abs(got - previous.numpy()) <= np.array([20, 2, 5, 0.01]) + 1e-4).all()


def test_export_errors_name_what_to_change(policy_file, tmp_path):
    res = export_cli(tmp_path / "nowhere")
    assert res.returncode == 2 and "no policy file" in res.stderr
    res = export_cli(policy_file, "--max-rate", "1", "2")
    assert res.returncode == 2 and "--max-rate needs 4 finite values > 0" in res.stderr
    torch.manual_seed(0)
    path = tmp_path / "cql.pt"
    save_policy(path, make_tanh_normal_actor(STATS, 4, **NETWORKS), "tanh_normal", NETWORKS,
                STATS, LOW, HIGH)  # fmt: skip
    res = export_cli(path)
    assert res.returncode == 2 and "export takes deterministic actors" in res.stderr
