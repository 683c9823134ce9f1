"""The PNN ensemble, its quality report, PNNEnv, and the check against the true plant."""

from __future__ import annotations

import subprocess
import sys

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torchrl.envs.utils import check_env_specs

from flatness.cli.compose import build_and_load, compose_config
from flatness.cli.config import model_settings_of
from flatness.controllers.pi import PIController
from flatness.data.replay import split_view
from flatness.envs import MillEnv, PNNEnv, initial_states
from flatness.evaluation import closed_loop, flatness_stats
from flatness.models.dynamics import load_or_fit
from flatness.models.pnn import PNNEnsemble, PNNParams, fit_pnn
from flatness.models.quality import beats_baselines, windows
from flatness.schema import ConfigError
from flatness.stand import paper

PAPER = paper()


@pytest.fixture(scope="module")
def mill(tmp_path_factory):
    """The embedded default dataset (100 coils x 1000 steps) and its fitted PNN."""
    tmp = tmp_path_factory.mktemp("pnn")
    cfg = compose_config(cache_dir=tmp / "cache")
    path, td, meta = build_and_load(cfg)
    s = model_settings_of(cfg)
    model, metrics, entry, cached = load_or_fit(path, s.pnn, s.quality, cfg.paths.cache_dir)
    assert not cached
    return {
        "cfg": cfg,
        "path": path,
        "meta": meta,
        "td": td,
        "model": model,
        "metrics": metrics,
        "entry": entry,
    }


def bounds(meta):
    action = meta["normalisation"]["action"]
    return torch.tensor(action["low"]), torch.tensor(action["high"])


# ------------------------------------------------------------------------ model quality
def test_pnn_beats_both_baselines_one_step_and_is_calibrated(mill):
    report = mill["metrics"]["quality"]
    one = report["horizons"]["1"]
    for name, p, lin, per in zip(
        report["names"],
        one["pnn"]["rmse"],
        one["linear"]["rmse"],
        one["persistence"]["rmse"],
        strict=True,
    ):
        assert p < lin and p < per, (name, p, lin, per)
    assert beats_baselines(report, 1)
    for k, entry in report["horizons"].items():
        cover2 = entry["pnn"]["coverage_2sigma"]
        assert all(0.85 <= c <= 0.99 for c in cover2), (k, cover2)
    assert (mill["entry"] / "quality.json").is_file() and (mill["entry"] / "fit.json").is_file()


def test_fit_stops_early_and_keeps_elites(mill):
    fit = mill["metrics"]["fit"]
    params = mill["model"].params
    assert fit["epochs"] < params.max_epochs and fit["stopped_early"]
    assert len(fit["elites"]) == params.num_elites
    nll = torch.tensor(fit["val_nll_per_member"])
    assert set(fit["elites"]) == set(torch.argsort(nll)[: params.num_elites].tolist())


def test_the_fit_reaches_the_noise_floor_of_a_learnable_system():
    # a system whose one-step change is mostly predictable (a known map plus noise of known
    # size): the fit must keep improving past its first epoch and end near the NLL the noise
    # alone allows, far below N(0, 1). (On the embedded mill's paper MDP the change is ~93 %
    # unpredictable and the fit stops after its first epochs: benchmarks/studies/bench_pnn_fit.py.)
    g = torch.Generator().manual_seed(0)
    n, sigma = 6000, 0.1
    obs, act = torch.randn(n, 4, generator=g), torch.randn(n, 4, generator=g)
    w = torch.randn(8, 4, generator=g) / 8**0.5
    nxt = obs + torch.tanh(torch.cat((obs, act), 1) @ w) + sigma * torch.randn(n, 4, generator=g)
    train, val = (obs[:5000], act[:5000], nxt[:5000]), (obs[5000:], act[5000:], nxt[5000:])
    model, log = fit_pnn(train, val, PNNParams(max_epochs=60, seed=0))
    std = (nxt[:5000] - obs[:5000]).std(0)  # the standardisation of the change
    floor = float((0.5 * torch.log(2 * torch.pi * (sigma / std) ** 2) + 0.5).mean())
    best = min(log["val_nll_per_member"])
    assert log["epochs"] > 5
    assert best < floor + 0.15, (best, floor)
    assert best < 1.4189 - 1.0  # N(0, 1) in the same units: 0.5 log(2 pi) + 0.5


