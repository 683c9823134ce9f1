"""The learned MPC (``algo=mpc``): it never leaves the bounds or the rate limit whatever it is
fed; with a perfect model of a known linear plant it comes within 5 % of the oracle; its
policy file loads, exports and gives the same setpoints; its config errors name the key."""

import dataclasses

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule

from flatness.cli.compose import compose_config
from flatness.cli.config import run_settings
from flatness.controllers.mpc import (
    LearnedMPC,
    MPCParams,
    read_mpc,
    response_matrices,
    step_weights,
)
from flatness.controllers.oracle import OneStepMPC
from flatness.controllers.pi import PIParams
from flatness.envs import MillEnv
from flatness.evaluation import factory_pi
from flatness.evaluation.ranking import steady_scores
from flatness.export import ExportedController, export
from flatness.models.networks import physical_policy
from flatness.models.offset_free import OffsetFreeEnsemble, OffsetFreeParams
from flatness.plant.mill import MillParams, MillPlant
from flatness.schema import ConfigError
from flatness.stand import paper
from flatness.training.policy import load_policy, save_policy

PAPER = paper()

LOW, HIGH = PAPER.action_bounds()
# a linear stand: one width, no hardness, no force-bending coupling; the disturbances a
# random-walk observer models exactly: per-coil offsets, steps, slow drift, sensor noise
LINEAR = MillParams(
    hardness_sd=0.0,
    width_range_mm=[1200.0, 1200.0],
    bending_force_coeff_per_kN=0.0,
    vibration_sd=[0.0] * 4,
    broadband_sd=[0.0] * 4,
)


def perfect_model(mill: MillParams) -> OffsetFreeEnsemble:
    """The offset-free model of a linear stand from its own parameters: the roll-bite gains
    ``S E`` two samples late (the measurement delay), the actuator lag, no AR term (the
    disturbance is a random walk plus noise)."""
    delay = mill.measurement_delay_steps
    params = OffsetFreeParams(lags=delay + 2, delay=delay, ar_order=0, ensemble_size=1,
                              num_elites=1)  # fmt: skip
    model = OffsetFreeEnsemble(params, actual=True, frame=12, zones=4, actuators=4)
    plant = MillPlant(mill, batch_size=1, seed=0)
    plant.reset()
    gains = plant.sensor_matrix @ plant.efficiency()[0]  # [sensors, actuators]
    model.B[0, 0] = gains.T.float()
    model.gain.copy_(plant._lag.float())
    model.rate.copy_(plant._max_rate.float())
    return model.eval()


def mpc_policy(model, window, rate=None, params=None, limits=None):
    rate = (HIGH - LOW) * 0.05 if rate is None else rate
    net = LearnedMPC.from_model(model, params or MPCParams(), LOW, HIGH, rate, [0.0] * 4, window,
                                limits)  # fmt: skip
    return net, physical_policy(TensorDictModule(net, ["observation"], ["action"]), LOW, HIGH)


def test_step_response_of_a_held_move():
    """G(h): a held unit step reaches y after the delay and settles at the steady gain."""
    model = perfect_model(LINEAR)
    c = step_weights(model.gain, True, 40)
    assert torch.allclose(c.sum(0), torch.ones(4, dtype=torch.float64), atol=1e-3)
    _, forced = response_matrices(model.B.double(), model.params.delay, c, 40)
    assert forced[0, :2].abs().max() == 0  # the measurement delay: nothing for 2 samples
    assert torch.allclose(forced[0, -1], model.B[0].sum(0).double(), rtol=2e-3)


def random_model(lags=6, delay=1, members=2, seed=0) -> OffsetFreeEnsemble:
    """An ensemble of random impulse responses (no AR term), inputs the actual positions."""
    params = OffsetFreeParams(lags=lags, delay=delay, ar_order=0, ensemble_size=members,
                              num_elites=members)  # fmt: skip
    model = OffsetFreeEnsemble(params, actual=True, frame=12, zones=4, actuators=4)
    g = torch.Generator().manual_seed(seed)
    span = (HIGH - LOW).view(1, 1, 4, 1)
    model.B.copy_(torch.randn(model.B.shape, generator=g) * 20 / span)  # ~20 I over the range
    model.gain.fill_(0.5)
    return model.eval()


