"""The offset-free evaluation model, its env, the out-of-data warning, FQE and the ranking
tools: the model identifies a known linear plant from closed-loop data, its env warm-starts
from logged windows, the warning fires where the data ends, FQE matches the log."""

import numpy as np
import pytest
import torch
from torch.distributions import MultivariateNormal
from torchrl.envs.utils import check_env_specs

from flatness.cli.compose import build, build_and_load, compose_config, evaluation_model_of
from flatness.controllers.integral import (
    HELD,
    IntegralController,
    identified_law,
    pi_loop_law,
)
from flatness.controllers.pi import PIParams
from flatness.data.replay import split_view
from flatness.envs.offset_free_env import OffsetFreeEnv, context_windows
from flatness.envs.pnn_env import steady_windows
from flatness.evaluation import EvalParams, Evaluator
from flatness.evaluation.ood import (
    MARGIN,
    RATIO,
    ood_flagged,
    ood_limit,
    ood_reference,
    ood_share,
    ood_verdict,
)
from flatness.evaluation.ranking import (
    default_zoo,
    load_user_zoo,
    pick_versus_best,
    spearman,
    steady_scores,
)
from flatness.models.dynamics import evaluation_model, model_lines, read_model_config
from flatness.models.offset_free import COILS, OffsetFreeParams, fit_offset_free
from flatness.objectives.fqe import FQEParams, discounted_returns, fit_fqe
from flatness.plant.mill import MillParams
from flatness.plant.twin import legendre_basis
from flatness.schema import ConfigError
from flatness.stand import paper

PAPER = paper()

LINEAR = [
    "data.mill.hardness_sd=0.0",
    "data.mill.width_range_mm=[1200.0,1200.0]",
    "data.mill.bending_force_coeff_per_kN=0.0",
]


@pytest.fixture(scope="module")
def small(tmp_path_factory):
    """The embedded mill, 40 coils of 400 samples, mdp=history, and its offset-free model."""
    cache = tmp_path_factory.mktemp("cache")
    cfg = compose_config(
        "mdp=history",
        "model=offset_free",
        "data.num_coils=40",
        "data.coil_length=400",
        cache_dir=cache,
    )
    path, td, meta = dataset = build_and_load(cfg)
    model, metrics, info = evaluation_model_of(cfg, dataset, verbose=False)
    return cfg, td, meta, model, metrics, info


def test_recovers_a_linear_plants_gains_from_closed_loop_data(tmp_path):
    """A linear stand (one width, no hardness, no force-bending coupling) under the factory PI
    with a 3 % dither: each actuator's largest steady-state gain within 10 %."""
    cfg = compose_config(
        "mdp=history",
        "data.controller.dither_frac=0.03",
        "data.num_coils=80",
        *LINEAR,
        cache_dir=tmp_path,
    )
    _, td, meta = build_and_load(cfg)
    model, log = fit_offset_free(
        split_view(td, meta, "train"), split_view(td, meta, "val"), meta, OffsetFreeParams()
    )
    mill = MillParams()
    sensors = legendre_basis(torch.tensor(PAPER.positions))
    eff = torch.tensor(np.stack([mill.eff_force, mill.eff_wr, mill.eff_ir, mill.eff_tilt], -1))
    true = sensors.double() @ eff.double()  # [sensors, actuators]
    est = model.steady_gains(model.elites).mean(0).double()
    main = true.abs().argmax(0)
    ratio = est[main, torch.arange(4)] / true[main, torch.arange(4)]
    assert ((ratio - 1).abs() < 0.10).all(), ratio
    assert log["input"] == "actual positions"
    # the actuator model: first-order lags exp(-dt / tau) recovered
    lag = 1 - torch.exp(-0.2 / torch.tensor(mill.actuator_time_constant_s))
    assert torch.allclose(model.gain, lag.float(), rtol=0.02)


def test_the_elites_are_the_members_most_likely_on_the_validation_coils(small):
    """Each member's one-step likelihood recomputed from its stored coefficients on the
    validation coils alone: the elites are the ``num_elites`` best of them (a member's
    likelihood on its own bootstrap sample of the train coils would flatter the members
    that fit it closest)."""
    from flatness.models.offset_free import coil_grams, member_nll, series

    _, td, meta, _, _, _ = small
    params = OffsetFreeParams(ensemble_size=8, num_elites=3)
    train, val = split_view(td, meta, "train"), split_view(td, meta, "val")
    model, log = fit_offset_free(train, val, meta, params)
    s_train, s_val = series(train, meta, model.actual), series(val, meta, model.actual)
    scale = s_train.du.std(0).clamp_min(1e-12)
    s_val.du = s_val.du / scale

    def nll_on(s):
        gram, count = coil_grams(s, params)
        gram, count = gram.sum(0), float(count.sum())
        out = []
        for e in range(params.ensemble_size):
            b = (model.B[e].double() * scale.reshape(1, -1, 1)).reshape(-1, 4)
            chol = model.noise_chol[e].double()
            sigma = chol @ chol.T
            out.append(member_nll(gram, count, b, model.phi[e].double(), sigma, params))
        return torch.tensor(out)

    best = set(torch.argsort(nll_on(s_val))[: params.num_elites].tolist())
    assert set(model.elites.tolist()) == best == set(log["elites"])
    assert log["val_nll_per_member"] == pytest.approx(nll_on(s_val).tolist(), rel=1e-4)