def test_cache_and_save_load_round_trip(mill, tmp_path):
    cfg = mill["cfg"]
    s = model_settings_of(cfg)
    model, metrics, entry, cached = load_or_fit(mill["path"], s.pnn, s.quality, cfg.paths.cache_dir)
    assert cached and entry == mill["entry"] and metrics == mill["metrics"]
    obs, act = torch.randn(16, 4), torch.randn(16, 4) * 10 + 7000
    for a, b in zip(model.predict(obs, act), mill["model"].predict(obs, act), strict=True):
        torch.testing.assert_close(a, b)
    mill["model"].save(tmp_path / "m.pt", {"x": 1})
    again, extra = PNNEnsemble.load(tmp_path / "m.pt")
    assert extra == {"x": 1}
    torch.testing.assert_close(again.predict(obs, act)[0], model.predict(obs, act)[0])


def test_windows_never_cross_a_coil():
    n = 30
    td = TensorDict(
        {
            "observation": torch.arange(n).float().unsqueeze(-1),
            "action": torch.zeros(n, 1),
            ("next", "observation"): torch.arange(1, n + 1).float().unsqueeze(-1),
            "coil_id": torch.tensor([0] * 10 + [1] * 10 + [2] * 10),
            "step": torch.tensor([*range(10), *range(10), *range(5), *range(6, 11)]),
        },
        [n],
    )
    obs, act, target = windows(td, 5)
    # coil 0 and 1: 6 windows each; coil 2 has a gap after step 4: 1 + 1 windows
    assert len(obs) == 14 and act.shape == (14, 5, 1)
    assert torch.equal(target[:, 0] - obs[:, 0], torch.full((14,), 5.0))


# ---------------------------------------------------------------------------- PNNEnv
def test_pnn_env_specs_seed_and_clipping(mill):
    low, high = bounds(mill["meta"])
    pool = initial_states(mill["td"], mill["meta"], "test", "coil_start")
    assert len(pool) == len(mill["meta"]["split"]["test"])  # one start per test coil
    any_step = initial_states(mill["td"], mill["meta"], "val", "any")
    assert len(any_step) == mill["meta"]["split_transitions"]["val"]
    env = PNNEnv(mill["model"], pool, (low, high), batch_size=16, horizon=50, seed=3)
    check_env_specs(env)
    mid = TensorDictModule(
        lambda o: ((low + high) / 2).expand(o.shape[0], 4),
        in_keys=["observation"],
        out_keys=["action"],
    )
    runs = []
    for _ in range(2):
        env.set_seed(3)
        runs.append(env.rollout(50, mid, break_when_any_done=False))
    assert (runs[0] == runs[1]).all()
    env.set_seed(4)
    assert not torch.equal(
        env.rollout(50, mid)["next", "observation"], runs[0]["next", "observation"]
    )
    assert runs[0]["next", "truncated"][:, -1].all() and not runs[0]["next", "terminated"].any()
    reward = runs[0]["next", "reward"]
    err = runs[0]["next", "observation"] - torch.tensor(PAPER.target)  # mdp.target
    torch.testing.assert_close(reward, -err.abs().mean(-1, keepdim=True))
    # a state far outside the data: the prediction is clipped and counted
    huge = torch.full((16, 4), 500.0)
    env = PNNEnv(mill["model"], huge, (low, high), batch_size=16, draw="in_order")
    out = env.rand_step(env.reset())
    lo, hi = mill["model"].obs_low, mill["model"].obs_high
    assert ((out["next", "observation"] >= lo) & (out["next", "observation"] <= hi)).all()
    assert (env.clip_count > 0).all()


def test_mean_mode_is_deterministic(mill):
    """From the same starts (drawn in order, whatever the seed), mean mode's step agrees
    across two seeds; ts1's, which samples an elite and its Gaussian, does not."""
    low, high = bounds(mill["meta"])
    pool = initial_states(mill["td"], mill["meta"])
    action = ((low + high) / 2).expand(4, 4)

    def step(mode, seed):
        env = PNNEnv(
            mill["model"], pool, (low, high), batch_size=4, mode=mode, seed=seed, draw="in_order"
        )
        td = env.reset()
        start = td["observation"].clone()
        td["action"] = action
        return start, env.step(td)["next", "observation"]

    (start_0, mean_0), (start_1, mean_1) = step("mean", 0), step("mean", 1)
    torch.testing.assert_close(start_0, start_1)  # the same starts: the comparison is fair
    torch.testing.assert_close(mean_0, mean_1)
    (_, ts1_0), (_, ts1_1) = step("ts1", 0), step("ts1", 1)
    assert not torch.allclose(ts1_0, ts1_1)  # sampling shows: the check can fail