def held_states(n: int, window: int, seed: int = 1) -> torch.Tensor:
    """Observations whose inputs moved in the past and now sit at the setpoints in force
    (nothing pending), mid-range."""
    g = torch.Generator().manual_seed(seed)
    frames = torch.empty(n, window, 12)
    size = torch.logspace(-2, 1, n).view(n, 1, 1)  # from flat to 10 I: moves in and on the box
    frames[..., :4] = size * torch.randn(n, window, 4, generator=g)
    walk = 0.01 * torch.randn(n, window, 4, generator=g).cumsum(1)
    frames[..., 8:] = LOW + (HIGH - LOW) * (0.5 + walk)
    frames[..., 4:8] = frames[..., 8:]
    return frames.reshape(n, -1)


def test_the_free_response_is_the_past_moves_carried_forward():
    """With the setpoints held, the prediction at every horizon step h is y(t) plus what the
    input changes already made reach y by t + h through the impulse response, summed by
    hand; the last step of the horizon as well as the first."""
    model, window, horizon = random_model(), 8, 7
    net, _ = mpc_policy(model, window, params=MPCParams(horizon=horizon, members="ensemble"))
    obs = held_states(16, window)
    error, _, _ = net.predicted_error(obs)
    frames = obs.reshape(16, window, 12)
    u, y = frames[..., 8:].double(), frames[:, -1, :4].double()
    du = u[:, 1:] - u[:, :-1]  # du[:, -1 - q] = Δu(t - q)
    lags, delay = model.params.lags, model.params.delay
    B = model.B.double()
    want = torch.zeros(2, 16, horizon, 4, dtype=torch.float64)
    for k in range(2):
        for h in range(1, horizon + 1):
            total = y.clone()
            for tau in range(1, h + 1):  # Δy(t + tau) = Σ_l B_l Δu(t + tau - delay - l)
                for ell in range(lags - delay):
                    q = ell + delay - tau  # the change Δu(t - q): one already made
                    if q >= 0:
                        total += du[:, -1 - q] @ B[k, ell]
            want[k, :, h - 1] = total
    torch.testing.assert_close(error.double(), want, rtol=1e-4, atol=1e-3)


def test_the_move_is_the_minimum_of_its_own_quadratic():
    """The MPC's move against a brute-force solve of the cost it states: the mean squared
    predicted error over members, horizon and sensors (its scale), plus move_penalty times
    the squared move, within the rate box; some moves sit on the box, some inside it."""
    from scipy.optimize import minimize

    model, window, horizon = random_model(seed=2), 8, 10
    params = MPCParams(horizon=horizon, members="ensemble", move_penalty=0.0, sweeps=200)
    rate = (HIGH - LOW) * 0.01
    fit = mpc_policy(model, window, rate, params)[0].hessian.diag().mean()
    # a move penalty as large as the fit's curvature: it shapes the move as much as the fit
    params = dataclasses.replace(params, move_penalty=float(fit))
    net, _ = mpc_policy(model, window, rate, params)
    obs = held_states(24, window, seed=3)
    with torch.no_grad():
        scaled = net(obs).double()
        error = net.predicted_error(obs)[0].double()
    span = (HIGH - LOW).double()
    setpoint = LOW.double() + 0.5 * (scaled + 1) * span
    previous = obs.reshape(24, window, 12)[:, -1, 4:8].double()
    x_mpc = ((setpoint - previous) / span).numpy()
    forced = net.forced.double()
    box = float(rate[0] / span[0])
    on_box = 0
    for b in range(24):
        e = error[:, b]

        def cost(x, e=e):
            x = torch.as_tensor(x, dtype=torch.float64)
            r = e + torch.einsum("a,khaf->khf", x, forced)
            return float(0.5 * r.pow(2).mean() + 0.5 * params.move_penalty * x.pow(2).sum())

        rb = (rate.double() / span).numpy()
        tight = {"ftol": 1e-15, "gtol": 1e-12}
        bounds = list(zip(-rb, rb, strict=True))
        starts = (np.zeros(4), rb / 2, -rb / 2)
        solves = [
            minimize(cost, x0, method="L-BFGS-B", bounds=bounds, options=tight) for x0 in starts
        ]
        best = min(solves, key=lambda r: r.fun)
        assert cost(x_mpc[b]) <= best.fun * (1 + 1e-5) + 1e-9, b  # float32 setpoints
        np.testing.assert_allclose(x_mpc[b], best.x, atol=1e-3 * box)
        on_box += int((np.abs(best.x) > rb * 0.999).any())
    assert 0 < on_box < 24  # both kinds of state were tried