def _var_series(coils: int, length: int, seed: int):
    """Open-loop data of a known plant: white input changes through a two-lag response,
    and a disturbance change from a VAR(1) whose coupling runs one way (sensor 0 drives 1,
    sensor 3 drives 2) with correlated innovations; ``seed`` draws the inputs and the
    disturbance, the plant is always the same. ``(series, B [2, 4, 4], Φ, Σ)``."""
    from flatness.models.offset_free import Series

    plant = torch.Generator().manual_seed(0)
    big_b = 0.3 * torch.randn(2, 4, 4, generator=plant, dtype=torch.float64)
    gen = torch.Generator().manual_seed(seed)
    phi = torch.diag(torch.tensor([0.5, 0.3, -0.2, 0.4], dtype=torch.float64))
    phi[1, 0], phi[2, 3] = 0.4, -0.35
    root = torch.tensor(
        [[1.0, 0, 0, 0], [0.6, 0.8, 0, 0], [0, 0.3, 0.9, 0], [0, 0, -0.5, 0.7]],
        dtype=torch.float64,
    )
    sigma = root @ root.T
    n = coils * length
    du = torch.randn(n, 4, generator=gen, dtype=torch.float64)
    eps = torch.randn(n, 4, generator=gen, dtype=torch.float64) @ root.T
    dw = torch.zeros(n, 4, dtype=torch.float64)
    step = torch.arange(length).repeat(coils)
    for t in range(n):
        dw[t] = eps[t] + (phi @ dw[t - 1] if step[t] > 0 else 0.0)
    dy = dw.clone()
    for k in (1, 2):
        late = step >= k
        dy[late] += du[late.nonzero().squeeze(-1) - k] @ big_b[k - 1]
    coil = torch.arange(coils).repeat_interleave(length)
    return Series(dy=dy, du=du, offsets=step, step=step, coil=coil), big_b, phi, sigma


def test_the_vector_disturbance_model_recovers_a_coupled_disturbance():
    """On open-loop data of a known plant whose disturbance is coupled across the sensors,
    ``disturbance=vector`` recovers the response, the coupling ``Φ`` (predicted sensor,
    predicting sensor: a transposed fit fails) and the innovations' covariance; its
    likelihood equals the Gaussian NLL computed from the residuals directly, and on coils it
    was not fitted on it is the more likely of the two disturbance models."""
    from flatness.models.offset_free import coil_grams, disturbance_model, gls, member_nll

    params = OffsetFreeParams(lags=3, delay=1, ar_order=1, skip_head=0, gls_iterations=3)
    s, big_b, phi_true, sigma_true = _var_series(8, 1500, seed=0)
    grams, counts = coil_grams(s, params)
    gram, count = grams.sum(0), float(counts.sum())
    b, phi, var = gls(gram, count, params, 4)
    assert torch.allclose(b.reshape(2, 4, 4), big_b, atol=0.05)
    fits = {}
    for kind in ("vector", "diagonal"):
        p = OffsetFreeParams(**{**params.__dict__, "disturbance": kind})
        fits[kind] = disturbance_model(gram, count, b, phi, var, p)
    phi_v, sigma_v = fits["vector"]
    assert torch.allclose(phi_v[0], phi_true, atol=0.05), phi_v[0]
    assert torch.allclose(sigma_v, sigma_true, atol=0.08), sigma_v
    phi_d, sigma_d = fits["diagonal"]
    assert torch.equal(phi_d[0], torch.diag(phi[0])) and torch.equal(sigma_d, torch.diag(var))
    # the likelihood against a brute-force one on held-out coils
    held, *_ = _var_series(4, 1500, seed=1)
    hgram, hcount = coil_grams(held, params)
    hgram, hcount = hgram.sum(0), float(hcount.sum())
    rows = (held.step >= 3).nonzero().squeeze(-1)  # fit_rows: lags - 1 + ar_order
    x = torch.cat((held.du[rows - 1], held.du[rows - 2]), -1)
    w = held.dy[rows] - x @ b
    w_prev = held.dy[rows - 1] - torch.cat((held.du[rows - 2], held.du[rows - 3]), -1) @ b
    zero = torch.zeros(4, dtype=torch.float64)
    for phi_k, sigma_k in fits.values():
        resid = w - w_prev @ phi_k[0].T
        brute = float(-MultivariateNormal(zero, sigma_k).log_prob(resid).mean()) / 4
        nll = member_nll(hgram, hcount, b, phi_k, sigma_k, params)
        assert nll == pytest.approx(brute, rel=1e-6)
    nll = {k: member_nll(hgram, hcount, b, *fits[k], params) for k in fits}
    assert nll["vector"] < nll["diagonal"] - 0.02, nll