def test_disagreement_grows_off_the_data(mill):
    meta, td = mill["meta"], mill["td"]
    low, high = bounds(meta)
    test = split_view(td, meta, "test")[::10]
    n = test.batch_size[0]
    mean = torch.tensor(meta["normalisation"]["action"]["mean"])
    far = torch.where(high - mean > mean - low, high, low).expand(n, 4)  # the farther bound
    env = PNNEnv(mill["model"], test["observation"], (low, high), batch_size=n, draw="in_order")
    out = {}
    for name, action in (("logged", test["action"]), ("far", far)):
        start = env.reset()
        assert torch.equal(start["observation"], test["observation"])
        start["action"] = action
        out[name] = env.step(start)["next", "model_disagreement"].mean()
    print(f"\ndisagreement {out['logged']:.3f} I at logged actions, {out['far']:.3f} at the bounds")
    assert out["far"] > 2 * out["logged"], out


def test_pnn_under_pi_matches_the_true_plant(mill):
    """The same PI through the same evaluation code on both envs, from the same states."""
    b, steps = 128, 50
    low, high = bounds(mill["meta"])
    plant = MillEnv(b, coil_length=1000, seed=11)
    true = closed_loop(plant, PIController(batch_size=b, seed=5), steps)
    start = true["observation"][:, 0]
    model_env = PNNEnv(
        mill["model"], start, (low, high), batch_size=b, horizon=steps, draw="in_order", seed=2
    )
    learned = closed_loop(model_env, PIController(batch_size=b, seed=5), steps)
    torch.testing.assert_close(learned["observation"][:, 0], start)
    t, m = flatness_stats(true)["mean_abs_all"], flatness_stats(learned)["mean_abs_all"]
    print(f"\nunder the PI, mean |flatness - target|: PNN {m:.3f} I, true plant {t:.3f} I")
    assert abs(m - t) / t < 0.15, (t, m)


# ------------------------------------------------------------------------- bad input
@pytest.mark.parametrize(
    "override, match",
    [
        ("model.pnn.num_elites=9", "model.pnn.num_elites must be <= ensemble_size=7"),
        ("model.pnn.hidden_sizes=[]", "model.pnn.hidden_sizes must be a non-empty list"),
        ("model.pnn.activation=swishy", "model.pnn.activation must be one of"),
        ("model.pnn.lr=0", "model.pnn.lr must be > 0"),
        ("model.quality.horizons=[0]", "model.quality.horizons must hold integers >= 1"),
    ],
)
def test_bad_model_config_names_the_key(tmp_path, override, match):
    with pytest.raises(ConfigError, match=match.replace("[", "\\[")):
        model_settings_of(compose_config(override, cache_dir=tmp_path / "cache"))


def test_markov_mdp_and_cli(tmp_path):
    """8-dim observations (flatness + actuator positions); the CLI end to end."""
    run = tmp_path / "run"
    out = subprocess.run(
        [
            sys.executable,
            "-m",
            "flatness.cli.model",
            "mdp=markov",
            "data.num_coils=8",
            "data.coil_length=120",
            "model.pnn.max_epochs=2",
            "model.pnn.ensemble_size=3",
            "model.pnn.num_elites=2",
            "model.quality.horizons=[1,5]",
            f"paths.cache_dir={tmp_path}/cache",
            f"hydra.run.dir={run}",
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert out.returncode == 0, out.stderr
    assert "PNN (fitted)" in out.stdout and "5-step open loop" in out.stdout
    assert "wr_bending_k" in out.stdout  # the actuator positions are reported too
    bad = subprocess.run(
        [
            sys.executable,
            "-m",
            "flatness.cli.model",
            "model.pnn.num_elites=0",
            f"paths.cache_dir={tmp_path}/cache",
            f"hydra.run.dir={run}",
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert bad.returncode == 2 and "model.pnn.num_elites" in bad.stderr
    assert "Traceback" not in bad.stderr


def test_params_reject_too_little_data():
    s = torch.randn(1, 4)
    with pytest.raises(ValueError, match="needs >= 2 train"):
        from flatness.models.pnn import fit_pnn

        fit_pnn((s, s, s), (s, s, s), PNNParams(max_epochs=1))
