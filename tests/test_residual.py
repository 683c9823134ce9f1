"""The residual on the learned MPC (``algo.residual``): the policy never moves further than its
bound from the MPC nor leaves the bounds, whatever it is fed; with no correction it is the MPC;
the behaviour-cloning term pulls it towards the MPC; its policy file loads and exports; its
config errors name the key; a run on the smoke mill starts where the MPC is."""

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from flatness.cli.compose import compose_config, shipped_algo
from flatness.cli.config import run_settings
from flatness.controllers.mpc import LearnedMPC, MPCParams
from flatness.controllers.residual import ResidualParams, make_residual_actor
from flatness.export import ExportedController, export
from flatness.models import make_critics
from flatness.models.networks import physical_policy
from flatness.models.offset_free import OffsetFreeEnsemble, OffsetFreeParams
from flatness.objectives import SQLLoss, read_algo
from flatness.schema import ConfigError
from flatness.stand import paper
from flatness.training.policy import load_policy, policy_info, save_policy

PAPER = paper()

LOW, HIGH = PAPER.action_bounds()
WINDOW, FRAME = 29, 12
DIM = WINDOW * FRAME


def frames(n: int, seed: int = 0, spread: float = 0.05) -> torch.Tensor:
    """Plausible stacked frames: flatness around 0, setpoints and positions mid-range."""
    g = torch.Generator().manual_seed(seed)
    out = torch.zeros(n, WINDOW, FRAME)
    out[..., :4] = 3 * torch.randn(n, WINDOW, 4, generator=g)
    mid, span = ((LOW + HIGH) / 2).repeat(2), (HIGH - LOW).repeat(2)
    out[..., 4:] = mid + spread * span * torch.randn(n, WINDOW, 8, generator=g)
    return out.reshape(n, -1)


def stats() -> dict:
    x = frames(512, seed=9)
    return {"mean": x.mean(0).tolist(), "std": (x.std(0) + 1e-3).tolist()}


def base_mpc() -> LearnedMPC:
    torch.manual_seed(0)
    model = OffsetFreeEnsemble(OffsetFreeParams(ensemble_size=3, num_elites=2), True, FRAME, 4, 4)
    rate = (HIGH - LOW) * 0.02
    return LearnedMPC.from_model(model, MPCParams(horizon=10), LOW, HIGH, rate, [0.0] * 4, WINDOW)


def residual(bound: float = 0.05, scale: float | None = None):
    """A residual actor on the MPC; ``scale``: its last layer's weights set to this size, so
    that the correction saturates (large) or vanishes (0)."""
    torch.manual_seed(1)
    actor = make_residual_actor(stats(), 4, hidden_sizes=[32], bound=bound, base=base_mpc())
    if scale is not None:
        last = [m for m in actor.module.net.modules() if isinstance(m, torch.nn.Linear)][-1]
        with torch.no_grad():
            last.weight.fill_(scale)
            last.bias.fill_(scale)
    return actor


def test_never_further_than_its_bound_from_the_mpc_nor_out_of_bounds():
    actor = residual(bound=0.05, scale=50.0)  # a correction pinned at its bound
    policy = physical_policy(actor, LOW, HIGH)
    obs = frames(64)
    obs[:8] *= 1e6  # absurd readings
    obs[8:16] = -obs[8:16]
    obs[16:24, :4] = 1e3
    out = actor(TensorDict({"observation": obs}, [64]))
    gap = (out["action"] - out["base_action"]).abs()
    assert (gap <= 0.1 + 1e-6).all()  # 5 % of each range = 0.1 of the scaled range's 2
    assert gap.max() > 0.09  # the bound is reached: the test is not vacuous
    assert (out["action"].abs() <= 1).all()
    a = policy(TensorDict({"observation": obs}, [64]))["action"]
    assert torch.isfinite(a).all() and (a >= LOW).all() and (a <= HIGH).all()