def test_the_model_env_rolls_the_disturbance_it_was_given():
    """With no input response, the env's TS1 rollout under held setpoints is the member's
    disturbance model alone: the flatness changes' lag-one regression recovers ``Φ`` (not its
    transpose) and their covariance ``Σ``."""
    from flatness.models.offset_free import OffsetFreeEnsemble

    _, _, phi, sigma = _var_series(1, 10, seed=0)
    params = OffsetFreeParams(lags=3, delay=1, ar_order=1, ensemble_size=1, num_elites=1)
    model = OffsetFreeEnsemble(params, False, 8, 4, 4)
    model.phi[0, 0] = phi.float()
    model.noise_chol[0] = torch.linalg.cholesky(sigma).float()
    lo, hi = -torch.full((4,), 1e6), torch.full((4,), 1e6)
    env = OffsetFreeEnv(model, torch.zeros(4, 8), (lo, hi), batch_size=256, horizon=400, seed=0)
    td = env.reset()
    ys = []
    for _ in range(400):
        td["action"] = torch.zeros(256, 4)
        td = env.step(td)["next"]
        ys.append(td["observation"][:, :4].double())
    dy = torch.diff(torch.stack(ys, 1), dim=1)[:, 50:]
    now, prev = dy[:, 1:].reshape(-1, 4), dy[:, :-1].reshape(-1, 4)
    coef = torch.linalg.lstsq(prev, now).solution.T
    assert torch.allclose(coef, phi, atol=0.03), coef
    resid = now - prev @ coef.T
    assert torch.allclose(resid.T @ resid / len(resid), sigma, atol=0.05)


def _replay_env(seed: int = 0, disturbances: int = 0, **kw):
    """An env of a two-member model on setpoints (no actuator model) with random responses,
    replaying 3 logged windows of 30 frames: ``(env, frames, rows)``; ``disturbances``:
    measured disturbances at the frames' end, inputs of the model as the setpoints are."""
    from flatness.models.offset_free import OffsetFreeEnsemble

    params = OffsetFreeParams(lags=4, delay=1, ar_order=2, ensemble_size=2, num_elites=2)
    model = OffsetFreeEnsemble(params, False, 8 + disturbances, 4, 4, disturbances)
    gen = torch.Generator().manual_seed(seed)
    model.B.copy_(0.2 * torch.randn(model.B.shape, generator=gen))
    model.phi.copy_(0.3 * torch.randn(model.phi.shape, generator=gen))
    model.noise_chol.copy_(torch.eye(4).expand(2, 4, 4))
    frames = torch.randn(3 * 40, 8 + disturbances, generator=gen)
    starts = torch.tensor([10, 50, 90])
    pool = torch.stack([frames[r - params.context + 1 : r + 1] for r in starts])
    lo, hi = -torch.full((4,), 1e6), torch.full((4,), 1e6)
    env = OffsetFreeEnv(
        model, pool, (lo, hi), batch_size=3, horizon=25, draw="in_order", seed=seed,
        replay=(frames, starts + 1), **kw,
    )  # fmt: skip
    return env, frames, starts


def test_replaying_the_log_s_disturbance_reproduces_the_log_and_adds_only_the_response():
    """On the log's own disturbance (``replay``), a controller that sets the logged setpoints
    gets the logged flatness exactly, in either mode, whatever the members' disturbance
    models, and with a measured disturbance among the inputs (the force under gauge
    control: it follows the log, the controller does not set it); one that sets them plus a
    constant step gets the logged flatness plus the member's step response to it
    (superposition, by brute force from ``B``)."""
    for mode, d in (("ts1", 0), ("mean", 0), ("ts1", 1)):
        env, frames, starts = _replay_env(mode=mode, disturbances=d)
        td = env.reset()
        assert torch.equal(td["observation"], frames[starts])
        for t in range(25):
            td["action"] = frames[starts + 1 + t, 4:8]
            td = env.step(td)["next"]
            logged = frames[starts + 1 + t]
            assert torch.allclose(td["observation"][:, :4], logged[:, :4], atol=1e-5)
            assert torch.equal(td["observation"][:, 8:], logged[:, 8:])  # the log's force
    env, frames, starts = _replay_env(mode="ts1")
    td = env.reset()
    step = torch.tensor([0.0, 0.5, 0.0, -0.3])
    b = env.model.B[env.member]  # [3, lags - delay, 4 actuators, 4 sensors]
    for t in range(25):
        td["action"] = frames[starts + 1 + t, 4:8] + step
        td = env.step(td)["next"]
        # the step is in force from the first frame on; a change reaches the shapemeter
        # ``delay`` = 1 sample later: after t + 1 steps the response sums the first t lags
        k = min(t, b.shape[1])
        expected = frames[starts + 1 + t, :4] + torch.einsum("a,blaf->bf", step, b[:, :k])
        assert torch.allclose(td["observation"][:, :4], expected, atol=1e-4), t
    with pytest.raises(ConfigError, match="fewer than horizon"):
        model = env.model
        OffsetFreeEnv(model, env.pool, (env.low, env.high), batch_size=3, horizon=100,
                      replay=(frames, starts + 1))  # fmt: skip