def test_the_ensemble_design_pays_for_what_its_members_disagree_on():
    """members=ensemble designs against the elites' spread, not their mean alone: its
    Hessian is the mean model's plus the members' covariance of the forced response (PSD,
    non-zero where they disagree), so it moves less along what they disagree on; members
    that agree give the mean model's design exactly."""
    model, window = random_model(members=4, seed=5), 8
    params = MPCParams(horizon=10, members="ensemble")
    ens = mpc_policy(model, window, params=params)[0]
    mean = mpc_policy(model, window, params=dataclasses.replace(params, members="mean"))[0]
    f = ens.forced.double()
    d = f - f.mean(0, keepdim=True)
    k, h = f.shape[:2]
    cov = torch.einsum("khaf,khbf->ab", d, d) / (k * h * 4)
    extra = ens.hessian.double() - mean.hessian.double()
    torch.testing.assert_close(extra, cov, rtol=1e-4, atol=1e-6 * float(cov.abs().max()))
    eig = torch.linalg.eigvalsh(cov)
    assert eig.min() > -1e-9 * eig.max() and eig.max() > 0
    # ... and so it moves less: from states with nothing pending (every member predicts the
    # same error), the first-order gain -g·x = gᵀH⁻¹g of its move is smaller
    n = 16
    g_ = torch.Generator().manual_seed(7)
    frames = torch.empty(n, window, 12)
    frames[..., :4] = 0.3 * torch.randn(n, window, 4, generator=g_)
    frames[..., 4:8] = frames[..., 8:] = LOW + 0.5 * (HIGH - LOW)
    obs = frames.reshape(n, -1)
    gains = []
    for net in (ens, mean):
        net.max_rate.copy_(HIGH - LOW)  # no rate box: the unconstrained move
        with torch.no_grad():
            err = net.predicted_error(obs)[0].double()
            grad = torch.einsum("kbhf,khaf->ba", err, net.forced.double()) / (
                err.shape[0] * err.shape[2] * 4
            )
            x = (net(obs).double() + 1) / 2 - 0.5  # the move, per unit of the range
        gains.append(-(grad * x).sum(1))
    assert (gains[0] <= gains[1] * (1 + 1e-4)).all() and (gains[0] < 0.99 * gains[1]).sum() > n // 2
    same = random_model(members=1, seed=5)
    agree = random_model(members=4, seed=5)
    agree.B.copy_(same.B.expand_as(agree.B))
    h_agree = mpc_policy(agree, window, params=params)[0].hessian
    h_one = mpc_policy(same, window, params=dataclasses.replace(params, members="mean"))[0].hessian
    torch.testing.assert_close(h_agree, h_one)