def test_stays_inside_the_mpcs_limits_wherever_the_mpc_is():
    torch.manual_seed(0)
    model = OffsetFreeEnsemble(OffsetFreeParams(ensemble_size=3, num_elites=2), True, FRAME, 4, 4)
    mid, span = (LOW + HIGH) / 2, HIGH - LOW
    limits = (mid - 0.1 * span, mid + 0.1 * span)  # narrower than the bounds, as the log's
    base = LearnedMPC.from_model(
        model, MPCParams(horizon=10), LOW, HIGH, span * 0.02, [0.0] * 4, WINDOW, limits
    )
    for scale in (50.0, -50.0):
        torch.manual_seed(1)
        actor = make_residual_actor(stats(), 4, hidden_sizes=[32], bound=0.2, base=base)
        last = [m for m in actor.module.net.modules() if isinstance(m, torch.nn.Linear)][-1]
        with torch.no_grad():
            last.weight.zero_()
            last.bias.fill_(scale)  # the correction at +bound, then -bound, everywhere
        obs = frames(256, seed=4, spread=0.15)  # setpoints in force inside and outside the limits
        out = physical_policy(actor, LOW, HIGH)(TensorDict({"observation": obs}, [256]))
        a = out["action"]
        b = LOW + 0.5 * (out["base_action"] + 1) * span
        lo, hi = torch.minimum(limits[0], b), torch.maximum(limits[1], b)
        assert ((a >= lo - 1e-3 * span) & (a <= hi + 1e-3 * span)).all()
        inside = ((b >= limits[0]) & (b <= limits[1])).all(-1)
        assert inside.any() and (~inside).any()  # both cases met
        assert (a - b).abs().max() > 0.05 * span.min()  # the correction does act


def test_with_no_correction_it_is_the_mpc():
    actor = residual(scale=0.0)
    obs = frames(32, seed=3)
    out = actor(TensorDict({"observation": obs}, [32]))
    assert torch.equal(out["action"], base_mpc()(obs))
    # the base is computed from the observation, never read from the input
    stale = TensorDict({"observation": obs, "base_action": torch.ones(32, 4)}, [32])
    assert torch.equal(actor(stale)["base_action"], out["base_action"])


def _batch(n: int, dim: int) -> TensorDict:
    return TensorDict(
        {
            "observation": frames(n, seed=5)[:, :dim],
            "action": torch.rand(n, 4) * 2 - 1,
            ("next", "observation"): frames(n, seed=6)[:, :dim],
            ("next", "reward"): -torch.rand(n, 1),
            ("next", "done"): torch.zeros(n, 1, dtype=torch.bool),
            ("next", "terminated"): torch.zeros(n, 1, dtype=torch.bool),
        },
        [n],
    )


def test_behaviour_cloning_pulls_towards_the_base():
    actor = residual(scale=0.01)
    critics = make_critics(2, stats(), 4, hidden_sizes=[16])
    loss = SQLLoss(actor, critics, alpha=2.5, bc_anchor="base", actor_q_aggregation="first")
    loss.make_value_estimator(gamma=0.9)
    batch = _batch(32, DIM)
    out = loss(batch)
    with torch.no_grad():
        td = actor(batch.select("observation"))
    expected = (td["action"] - td["base_action"]).pow(2).mean()
    assert out["bc_loss"] == pytest.approx(float(expected), rel=1e-5)
    assert float(expected) > 0
    # in units of the residual's room: the correction at its bound counts 1
    scaled = SQLLoss(actor, critics, alpha=2.5, bc_anchor="base", bc_scale=0.1)
    scaled.make_value_estimator(gamma=0.9)
    assert scaled(batch)["bc_loss"] == pytest.approx(float(expected) / 0.01, rel=1e-5)
    with pytest.raises(ValueError, match="bc_scale"):
        SQLLoss(actor, critics, bc_anchor="base", bc_scale=0)
    # TD3+BC's anchor, the logged action, is another number
    logged = SQLLoss(actor, critics, alpha=2.5, actor_q_aggregation="first")
    logged.make_value_estimator(gamma=0.9)
    assert logged(batch)["bc_loss"] != pytest.approx(float(expected), rel=1e-3)
    with pytest.raises(ValueError, match="bc_anchor"):
        SQLLoss(actor, critics, bc_anchor="pi")
    from flatness.models import make_actor

    plain = make_actor({"mean": [0.0] * 4, "std": [1.0] * 4}, 4, hidden_sizes=[8])
    plain_loss = SQLLoss(plain, make_critics(2, {"mean": [0.0] * 4, "std": [1.0] * 4}, 4, [8]),
                         bc_anchor="base")  # fmt: skip
    plain_loss.make_value_estimator(gamma=0.9)
    with pytest.raises(ValueError, match="base_action"):
        plain_loss(_batch(8, 4))