def test_the_testbed_replays_each_episode_on_its_own_logged_window(small):
    """The replay env's episodes are the steady episodes of the same seed, each on the log
    after its own start: whatever a controller sets, its moves reach the shapemeter one
    sample later, so the first replayed flatness is the one logged after the start (an
    off-by-one in the logged rows breaks it); the episodes' windows are the logged ones."""
    from flatness.evaluation.steady import replayed_errors

    _, td, meta, model, _, _ = small
    ep = EvalParams.from_dict({"steady_horizon": 100, "final_episodes": 16}, "eval")
    bench = Evaluator(model, td, meta, ep, None, None)
    rows, target = bench.logged_rows(16, ep.seed)
    env = bench.replay_env(16, ep.seed)
    start = env.reset()
    other = bench.pnn_env(16, ep.seed, steady=True)
    other.reset()
    assert torch.equal(env.drawn, other.drawn) and torch.equal(env.member, other.member)
    logged = bench.test["observation"][rows[:, 0]].float()
    assert torch.allclose(start["observation"], logged)
    far = Constant(bench.out_of_data_reference()["setpoint_low"])
    err = replayed_errors(bench, far, target)
    logged_err, _ = bench.logged_errors(rows, target)
    assert err.shape == logged_err.shape
    assert torch.allclose(err[:, 0], logged_err[:, 0], atol=1e-5)
    assert not torch.allclose(err[:, 10:], logged_err[:, 10:], atol=1e-2)  # it did move


def test_a_half_of_the_train_coils_is_fitted_on_those_coils_alone(small):
    """``coils=even`` and ``coils=odd`` fit on every other train coil: corrupting the odd
    coils leaves the even half's model as it was and changes the odd half's; the halves
    together are the train coils, and neither holds a coil of the other."""
    from flatness.models.offset_free import half_of, other_half

    _, td, meta, _, _, _ = small
    train, val = split_view(td, meta, "train").clone(), split_view(td, meta, "val")
    ids = torch.unique(train["coil_id"].reshape(-1))
    even, odd = half_of(ids, "even"), half_of(ids, "odd")
    assert not (even & odd).any() and (even | odd).all() and half_of(ids, "all").all()
    assert other_half("odd") == "even" and other_half("even") == "odd"
    assert other_half("all") == "all"
    fits = {c: fit_offset_free(train, val, meta, OffsetFreeParams(coils=c))[0] for c in COILS}
    bad = torch.isin(train["coil_id"].reshape(-1), ids[odd])
    corrupted = train.clone()
    corrupted["next", "observation"][bad] *= 1.5
    again = {c: fit_offset_free(corrupted, val, meta, OffsetFreeParams(coils=c)) for c in COILS}
    assert torch.equal(again["even"][0].B, fits["even"].B)
    assert torch.equal(again["even"][0].gain, fits["even"].gain)
    assert not torch.allclose(again["odd"][0].B, fits["odd"].B)
    assert not torch.allclose(again["all"][0].B, fits["all"].B)
    assert again["even"][1]["train_coils"] + again["odd"][1]["train_coils"] == len(ids)
    with pytest.raises(ValueError, match="coils=odd leaves 1 of the 3 train coils"):
        few = train[torch.isin(train["coil_id"].reshape(-1), ids[:3])]
        fit_offset_free(few, val, meta, OffsetFreeParams(coils="odd"))


def test_the_mpc_is_designed_on_the_half_its_judge_does_not_see(small):
    """With the run's model (the judge) on the odd train coils, the learned MPC's model is
    fitted on the even ones; with all coils both see all."""
    from omegaconf import OmegaConf

    from flatness.controllers.mpc import MPCParams, design_mpc
    from flatness.models.offset_free import OffsetFreeEnsemble

    cfg, td, meta, _, _, info = small
    plain = OmegaConf.to_container(cfg.model, resolve=True)
    plain["offset_free"].update(lags=4, ar_order=3)  # within the fixture's 8 frames
    seen = {}
    for judge in ("odd", "all"):
        plain["offset_free"]["coils"] = judge
        design = design_mpc(
            MPCParams(),
            read_model_config(plain),
            info["dataset"],
            td,
            meta,
            seed=0,
            cache_dir=cfg.paths.cache_dir,
            flatness_limit=cfg.data.validation.flatness_limit,
        )
        fitted, _ = OffsetFreeEnsemble.load(f"{design.model_entry}/model.pt")
        seen[judge] = fitted.params.coils
    assert seen == {"odd": "even", "all": "all"}


def test_model_entry_identifiability_and_quality(small):
    _, td, meta, model, metrics, info = small
    ident = metrics["quality"]["identifiability"]
    assert set(ident) >= {"independent_share", "independent_sd", "gain", "gain_rel_sd"}
    assert all(0 < s <= 1 for s in ident["independent_share"])
    one = metrics["quality"]["horizons"]["1"]
    # one step ahead it predicts the flatness better than persistence
    assert all(
        m < p
        for m, p in zip(one["offset_free"]["rmse"][:4], one["persistence"]["rmse"][:4], strict=True)
    )
    text = "\n".join(model_lines(model, metrics, info))
    assert "identifiability" in text and "offset-free" in text
    # cached: the same entry
    again = evaluation_model(
        info["dataset"],
        read_model_config({"name": "offset_free"}),
        info["entry"].parents[1],
        verbose=False,
    )
    assert again[2]["cached"]