def test_never_leaves_bounds_or_rate_limit_on_adversarial_states():
    model = perfect_model(LINEAR)
    rate = (HIGH - LOW) * 0.02
    narrow = (LOW + 0.2 * (HIGH - LOW), HIGH - 0.2 * (HIGH - LOW))
    net, policy = mpc_policy(model, 4, rate, limits=narrow)
    g = torch.Generator().manual_seed(0)
    n = 512
    frames = torch.empty(n, 4, 12)
    frames[..., :4] = 60 * (2 * torch.rand(n, 4, 4, generator=g) - 1)  # |flatness| up to 60 I
    span = HIGH - LOW
    # setpoints in force and positions anywhere in and beyond the bounds, jumping around
    frames[..., 4:8] = LOW + span * (1.4 * torch.rand(n, 4, 4, generator=g) - 0.2)
    frames[..., 8:] = LOW + span * (1.4 * torch.rand(n, 4, 4, generator=g) - 0.2)
    frames[: n // 4, -1, 4:8] = torch.where(torch.rand(n // 4, 4, generator=g) < 0.5, LOW, HIGH)
    obs = frames.reshape(n, -1)
    out = policy(TensorDict({"observation": obs}, [n]))["action"]
    assert torch.isfinite(out).all()
    assert ((out >= LOW) & (out <= HIGH)).all()
    previous = frames[:, -1, 4:8]
    inside = ((previous >= narrow[0]) & (previous <= narrow[1])).all(-1)
    step = (out - previous).abs()
    assert (step[inside] <= rate * (1 + 1e-4) + 1e-6).all()
    # inside the narrower limits where it starts inside them
    tol = 1e-4 * span
    assert ((out[inside] >= narrow[0] - tol) & (out[inside] <= narrow[1] + tol)).all()
    # outside them it moves back towards them, at most at the rate limit
    above = (previous > narrow[1]) & (previous <= HIGH)
    ceiling = torch.maximum(previous - rate, narrow[1])
    assert (out[above] <= ceiling[above] + tol.expand_as(out)[above]).all()
    assert (out[above] >= (previous - rate - tol)[above]).all()
    # a failed sensor: no action, never a NaN
    bad = obs.clone()
    bad[3, 5] = float("nan")
    with pytest.raises(ValueError, match="not finite"):
        policy(TensorDict({"observation": bad}, [n]))


def test_reaches_the_oracle_with_a_perfect_model_of_a_linear_plant():
    """Steady rolling (samples 50-300, 64 coils, the same coils for both): the MPC on
    measured flatness with a perfect model against the oracle that reads the plant's
    disturbance states. The stand's disturbances are the ones a measured-output controller
    can know as well as the oracle: per-coil offsets, the thermal crown, the head end. With
    the drift, the steps and the sensor noise of ``LINEAR`` the MPC is 9 % behind the oracle
    (0.258 against 0.236 I): the oracle sees their innovations at the roll bite, the
    shapemeter 2 samples later, and white noise is not in a random-walk observer's model."""
    mill = dataclasses.replace(
        LINEAR, step_rate_per_s=0.0, incoming_drift_sd=[0.0] * 4, sensor_noise_sd=0.0
    )
    model = perfect_model(mill)
    window = 8
    _, policy = mpc_policy(model, window, rate=torch.full((4,), float("inf")))
    pi = PIParams()

    def make_env(seed):
        return MillEnv(64, mill, coil_length=300, mdp="history", seed=seed, history=window)

    zoo = {
        "mpc": lambda env: policy,
        "oracle": lambda env: OneStepMPC(env, target=[0.0] * 4),
        "pi": lambda env: factory_pi(env, 1, pi, 0.2, PAPER),
    }
    scores = steady_scores(
        make_env, zoo, 50, 250, 0, warmup=lambda env: factory_pi(env, 1, pi, 0.2, PAPER)
    )
    mpc, oracle, factory = (scores[k]["mean_abs"] for k in ("mpc", "oracle", "pi"))
    print(f"mean |flatness|: mpc {mpc:.4f}, oracle {oracle:.4f}, factory PI {factory:.4f}")
    assert mpc <= 1.05 * oracle
    assert mpc < 0.7 * factory


def test_policy_file_export_and_config(tmp_path):
    model = perfect_model(LINEAR)
    net, policy = mpc_policy(model, 6)
    path = tmp_path / "policy.pt"
    names = [f"s{i}" for i in range(6 * 12)]
    actor = TensorDictModule(net, ["observation"], ["action"])
    limits = {
        "preset": ((LOW + HIGH) / 2).tolist(),
        "max_rate": ((HIGH - LOW) * 0.05).tolist(),
        "observation": {"low": [-1e6] * 72, "high": [1e6] * 72},
    }
    save_policy(path, actor, "mpc", net.config, {}, LOW, HIGH, {"limits": limits}, names)
    loaded = load_policy(path)
    g = torch.Generator().manual_seed(1)
    frames = torch.zeros(16, 6, 12)
    frames[..., :4] = torch.randn(16, 6, 4, generator=g)
    mid, span = ((LOW + HIGH) / 2).repeat(2), (HIGH - LOW).repeat(2)
    frames[..., 4:] = mid + 0.05 * span * torch.randn(16, 6, 8, generator=g)
    obs = frames.reshape(16, -1)
    a = policy(TensorDict({"observation": obs}, [16]))["action"]
    b = loaded(TensorDict({"observation": obs}, [16]))["action"]
    assert torch.allclose(a, b)
    for fmt, suffix in (("torchscript", ".pt"), ("onnx", ".onnx")):
        out = export(path, fmt, tmp_path / f"mpc{suffix}", max_rate="none")
        got, valid = ExportedController(out)(obs.numpy(), frames[:, -1, 4:8].numpy())
        assert valid.all(), fmt
        assert torch.allclose(torch.as_tensor(got), a, rtol=1e-4, atol=1e-4), fmt


def test_config_errors_name_the_key(tmp_path):
    with pytest.raises(ConfigError, match="algo.mpc.horizon"):
        read_mpc({"name": "mpc", "mpc": {"horizon": 0}})
    with pytest.raises(ConfigError, match="algo.mpc.bounds"):
        read_mpc({"name": "mpc", "mpc": {"bounds": "wide"}})
    with pytest.raises(ConfigError, match="unknown"):
        read_mpc({"name": "mpc", "mpc": {}, "loss": {}})
    cfg = compose_config("algo=mpc", cache_dir=tmp_path)
    with pytest.raises(ConfigError, match="mdp=history"):
        run_settings(cfg)
    cfg = compose_config("algo=mpc", "mdp=history", "model=offset_free", cache_dir=tmp_path)
    with pytest.raises(ConfigError, match="mdp.history=28"):
        run_settings(cfg)
    cfg = compose_config("experiment=recommended", cache_dir=tmp_path)
    settings = run_settings(cfg)
    assert settings.algo.name == "mpc" and settings.dataset.history == 28
    assert dataclasses.asdict(settings.algo.params) == dataclasses.asdict(MPCParams())


# --------------------------------------------------------------------------- model-based RL
@pytest.fixture(scope="module")
def smoke_model(tmp_path_factory):
    """The smoke mill (20 coils of 200 samples), mdp=history, and its offset-free model."""
    from flatness.cli.compose import build_and_load, evaluation_model_of

    cache = tmp_path_factory.mktemp("cache")
    cfg = compose_config("experiment=smoke", "mdp=history", "model=offset_free", cache_dir=cache)
    _, td, meta = dataset = build_and_load(cfg)
    model, _, _ = evaluation_model_of(cfg, dataset, verbose=False)
    return td, meta, model


class FixedActor(torch.nn.Module):
    """A stand-in actor: one scaled action for every state."""

    def __init__(self, value: float) -> None:
        super().__init__()
        self.value = value

    def forward(self, observation):
        return torch.full((len(observation), 4), self.value)


def _rollouts(smoke_model, value: float, penalty: float, seed: int = 0):
    from flatness.data.replay import make_replay_buffer
    from flatness.objectives.model_based import ModelBasedParams, model_rollouts

    td, meta, model = smoke_model
    params = ModelBasedParams(rollout_length=4, rollout_starts=256, penalty=penalty, noise=0.0)
    generator = torch.Generator().manual_seed(seed)
    real = make_replay_buffer((td, meta), "train", 64, scale_actions=True, generator=generator)
    actor = TensorDictModule(FixedActor(value), ["observation"], ["action"])
    return model_rollouts(params, model, td, meta, real, 64, lambda: actor, generator)


def test_model_rollouts_start_from_train_coils_with_their_logged_history(smoke_model):
    from flatness.data.mdp import history_index, piece_offsets
    from flatness.data.replay import split_view

    td, meta, _ = smoke_model
    rollouts = _rollouts(smoke_model, 0.0, 1.0)
    batch = rollouts.sample()
    assert batch.batch_size == torch.Size([64]) and rollouts.refreshes == 1
    train, test = split_view(td, meta, "train"), split_view(td, meta, "test")
    rows = rollouts.last_rows
    assert (rows >= 0).all() and (rows < len(train)).all()
    train_coils = set(train["coil_id"][rows].reshape(-1).tolist())
    assert not train_coils & set(test["coil_id"].reshape(-1).tolist())
    assert not train_coils & set(split_view(td, meta, "val")["coil_id"].reshape(-1).tolist())
    # the first model transitions observe the logged stack of frames at their start
    history = int(meta["mdp"]["history"])
    index = history_index(piece_offsets(train["coil_id"], train["step"]), history, rows)
    logged = train["observation"][index].reshape(len(rows), -1)
    stored = rollouts.buffer[: len(rows)]["observation"]
    assert torch.allclose(stored, logged)
    # the next observation shifts the frames by one
    frame = logged.shape[-1] // history
    nxt = rollouts.buffer[: len(rows)]["next", "observation"]
    assert torch.allclose(nxt[:, :-frame], logged[:, frame:])
    # a mixed batch: half logged, half model, the losses' keys; only the log's rows are
    # marked logged (model-based SQL clones those alone)
    assert set(batch.keys(True, True)) >= {"observation", "action", ("next", "reward")}
    flags = batch["logged"].reshape(-1)
    assert flags[: rollouts.n_real].all() and not flags[rollouts.n_real :].any()
    assert 0 < rollouts.n_real < len(flags)
    assert (batch["action"].abs() <= 1).all()


def test_uncertainty_penalty_lowers_the_reward_where_the_ensemble_disagrees(smoke_model):
    held = _rollouts(smoke_model, 0.0, 0.0)  # zero increments: hold the setpoints, as logged
    far = _rollouts(smoke_model, 1.0, 0.0)  # the largest increment on every actuator, always
    for r in (held, far):
        r.refresh()
    # moving every actuator as far as the log ever does, at every step, the members part more
    assert far.stats["model_disagreement"] > 1.2 * held.stats["model_disagreement"]
    penalised = _rollouts(smoke_model, 1.0, 5.0)
    penalised.refresh()
    lowered = far.buffer[:]["next", "reward"] - penalised.buffer[:]["next", "reward"]
    # the same starts and noise: the reward is lowered by exactly penalty x disagreement >= 0
    assert (lowered >= 0).all() and (lowered > 0).float().mean() > 0.9
    assert lowered.mean() == pytest.approx(5.0 * far.stats["model_disagreement"], rel=1e-4)


def test_a_model_based_run_and_its_config(tmp_path):
    from helpers import train

    cfg = compose_config(
        "experiment=smoke", "mdp=history", "model=offset_free", "algo=mopo_sql",
        "algo.model_based.refresh_every=100", "train.steps=300", cache_dir=tmp_path / "cache",
    )  # fmt: skip
    summary = train(cfg, tmp_path / "run", progress=False)
    assert summary["algo"] == "mopo_sql" and summary["steps"] == 300
    assert np.isfinite(summary["final"]["plant"]["steady"]["policy_mean_abs"]).all()
    with pytest.raises(ConfigError, match="algo.model_based.real_ratio"):
        run_settings(
            compose_config("algo=mopo_td3bc", "algo.model_based.real_ratio=1", cache_dir=tmp_path)
        )
    assert (
        run_settings(compose_config("algo=mopo_td3bc", cache_dir=tmp_path)).algo.model_based.penalty
        == 1
    )


def test_an_mpc_run(tmp_path):
    """The recommended configuration end to end on the smoke mill: no updates, its policy file
    of kind mpc, the comparison on the plant within the logged setpoint range."""
    from helpers import train

    from flatness.training import summary_lines
    from flatness.training.policy import policy_info

    smoke = ["data.num_coils=20", "data.coil_length=200", "eval.steady_horizon=140"]
    smoke += ["eval.episodes=16", "eval.final_episodes=32", "model.quality.horizons=[1,10]"]
    smoke += ["eval.fqe_steps=200"]  # as experiment=smoke
    cfg = compose_config("experiment=recommended", *smoke, cache_dir=tmp_path / "cache")
    summary = train(cfg, tmp_path / "run", progress=False)
    assert summary["algo"] == "mpc" and summary["steps"] == 0
    assert (tmp_path / "run" / "metrics.csv").is_file()  # the curve's one point, for the report
    # the screen says how it was made: designed, in how long; no updates, no learning curve
    assert set(summary["seconds"]) == {"total", "design"}
    head, curve = summary_lines(summary)[:2]
    assert "designed from the log in" in head and "updates" not in head, head
    assert "learning curve" not in curve and "at update" not in curve, curve
    info = policy_info(tmp_path / "run" / "policy.pt")
    assert info["kind"] == "mpc" and info["info"]["mpc"]["bounds"] == "logged"
    steady = summary["final"]["plant"]["steady"]
    assert (np.asarray(steady["mean_abs_change_pct"]) < 0).all()
    # nothing to resume: resume=true designs it again, with the same result
    again = train(
        compose_config(
            "experiment=recommended", "resume=true", *smoke, cache_dir=tmp_path / "cache"
        ),
        tmp_path / "run",
        progress=False,
    )
    assert again["final"]["plant"]["steady"]["policy_mean_abs"] == steady["policy_mean_abs"]