def test_policy_file_and_export(tmp_path):
    actor = residual(scale=0.3)
    path = tmp_path / "policy.pt"
    networks = {"hidden_sizes": [32], "activation": "relu", "bound": 0.05}
    networks["base_config"] = actor.module.base.config
    limits = {
        "preset": ((LOW + HIGH) / 2).tolist(),
        "max_rate": ((HIGH - LOW) * 0.05).tolist(),
        "observation": {"low": [-1e6] * DIM, "high": [1e6] * DIM},
    }
    names = [f"s{i}" for i in range(DIM)]
    save_policy(path, actor, "residual", networks, stats(), LOW, HIGH, {"limits": limits}, names)
    assert policy_info(path)["kind"] == "residual"
    obs = frames(16, seed=7)
    a = physical_policy(actor, LOW, HIGH)(TensorDict({"observation": obs}, [16]))["action"]
    b = load_policy(path)(TensorDict({"observation": obs}, [16]))["action"]
    assert torch.allclose(a, b)
    previous = obs.reshape(16, WINDOW, FRAME)[:, -1, 4:8]
    bad = obs.clone()
    bad[0, 5] = float("nan")
    for fmt, suffix in (("torchscript", ".pt"), ("onnx", ".onnx")):
        out = export(path, fmt, tmp_path / f"residual{suffix}", max_rate="none")
        got, valid = ExportedController(out)(obs.numpy(), previous.numpy())
        assert valid.all(), fmt
        assert torch.allclose(torch.as_tensor(got), a, rtol=1e-4, atol=1e-4), fmt
        got, valid = ExportedController(out)(bad.numpy(), previous.numpy())
        assert not valid[0] and valid[1:].all() and np.isfinite(got).all(), fmt
        assert np.allclose(got[0], previous[0].numpy()), fmt  # the setpoints held


def test_config_and_its_errors(tmp_path):
    settings = run_settings(compose_config("experiment=residual", cache_dir=tmp_path))
    algo = settings.algo
    assert algo.name == "residual_sql" and algo.actor_kind == "residual"
    assert algo.residual.base == "mpc" and algo.residual.bound == 0.05
    assert algo.loss["bc_anchor"] == "base" and algo.model_based is not None
    assert algo.loss["bc_scale"] == pytest.approx(0.1)
    assert settings.dataset.history == 28 and settings.dataset.action == "absolute"
    cases = [
        (["experiment=residual", "algo.residual.bound=0"], "algo.residual.bound"),
        (["experiment=residual", "algo.residual.base=pi"], "algo.residual.base"),
        (["experiment=residual", "algo.residual.mpc.horizon=0"], "algo.residual.mpc.horizon"),
        (["experiment=residual", "mdp.action=increment"], "mdp.action=absolute"),
        (["experiment=residual", "mdp.history=8"], "mdp.history=28"),
        (["algo=residual_sql"], "mdp=history"),
    ]
    for overrides, key in cases:
        with pytest.raises(ConfigError, match=key):
            run_settings(compose_config(*overrides, cache_dir=tmp_path))
    # a residual needs SQLLoss's deterministic actor and its anchor
    with pytest.raises(ConfigError, match="algo.residual trains"):
        read_algo({**shipped_algo("cql"), "residual": {"base": "mpc"}})
    # on a plain SQL config, the anchor becomes the base unless the loss says otherwise
    spec = read_algo({**shipped_algo("sql"), "residual": {"mpc": {"horizon": 5}}})
    assert spec.loss["bc_anchor"] == "base" and spec.residual.mpc.horizon == 5
    assert spec.loss["bc_scale"] == pytest.approx(0.1)  # 2 x the bound, in scaled units
    assert ResidualParams.from_dict(None, "r").bound == 0.05


def test_a_residual_run_starts_at_the_mpc(tmp_path):
    """On the smoke mill: the curve's first point (no update yet) is the MPC's, within the
    small initial correction; the policy file is a residual on that MPC."""
    from helpers import train

    smoke = ["data.num_coils=20", "data.coil_length=200", "eval.steady_horizon=140"]
    smoke += ["eval.episodes=16", "eval.final_episodes=32", "model.quality.horizons=[1,10]"]
    smoke += ["eval.fqe_steps=200"]  # as experiment=smoke
    smoke += ["mdp.action=absolute"]
    mpc = train(compose_config("experiment=recommended", *smoke, cache_dir=tmp_path / "cache"),
                tmp_path / "mpc", progress=False)  # fmt: skip
    cfg = compose_config(
        "experiment=residual", *smoke, "train.steps=100", "train.eval_every=100",
        "algo.model_based.refresh_every=50", cache_dir=tmp_path / "cache",
    )  # fmt: skip
    summary = train(cfg, tmp_path / "run", progress=False)
    assert summary["algo"] == "residual_sql" and summary["steps"] == 100
    first, base = summary["eval_curve"][0]["return"], mpc["eval_curve"][0]["return"]
    assert first == pytest.approx(base, rel=0.02)
    info = policy_info(tmp_path / "run" / "policy.pt")
    assert info["kind"] == "residual" and info["info"]["residual"]["bound"] == 0.05
    steady = summary["final"]["plant"]["steady"]
    assert np.isfinite(steady["policy_mean_abs"]).all()