def test_needs_the_history_mdp(tmp_path):
    cfg = compose_config("data.num_coils=6", "data.coil_length=200", cache_dir=tmp_path)
    path, _, _ = build(cfg)
    with pytest.raises(ConfigError, match="mdp=history"):
        evaluation_model(path, read_model_config({"name": "offset_free"}), tmp_path, False)
    with pytest.raises(ConfigError, match="model.name"):
        read_model_config({"name": "gp"})
    with pytest.raises(ConfigError, match="model.offset_free.delay"):
        read_model_config({"name": "offset_free", "offset_free": {"delay": 16}})


def test_env_specs_and_warm_start(small):
    _, td, meta, model, _, _ = small
    test = split_view(td, meta, "test")
    rows = steady_windows(td, meta, "test", 50, 100)[:8]
    pool = context_windows(test, rows, model.context)
    assert pool.shape == (8, model.context, len(meta["mdp"]["frame"]))
    lo, hi = PAPER.action_bounds()
    env = OffsetFreeEnv(model, pool, (lo, hi), batch_size=8, horizon=300, draw="in_order")
    check_env_specs(env)
    start = env.reset()
    # the start is the logged frame at the window's end, whatever came before it
    assert torch.allclose(start["observation"], test["observation"][rows].float())
    # holding the logged setpoints in mode mean: the members' observers knew the recent
    # disturbance changes, so the first step is not a persistence forecast
    env.mode = "mean"
    start["action"] = start["observation"][:, 4:8]
    out = env.step(start)["next"]
    assert torch.isfinite(out["observation"]).all()
    assert (out["model_disagreement"] >= 0).all()
    with pytest.raises(ConfigError, match="initial_states"):
        OffsetFreeEnv(model, torch.zeros(3, 5), (lo, hi))


def test_ood_warning_fires_off_the_data_not_on_the_pi(small):
    cfg, td, meta, model, _, _ = small
    ep = EvalParams.from_dict({"steady_horizon": 250, "final_episodes": 32}, "eval")
    ev = Evaluator(model, td, meta, ep, None, None)
    ref = ood_reference(td, meta, ev.logged_disagreement()["values"])
    pi = ev.pi_kwargs["pi_params"]

    bounds = ev.pi_kwargs["stand"]
    zoo = default_zoo(PIParams(), None, 0.2, bounds, 0)
    zoo = {k: zoo[k] for k in ("pi", "pi_quiet", "integral_1.6")}
    assert pi is None
    scores = steady_scores(
        lambda s: ev.pnn_env(32, s, steady=True),
        zoo,
        0,
        250,
        0,
        setpoints=ev.logged_setpoints,
        ood=lambda w: ood_share(w, ref),
    )
    pi_share = scores["pi"]["ood"]
    assert ood_verdict(pi_share, pi_share, "the factory PI", ref) is None
    assert ood_verdict(scores["pi_quiet"]["ood"], pi_share, "the factory PI", ref) is None
    warning = ood_verdict(scores["integral_1.6"]["ood"], pi_share, "the factory PI", ref)
    assert warning is not None and "leave what the data supports" in warning
    # the text names both shares: the policy's and its baseline's
    assert f"{100 * scores['integral_1.6']['ood']['share']:.1f} %" in warning
    assert f"{100 * pi_share['share']:.1f} % of the factory PI's" in warning


def test_the_out_of_data_line_is_drawn_from_the_baselines_share():
    """The rule of flatness.evaluation.ood on known shares: the same share as the baseline's
    is never flagged, however high; a share beyond both the margin and the ratio is."""
    for share in (0.0, 0.01, 0.05, 0.068, 0.3, 0.9, 1.0):
        assert not ood_flagged(share, share)
    assert ood_limit(0.01) == pytest.approx(0.01 + MARGIN)  # a baseline as close as the log
    assert ood_limit(0.3) == pytest.approx(RATIO * 0.3)  # a model far from the data already
    assert ood_flagged(0.01 + MARGIN + 1e-6, 0.01) and not ood_flagged(0.01 + MARGIN, 0.01)
    assert ood_flagged(0.61, 0.3) and not ood_flagged(0.59, 0.3)
    assert ood_flagged(0.45, 0.01) and not ood_flagged(0.06, 0.052)


class Constant(torch.nn.Module):
    """A controller that sets the same setpoints whatever it sees."""

    def __init__(self, setpoints):
        super().__init__()
        self.setpoints = torch.as_tensor(setpoints, dtype=torch.float32)
        self.in_keys, self.out_keys = ["observation"], ["action"]

    def forward(self, td):
        td.set("action", self.setpoints.expand(*td.batch_size, -1).clone())
        return td


def test_the_out_of_data_warning_holds_the_policy_against_its_baseline(small):
    """In steady rolling in the learned model (a mill's own data: no known PI): a policy
    that is its own baseline (the behaviour clone) is not flagged though the model leaves the
    data on most of their steps (the fixed 5 % line flagged it); the unstable integral
    controller against a stable clone is, and the summary keeps both shares; without a clone
    the baseline is the logged behaviour's one-step share on the same windows."""
    from flatness.evaluation.steady import in_model

    cfg, td, meta, model, _, _ = small
    ep = EvalParams.from_dict({"steady_horizon": 100, "final_episodes": 16}, "eval")
    bench = Evaluator(model, td, meta, ep, None, None)
    bounds = bench.pi_kwargs["stand"]

    def integral(gain):
        return IntegralController(gain, pi_loop_law(PIParams(), PAPER), bounds, [0.0] * 4, 16)

    same = integral(0.3)  # stateless between rollouts: its warm start resets it
    steady, _ = in_model(bench, same, clone=same)
    check = steady["ood_check"]
    assert check["baseline"] == "clone" and check["name"] == "the behaviour clone"
    assert check["policy_share"] == check["baseline_share"] >= 0.3, check
    assert steady["ood_warning"] is None and not check["flagged"]
    steady, _ = in_model(bench, integral(1.6), clone=integral(0.03))
    check = steady["ood_check"]
    assert check["policy_share"] == steady["policy"]["ood"]["share"]
    assert check["baseline_share"] == steady["baselines"]["clone"]["ood"]["share"]
    assert check["flagged"] and check["policy_share"] > check["limit"] > check["baseline_share"]
    assert "of the behaviour clone's" in steady["ood_warning"]
    steady, _ = in_model(bench, integral(0.03))
    logged = steady["baselines"]["logged"]["ood"]
    assert steady["ood_check"]["baseline"] == "logged"
    assert steady["ood_check"]["baseline_share"] == logged["share"] < 0.1, logged


def test_a_clone_that_plays_worse_than_the_log_hands_the_verdict_to_the_logged_behaviour(small):
    """The behaviour clone's fidelity: its mean |flatness - target| in the model against the
    logged behaviour's on the same windows, per state. A constant controller as the clone is
    far worse than the log: the verdict is against the logged behaviour and says why; a
    clone that plays as the log (the logged behaviour's own figures) is faithful, and the
    verdict is against it."""
    from types import SimpleNamespace

    from flatness.evaluation.results import GENERIC_PI
    from flatness.evaluation.rollout import error_stats
    from flatness.evaluation.statistics import percent_change
    from flatness.evaluation.steady import (
        CLONE_TOLERANCE_PCT,
        REPLAYED,
        clone_fidelity,
        in_model,
        own_reference,
        replayed_errors,
    )
    from flatness.training.summary import _replayed_rows, run_verdict

    cfg, td, meta, model, metrics, _ = small
    ep = EvalParams.from_dict({"steady_horizon": 100, "final_episodes": 16}, "eval")
    bench = Evaluator(model, td, meta, ep, None, None)
    policy = IntegralController(
        0.3, pi_loop_law(PIParams(), PAPER), bench.pi_kwargs["stand"], [0.0] * 4, 16
    )
    bad = Constant(bench.out_of_data_reference()["setpoint_low"])
    steady, _ = in_model(bench, policy, clone=bad)
    clone, logged = steady["baselines"]["clone"], steady["baselines"]["logged"]
    fidelity = steady["clone_fidelity"]
    assert fidelity["mean_abs_change_pct"] == percent_change(clone["mean_abs"], logged["mean_abs"])
    assert not fidelity["faithful"] and fidelity["worse_states"]
    assert all(fidelity["mean_abs_change_pct"][i - 1] > 2 * CLONE_TOLERANCE_PCT
               for i in fidelity["worse_states"])  # fmt: skip
    ident = metrics["quality"]["identifiability"]
    settings = SimpleNamespace(eval=EvalParams())
    final = {"pi": GENERIC_PI, "pnn": {"steady": steady}, "reference": own_reference(steady)}
    assert final["reference"] == "logged"
    v = run_verdict(ident, final, settings)
    assert "judged against the logged behaviour instead" in v["reference_note"]
    assert v["reference_note"] in v["text"]
    assert "mill's controller (its clone)" not in v["text"]
    # against the logged behaviour with an interval over the coils the windows lie on: the
    # change is the policy's on the log's own disturbance against the log's own figures, the
    # interval holds it, and the verdict judges that interval (not "not known")
    versus = steady["versus"]["logged"]
    assert versus["policy_on"] == REPLAYED
    rows, target = bench.logged_rows(ep.final_episodes, ep.seed)
    replayed = error_stats(replayed_errors(bench, policy, target))["mean_abs"]
    assert versus["mean_abs_change_pct"] == pytest.approx(
        percent_change(replayed, logged["mean_abs"]), rel=1e-5
    )
    assert replayed != pytest.approx(steady["policy"]["mean_abs"], rel=1e-3)  # not the rollout
    shown = "\n".join(_replayed_rows(steady))  # the summary prints the replayed comparison
    assert "the policy on the log's own disturbance" in shown
    assert f"{versus['mean_abs_change_pct'][0]:+6.1f}" in shown
    other = {"versus": {"logged": {**versus, "policy_on": "the learned model's disturbance"}}}
    assert _replayed_rows(other) == []
    change, ci = versus["mean_abs_change_pct"], versus["ci95"]["mean_abs_change_pct"]
    assert all(lo <= c <= hi for (lo, hi), c in zip(ci, change, strict=True))
    assert v["model_ci95"] == versus["ci95"]["mean_abs_change_pct"]
    assert "not known" not in v["text"] and steady["interval_over"].endswith("coils")
    # a clone that plays exactly as the log did: fidelity 0, the verdict against the clone
    faithful = {**steady, "clone_fidelity": clone_fidelity(logged, logged)}
    assert faithful["clone_fidelity"]["mean_abs_change_pct"] == [0.0] * 4
    assert faithful["clone_fidelity"]["faithful"] and own_reference(faithful) == "clone"
    final = {"pi": GENERIC_PI, "pnn": {"steady": faithful}, "reference": "clone"}
    v = run_verdict(ident, final, settings)
    assert v["reference_note"] is None and "judged against the logged behaviour" not in v["text"]


def test_the_identified_law_cancels_what_the_moved_actuators_can_and_holds_the_force():
    """The simple yardstick's law from identified gains: an error the bending and tilt can
    make is cancelled exactly by one full step; the rolling force (gauge control's) never
    moves; an error none of them can make is left as the least-squares residual."""
    gen = torch.Generator().manual_seed(3)
    gains = torch.randn(4, 4, generator=gen)
    k = identified_law(gains, PAPER)
    assert (k[PAPER.action_names.index("rolling_force_kN")] == 0).all()
    moved = [PAPER.action_names.index(n) for n in PAPER.action_names if n not in HELD]
    move = torch.randn(3, generator=gen)
    err = gains[:, moved] @ move
    assert torch.allclose(k[moved] @ err, move, atol=1e-5)
    # a brute-force least squares over the moved actuators
    other = torch.randn(4, generator=gen)
    best = torch.linalg.lstsq(gains[:, moved].double(), other.double()[:, None]).solution
    assert torch.allclose((k[moved] @ other).double(), best.squeeze(-1), atol=1e-5)


def test_a_mill_s_own_data_gets_its_simple_yardstick_from_the_identified_gains(small):
    """Without the PI's setup model (a mill's own data) the integral yardstick acts on the
    gains the offset-free model identified; with it, on the PI's loops."""
    from flatness.evaluation.steady import log_tuned_integral

    cfg, td, meta, model, _, _ = small
    ep = EvalParams.from_dict({"steady_horizon": 100, "final_episodes": 32}, "eval")
    bench = Evaluator(model, td, meta, ep, None, None)
    assert torch.equal(
        bench.integral_law, identified_law(model.steady_gains(model.elites).mean(0), PAPER)
    )
    gain, tuning = log_tuned_integral(bench)
    assert gain in tuning["grid"] and np.isfinite(tuning["mean_abs"]).all()
    assert torch.equal(
        Evaluator(model, td, meta, ep, PIParams(), None).integral_law,
        pi_loop_law(PIParams(), PAPER),
    )


def test_a_step_is_outside_when_any_one_setpoint_leaves_the_logged_range():
    """Known counts on a hand-made window (2 rollouts x 5 steps): one setpoint of four out
    of its range, one actuator moving faster than the log did, one step of high
    disagreement; each is outside on its own, and the share is their union."""
    from tensordict import TensorDict

    low, high = [0.0, 10.0, -1.0, 5.0], [1.0, 20.0, 1.0, 6.0]
    action = torch.tensor([0.5, 15.0, 0.0, 5.5]).expand(2, 5, 4).clone()
    action[0, 1, 2] = 1.2  # one actuator of four above its logged range
    action[1, 3, 0] = -0.1  # one below
    action[1, 1, 1] = 15.0 + 3.0  # a jump in one actuator: steps 1 (up) and 2 (back down)
    disagreement = torch.zeros(2, 5, 1)
    disagreement[0, 4] = 2.0
    window = TensorDict({"action": action, ("next", "model_disagreement"): disagreement}, [2, 5])
    ref = {"disagreement": 1.0, "setpoint_low": low, "setpoint_high": high,
           "max_change": [0.6, 2.0, 2.5, 1.0]}  # fmt: skip
    share = ood_share(window, ref)
    assert share["setpoint_range"] == pytest.approx(2 / 10)
    assert share["setpoint_change"] == pytest.approx(2 / 10)
    # the out-of-range steps are moves within the rate limit (1.2 < 2.5; 0.6, not above 0.6)
    assert share["disagreement"] == pytest.approx(1 / 10)
    assert share["share"] == pytest.approx(5 / 10)


def test_fqe_of_the_logged_behaviour_matches_the_logged_returns(small):
    """FQE with the logged next actions (the behaviour policy) against the discounted return
    the log itself shows from each state, on rows far from the coil end (no tail)."""
    _, td, meta, _, _, _ = small
    part = split_view(td, meta, "train")
    gamma = 0.9
    obs = part["observation"].float()
    n = len(obs)
    mean, std = obs.mean(0), obs.std(0).clamp_min(1e-6)
    act = part["action"].float()
    a_mean, a_std = act.mean(0), act.std(0).clamp_min(1e-6)
    piece = torch.cumsum(
        torch.cat(
            (torch.ones(1, dtype=torch.long), (part["coil_id"][1:] != part["coil_id"][:-1]).long())
        ),
        0,
    )
    same_next = torch.cat((piece[1:] == piece[:-1], torch.tensor([False])))
    keep = same_next.nonzero().squeeze(-1)
    from tensordict import TensorDict

    data = TensorDict(
        {
            "observation": ((obs - mean) / std)[keep],
            "action": ((act - a_mean) / a_std)[keep],
            ("next", "observation"): ((obs[keep + 1] - mean) / std),
            ("next", "policy_action"): ((act[keep + 1] - a_mean) / a_std),
            ("next", "reward"): part["next", "reward"].float().reshape(-1, 1)[keep],
            ("next", "terminated"): torch.zeros(len(keep), 1, dtype=torch.bool),
        },
        [len(keep)],
    )
    loss = fit_fqe(data, FQEParams(gamma=gamma))
    returns = discounted_returns(part["next", "reward"].float(), piece, gamma)
    ends = torch.zeros(n, dtype=torch.long)
    for p in torch.unique(piece):
        rows = (piece == p).nonzero().squeeze(-1)
        ends[rows] = rows[-1]
    far = ((ends - torch.arange(n)) >= 100).nonzero().squeeze(-1)
    q = loss.value(((obs - mean) / std)[far], ((act - a_mean) / a_std)[far]).squeeze(-1)
    diff = q - returns[far]
    coils = part["coil_id"].reshape(-1)[far]
    ids = torch.unique(coils)
    per_coil = torch.stack([diff[coils == c].mean() for c in ids])
    gen = torch.Generator().manual_seed(0)
    boot = per_coil[torch.randint(len(ids), (2000, len(ids)), generator=gen)].mean(1)
    lo, hi = torch.quantile(boot, torch.tensor([0.025, 0.975]))
    assert lo <= 0 <= hi, (float(per_coil.mean()), float(lo), float(hi), float(returns[far].mean()))


def test_ranking_helpers(tmp_path):
    plant = {"a": 1.0, "b": 2.0, "c": 3.0}
    assert spearman({"a": 0.1, "b": 0.2, "c": 0.3}, plant) == pytest.approx(1.0)
    assert spearman({"a": 0.3, "b": 0.2, "c": 0.1}, plant) == pytest.approx(-1.0)
    # the pairs are matched by name, not by position: the same ranking in another order,
    # with names only one side has
    shuffled = {"z": 9.0, "c": 30.0, "a": 10.0, "b": 20.0}
    assert spearman(shuffled, plant) == pytest.approx(1.0)
    assert spearman(plant, shuffled) == pytest.approx(1.0)
    assert spearman({"c": 0.1, "b": 0.2, "a": 0.3, "q": 1.0}, plant) == pytest.approx(-1.0)
    pick = pick_versus_best({"a": 5.0, "b": 0.1, "c": 9.0}, plant)
    assert pick["pick"] == "b" and pick["regret_pct"] == pytest.approx(100.0)
    bad = tmp_path / "none.py"
    bad.write_text("x = 1\n")
    with pytest.raises(ConfigError, match="zoo\\(context\\)"):
        load_user_zoo(bad, 0.2, None)
    with pytest.raises(ConfigError, match="no such file"):
        load_user_zoo(tmp_path / "missing.py", 0.2, None)
    good = tmp_path / "mine.py"
    good.write_text(
        "from flatness.controllers.handover import HoldSetpoints\n"
        "def zoo(context):\n"
        "    return {'hold_again': HoldSetpoints()}\n"
    )
    zoo = load_user_zoo(good, 0.2, None)
    assert list(zoo) == ["user:hold_again"]
    ctrl = IntegralController(0.5, pi_loop_law(PIParams(), PAPER), PAPER, [0.0] * 4, 2)
    with pytest.raises(RuntimeError, match="warm_start"):
        from tensordict import TensorDict

        ctrl(TensorDict({"flatness": torch.zeros(2, 4)}, [2]))


def test_a_run_evaluated_in_the_offset_free_model(tmp_path):
    """The main job with model=offset_free: its model named in the summary, the out-of-data
    shares of the policy and the PI, FQE beside the model's verdict when asked for
    (eval.fqe=true; off by default), and the screen lines."""
    from helpers import train

    from flatness.training import summary_lines

    cfg = compose_config(
        "experiment=smoke",
        "mdp=history",
        "model=offset_free",
        "eval.fqe=true",
        cache_dir=tmp_path / "cache",
    )
    summary = train(cfg, tmp_path / "run", progress=False)
    assert summary["pnn"]["model"] == "offset_free"
    assert summary["pnn"]["identifiability"]["actuators"] == list(PAPER.action_names)
    steady = summary["final"]["pnn"]["steady"]
    for who in ("policy", "pi"):
        assert 0.0 <= steady[who]["ood"]["share"] <= 1.0
    check = steady["ood_check"]  # the simulated mill: the policy against the factory PI
    assert check["baseline"] == "pi" and check["baseline_share"] == steady["pi"]["ood"]["share"]
    assert check["policy_share"] == steady["policy"]["ood"]["share"]
    assert check["flagged"] == bool(steady["ood_warning"])
    fqe = summary["final"]["fqe"]
    assert np.isfinite([fqe["policy"], fqe["pi"]]).all() and fqe["pi"] > 0
    text = "\n".join(summary_lines(summary))
    assert "in the offset-free model" in text and "FQE on the log" in text
    if steady["ood_warning"]:
        assert "WARNING (out of the data)" in text
