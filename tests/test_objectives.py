"""SQLLoss against TorchRL's TD3BCLoss and by hand; the baselines; the update recipes."""

from __future__ import annotations

import copy
import inspect

import pytest
import torch
from omegaconf import OmegaConf
from tensordict import TensorDict
from torch import nn
from torchrl.data import Bounded, Unbounded
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import Actor, ValueOperator
from torchrl.objectives import TD3BCLoss

from flatness.cli.compose import build, compose_config
from flatness.cli.compose import shipped_algo as algo_defaults
from flatness.data.replay import make_replay_buffer
from flatness.models import make_actor, make_critics, physical_policy
from flatness.objectives import RECIPES, SQLLoss, make_loss, make_updater
from flatness.schema import ConfigError

STATS = {"mean": [0.0] * 4, "std": [1.0] * 4}
SMALL = {"hidden_sizes": [32, 32]}


def batch(n: int = 64, seed: int = 0, terminated: torch.Tensor | None = None) -> TensorDict:
    g = torch.Generator().manual_seed(seed)
    term = torch.zeros(n, 1, dtype=torch.bool) if terminated is None else terminated
    return TensorDict(
        {
            "observation": torch.randn(n, 4, generator=g),
            "action": torch.rand(n, 4, generator=g) * 2 - 1,
            ("next", "observation"): torch.randn(n, 4, generator=g),
            ("next", "reward"): -torch.rand(n, 1, generator=g),
            ("next", "done"): term.clone(),
            ("next", "terminated"): term,
            ("next", "truncated"): torch.zeros(n, 1, dtype=torch.bool),
        },
        [n],
    )


def sql(n: int = 4, **kwargs) -> SQLLoss:
    torch.manual_seed(1)
    actor = make_actor(STATS, 4, **SMALL)
    loss = SQLLoss(actor, make_critics(n, STATS, 4, **SMALL), **kwargs)
    loss.make_value_estimator(gamma=0.9)
    return loss


def grads(params) -> dict:
    """Gradients of the trainable leaves (the normalisers' buffers have none)."""
    return {
        k: (None if v.grad is None else v.grad.clone())
        for k, v in params.items(True, True)
        if v.requires_grad
    }


# ------------------------------------------------------------------ TD3+BC special case
def test_defaults_are_td3bcloss_s_where_the_paper_fixes_nothing():
    ours = inspect.signature(SQLLoss).parameters
    theirs = inspect.signature(TD3BCLoss).parameters
    differ = {k for k in ours.keys() & theirs.keys() if ours[k].default != theirs[k].default}
    # SQL's own, fixed by the paper (Table 2): N = 4, alpha = 20; reduction: None in
    # TD3BCLoss means "mean", which SQLLoss names
    assert differ == {"num_qvalue_nets", "alpha", "reduction"}, differ
    assert ours["alpha"].default == 20.0 and ours["loss_function"].default == "smooth_l1"
    assert theirs["reduction"].default is None and ours["reduction"].default == "mean"


@pytest.mark.parametrize(
    "impl, loss_function", [("batched", None), ("vmap", None), ("batched", "l2"), ("vmap", "l2")]
)
def test_first_critic_with_two_equals_torchrl_td3bc(impl, loss_function):
    # with its own defaults (smooth L1) and with the paper's squared error, both ways
    torch.manual_seed(0)
    actor = make_actor(STATS, 4, **SMALL)
    critic = make_critics(1, STATS, 4, **SMALL)[0]
    spec = actor.spec["action"]
    kw = {} if loss_function is None else {"loss_function": loss_function}
    ref = TD3BCLoss(copy.deepcopy(actor), copy.deepcopy(critic), action_spec=spec, **kw)
    ours = SQLLoss(
        copy.deepcopy(actor),
        copy.deepcopy(critic),
        num_qvalue_nets=2,
        alpha=2.5,
        actor_q_aggregation="first",
        impl=impl,
        **kw,
    )
    assert ours.impl == impl
    for name in (
        "actor_network_params",
        "qvalue_network_params",
        "target_actor_network_params",
        "target_qvalue_network_params",
    ):
        getattr(ours, name).data.update_(getattr(ref, name).data)
    for loss in (ref, ours):
        loss.make_value_estimator(gamma=0.99)
    data = batch(128)
    # the target networks differ from the online ones, as they do after a few updates
    with torch.no_grad():
        for loss in (ref, ours):
            loss.target_qvalue_network_params.apply_(lambda p: p * 0.9)

    torch.manual_seed(7)
    out_ref = ref(data.clone())
    torch.manual_seed(7)
    out = ours(data.clone())
    for key in ("loss_actor", "loss_qvalue", "bc_loss", "lmbd"):
        torch.testing.assert_close(out[key], out_ref[key], msg=key)
    (out_ref["loss_actor"] + out_ref["loss_qvalue"]).backward()
    (out["loss_actor"] + out["loss_qvalue"]).backward()
    for name in ("actor_network_params", "qvalue_network_params"):
        g_ref, g = grads(getattr(ref, name)), grads(getattr(ours, name))
        assert g.keys() == g_ref.keys()
        for k in g:
            assert g[k] is not None and g[k].abs().sum() > 0, (name, k)
            torch.testing.assert_close(g[k], g_ref[k], msg=f"{name}.{k}")


# ------------------------------------------------------------------------- the target
def by_hand_q(loss: SQLLoss, params, td: TensorDict) -> torch.Tensor:
    """Each critic evaluated on its own, without vmap: shape [N, batch]."""
    out = []
    for i in range(loss.num_qvalue_nets):
        with params[i].to_module(loss.qvalue_network):
            out.append(loss.qvalue_network(td.clone())["state_action_value"].squeeze(-1))
    return torch.stack(out)


def by_hand_target_action(loss: SQLLoss, data: TensorDict) -> torch.Tensor:
    """The target actor's action at the next observations, before the smoothing noise."""
    nxt = data["next"].select("observation")
    with loss.target_actor_network_params.to_module(loss.actor_network):
        return loss.actor_network(nxt)["action"]


def by_hand_q_next(loss: SQLLoss, data: TensorDict, noise: torch.Tensor) -> torch.Tensor:
    """Eq. 5's bootstrap: min over the target critics at the smoothed target action, clamped
    to the bounds [-1, 1]."""
    nxt = data["next"].select("observation").clone()
    nxt["action"] = (by_hand_target_action(loss, data) + noise).clamp(-1, 1)
    return by_hand_q(loss, loss.target_qvalue_network_params, nxt).min(0).values


@pytest.mark.parametrize("n", [1, 3])
def test_target_is_min_over_target_critics_and_terminal_rows_take_the_reward(n):
    loss = sql(n, policy_noise=0.3, noise_clip=0.4)
    with torch.no_grad():  # targets distinct from the online critics
        loss.target_qvalue_network_params.apply_(lambda p: p + 0.05 * torch.randn_like(p))
    terminated = torch.zeros(64, 1, dtype=torch.bool)
    terminated[::3] = True
    data = batch(64, terminated=terminated)
    data["next", "truncated"][1::3] = True  # truncated rows: done but not terminated
    data["next", "done"] |= data["next", "truncated"]

    torch.manual_seed(3)
    loss.qvalue_loss(data)
    torch.manual_seed(3)
    noise = (torch.randn(64, 4) * 0.3).clamp(-0.4, 0.4)
    with torch.no_grad():
        q_next = by_hand_q_next(loss, data, noise)
        r = data["next", "reward"].squeeze(-1)
        y = torch.where(terminated.squeeze(-1), r, r + 0.9 * q_next)
        q = by_hand_q(loss, loss.qvalue_network_params, data)
    torch.testing.assert_close(data["td_error"], (q - y).abs().max(0).values)
    # terminated rows: y = r exactly; truncated rows bootstrap
    assert not torch.allclose(y[1::3], r[1::3])
    _, meta = loss.qvalue_loss(data.clone())
    assert meta["target_value"].shape == ()


@pytest.mark.parametrize("impl", ["batched", "vmap"])
def test_the_smoothed_target_action_is_clamped_to_the_bounds(impl):
    """A saturated target actor (outputs near ±1): the noise pushes past the bounds and the
    clamp (Eq. 5) is what brings the action back; the target must use the clamped one."""
    loss = sql(2, policy_noise=0.5, noise_clip=0.5, impl=impl)
    with torch.no_grad():
        loss.target_actor_network_params.apply_(lambda p: p * 30.0)
    data = batch(64)
    torch.manual_seed(5)
    loss.qvalue_loss(data)
    torch.manual_seed(5)
    noise = (torch.randn(64, 4) * 0.5).clamp(-0.5, 0.5)
    with torch.no_grad():
        raw = by_hand_target_action(loss, data) + noise
        assert (raw.abs() > 1.05).float().mean() > 0.2  # the clamp is active here
        y = data["next", "reward"].squeeze(-1) + 0.9 * by_hand_q_next(loss, data, noise)
        q = by_hand_q(loss, loss.qvalue_network_params, data)
    torch.testing.assert_close(data["td_error"], (q - y).abs().max(0).values)


@pytest.mark.parametrize("impl", ["batched", "vmap"])
@pytest.mark.parametrize("aggregation", ["mean", "min", "first"])
def test_actor_loss_is_eq_8_by_hand(impl, aggregation):
    """Eq. 8: -λ·agg_i Q_i(s, π(s)) + mean_j (π_j(s) - a_j)², λ = α / mean_batch |agg Q|
    (detached); SQL's agg is the mean over the critics (Eq. 7), not their min."""
    loss = sql(4, alpha=20.0, actor_q_aggregation=aggregation, impl=impl)
    with torch.no_grad():  # critics that disagree, so that mean, min and first differ
        for i in range(4):
            loss.qvalue_network_params[_last_layer(loss.qvalue_network_params)][i] *= 1 + i
    data = batch(64)
    value, meta = loss.actor_loss(data.clone())
    value.backward()
    want_grads = grads(loss.actor_network_params)

    hand = sql(4, alpha=20.0, actor_q_aggregation=aggregation, impl="vmap")
    hand.qvalue_network_params.data.update_(loss.qvalue_network_params.data)
    params = hand.actor_network_params
    with params.to_module(hand.actor_network):
        pi = hand.actor_network(data.select("observation").clone())["action"]
    q = by_hand_q(
        hand,
        hand.qvalue_network_params.detach(),
        data.select("observation").clone().set("action", pi),
    )
    agg = {"mean": q.mean(0), "min": q.min(0).values, "first": q[0]}[aggregation]
    assert not torch.allclose(q.mean(0), q.min(0).values)
    lmbd = 20.0 / agg.abs().mean().detach()
    bc = (pi - data["action"]).pow(2).mean(-1)
    expected = (-lmbd * agg + bc).mean()
    torch.testing.assert_close(value, expected)
    torch.testing.assert_close(meta["lmbd"], lmbd)
    torch.testing.assert_close(meta["q_policy"], agg.detach().mean())
    torch.testing.assert_close(meta["bc_loss"], bc.detach().mean())
    expected.backward()
    got_grads = grads(params)
    for k, g in want_grads.items():
        torch.testing.assert_close(g, got_grads[k], msg=k)


def test_a_model_based_batch_clones_the_logged_rows_only():
    """Model-based SQL (``"logged"`` in the batch): the behaviour-cloning term is the mean
    over the log's rows; the model rows' actions (the rollout actor's own, noisy) do not
    enter it, so changing them changes neither the term nor the actor's gradient through
    it, and the term equals cloning the logged half alone."""
    loss = sql(4, alpha=0.0)  # α = 0: the actor's loss is the cloning term alone
    data = batch(64, seed=3)
    data.set("logged", (torch.arange(64) < 24).unsqueeze(-1))  # 24 logged, 40 model rows
    value, meta = loss.actor_loss(data.clone())
    value.backward()
    want = grads(loss.actor_network_params)
    params = loss.actor_network_params
    with params.to_module(loss.actor_network):
        pi = loss.actor_network(data.select("observation").clone())["action"].detach()
    logged = data[:24]
    torch.testing.assert_close(value, (pi[:24] - logged["action"]).pow(2).mean())
    other = data.clone()
    other["action"][24:] = -other["action"][24:]  # other model actions
    for leaf in params.values(True, True):
        leaf.grad = None
    again, _ = loss.actor_loss(other)
    again.backward()
    torch.testing.assert_close(again, value)
    for k, g in grads(params).items():
        torch.testing.assert_close(g, want[k], msg=k)


# ------------------------------------------------------------------- gradient routing
def test_critic_loss_trains_every_critic_slice_and_not_the_actor():
    loss = sql(4)
    value, _ = loss.qvalue_loss(batch())
    value.backward()
    for k, g in grads(loss.qvalue_network_params).items():
        assert g is not None, k
        per_slice = g.flatten(1).abs().sum(1)
        assert (per_slice > 0).all(), (k, per_slice)
    assert all(g is None or not g.any() for g in grads(loss.actor_network_params).values())


def test_actor_loss_trains_the_actor_only():
    loss = sql(4)
    value, _ = loss.actor_loss(batch())
    value.backward()
    assert all(g is not None and g.any() for g in grads(loss.actor_network_params).values())
    assert all(g is None or not g.any() for g in grads(loss.qvalue_network_params).values())


def _last_layer(params):
    """The key of the critics' output-layer weight (shape [N, 1, hidden])."""
    keys = [k for k, v in params.items(True, True) if v.ndim == 3 and v.shape[1] == 1]
    assert len(keys) == 1
    return keys[0]


@pytest.mark.parametrize("aggregation, moved_by", [("mean", [0, 1, 2, 3]), ("first", [0])])
def test_actor_objective_covers_all_critics(aggregation, moved_by):
    data = batch()
    base = sql(4, actor_q_aggregation=aggregation)
    key = _last_layer(base.qvalue_network_params)

    def actor_grad_and_q(k: int | None):
        loss = sql(4, actor_q_aggregation=aggregation)
        if k is not None:
            with torch.no_grad():
                loss.qvalue_network_params[key][k] *= 3.0  # critic k's output, raised
        value, meta = loss.actor_loss(data.clone())
        value.backward()
        g = torch.cat([v.flatten() for v in grads(loss.actor_network_params).values()])
        return g, meta["q_policy"]

    g0, q0 = actor_grad_and_q(None)
    for k in range(4):
        g, q = actor_grad_and_q(k)
        changed = not torch.allclose(g, g0) and not torch.isclose(q, q0)
        assert changed == (k in moved_by), (aggregation, k)


@pytest.mark.parametrize("n", [1, 2, 4, 10])
def test_any_ensemble_size(n):
    loss = sql(n)
    out = loss(batch())
    (out["loss_actor"] + out["loss_qvalue"]).backward()
    assert loss.qvalue_network_params[_last_layer(loss.qvalue_network_params)].shape[0] == n
    for key in loss.out_keys:
        assert torch.isfinite(out[key]), key
    assert (out["q_data_spread"] == 0) == (n == 1)


def test_single_critic_module_is_replicated_with_different_weights():
    torch.manual_seed(0)
    loss = SQLLoss(make_actor(STATS, 4, **SMALL), make_critics(1, STATS, 4, **SMALL)[0])
    w = loss.qvalue_network_params[_last_layer(loss.qvalue_network_params)]
    assert w.shape[0] == 4 and not torch.allclose(w[0], w[1])


def test_prioritized_weights_and_reduction_none():
    weighted, per_sample = sql(2), sql(2, reduction="none")
    data = batch()
    data["priority_weight"] = torch.zeros(64)
    data["priority_weight"][:8] = 2.0
    torch.manual_seed(0)
    value, _ = weighted.qvalue_loss(data)
    torch.manual_seed(0)
    each, _ = per_sample.qvalue_loss(batch())
    assert each.shape == (64,)
    # TorchRL's weighted mean: sum(w * loss) / sum(w), here the mean of the first 8
    torch.testing.assert_close(value, each[:8].mean())
    actor_each, _ = per_sample.actor_loss(batch())
    assert actor_each.shape == (64,)


# ------------------------------------------------------------------------- bad input
@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"num_qvalue_nets": 0}, "num_qvalue_nets"),
        ({"alpha": -1.0}, "alpha"),
        ({"noise_clip": -0.1}, "noise_clip"),
        ({"policy_noise": float("nan")}, "policy_noise"),
        ({"actor_q_aggregation": "max"}, "actor_q_aggregation"),
        ({"loss_function": "huber"}, "loss_function"),
    ],
)
def test_bad_options_are_rejected_at_construction(kwargs, match):
    with pytest.raises(ValueError, match=match):
        SQLLoss(make_actor(STATS, 4, **SMALL), make_critics(1, STATS, 4, **SMALL)[0], **kwargs)


def test_critic_must_read_observation_and_action():
    actor = make_actor(STATS, 4, **SMALL)
    obs_only = ValueOperator(
        nn.Linear(4, 1), in_keys=["observation"], out_keys=["state_action_value"]
    )
    with pytest.raises(ValueError, match="must read \\(observation, action\\)"):
        SQLLoss(actor, obs_only)
    wrong_out = make_critics(1, STATS, 4, **SMALL)[0]
    wrong_out.out_keys = ["q"]
    with pytest.raises(ValueError, match="must write 'state_action_value'"):
        SQLLoss(actor, wrong_out)
    with pytest.raises(ValueError, match="2 critics were given"):
        SQLLoss(actor, make_critics(2, STATS, 4, **SMALL), num_qvalue_nets=4)


def test_actor_needs_a_bounded_action():
    critic = make_critics(1, STATS, 4, **SMALL)[0]
    unbounded = Actor(nn.Linear(4, 4), spec=Unbounded(shape=(4,)))
    with pytest.raises(ValueError, match="needs a bounded action"):
        SQLLoss(unbounded, critic)
    with pytest.raises(ValueError, match="needs a bounded action"):
        SQLLoss(Actor(nn.Linear(4, 4)), critic)
    # an explicit bound makes it usable
    SQLLoss(unbounded, critic, action_spec=Bounded(-torch.ones(4), torch.ones(4), (4,)))
    SQLLoss(unbounded, critic, bounds=(-1.0, 1.0))


# ------------------------------------------------------------- baselines, on a toy task
def toy_data(n: int = 4096, seed: int = 0) -> tuple[TensorDict, torch.Tensor]:
    """Logged actions scatter around a known best action; the reward says how close."""
    g = torch.Generator().manual_seed(seed)
    obs = torch.randn(n, 4, generator=g)
    best = 0.6 * torch.tanh(obs[:, [1, 2, 3, 0]])
    action = (best + 0.3 * torch.randn(n, 4, generator=g)).clamp(-1, 1)
    reward = -(action - best).abs().mean(-1, keepdim=True)
    td = TensorDict(
        {
            "observation": obs,
            "action": action,
            ("next", "observation"): torch.randn(n, 4, generator=g),
            ("next", "reward"): reward,
            ("next", "done"): torch.zeros(n, 1, dtype=torch.bool),
            ("next", "terminated"): torch.zeros(n, 1, dtype=torch.bool),
            ("next", "truncated"): torch.zeros(n, 1, dtype=torch.bool),
        },
        [n],
    )
    return td, best


def algo_config(name: str) -> dict:
    cfg = algo_defaults(name)
    cfg["networks"] = {"hidden_sizes": [64, 64], "activation": "relu"}
    cfg["gamma"] = 0.5
    return cfg


def policy_error(loss, obs: torch.Tensor, best: torch.Tensor) -> float:
    actor = loss.get_stateful_net("actor_network")
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        action = actor(TensorDict({"observation": obs}, [len(obs)]))["action"]
    return float((action - best).abs().mean())


@pytest.mark.parametrize("name", ["sql", "td3bc", "cql", "iql", "bc"])
def test_baseline_learns_the_known_best_action(name):
    torch.manual_seed(0)
    data, best = toy_data()
    cfg = algo_config(name)
    loss = make_loss(cfg, STATS, 4)
    updater = make_updater(loss, cfg)
    g = torch.Generator().manual_seed(1)
    # the objective of the group that does the fitting: the critics', or the actor's for BC
    main = next(g for g in updater.groups if g.name == ("actor" if name == "bc" else "critic"))
    err0 = policy_error(loss, data["observation"][:512], best[:512])
    history = []
    for _ in range(600):
        idx = torch.randint(0, len(data), (256,), generator=g)
        out = updater.update(data[idx])
        history.append(sum(float(out[t]) for t in main.terms))
    err = policy_error(loss, data["observation"][:512], best[:512])
    # the logged actions lie 0.24 from the best on average (0.33 for the untrained actor);
    # every method ends nearer the best action than a copy of a logged action would be
    assert err < 0.5 * err0 and err < 0.15, (name, err0, err)
    first, last = sum(history[:20]) / 20, sum(history[-20:]) / 20
    assert last < first, (name, first, last)


# --------------------------------------------------------------------------- recipes
def test_every_loss_term_trains_only_its_own_group():
    """Summing the groups' terms into one backward is sound: no term leaks elsewhere."""
    data, _ = toy_data(256)
    for name in RECIPES:
        cfg = algo_config(name)
        loss = make_loss(cfg, STATS, 4)
        updater = make_updater(loss, cfg)
        for group in updater.groups:
            for term in group.terms:
                loss.zero_grad(set_to_none=True)
                out = loss(data.clone())
                out[term].backward()
                for other in updater.groups:
                    touched = any(
                        p.grad is not None and p.grad.any() for p in updater._params[other.name]
                    )
                    assert touched == (other is group), (name, term, other.name)


def test_policy_delay_runs_actor_and_targets_every_second_update():
    cfg = algo_config("sql")
    loss = make_loss(cfg, STATS, 4)
    updater = make_updater(loss, cfg)
    data, _ = toy_data(256)
    actor0 = loss.actor_network_params.clone()
    target0 = loss.target_qvalue_network_params.clone()
    out = updater.update(data)
    assert "loss_actor" not in out.keys()
    assert (loss.actor_network_params == actor0).all()
    assert (loss.target_qvalue_network_params == target0).all()
    out = updater.update(data)
    assert "loss_actor" in out.keys()
    assert not (loss.actor_network_params == actor0).all()
    assert not (loss.target_qvalue_network_params == target0).all()


def test_sql_config_is_the_papers_table_2():
    # algo=sql as it composes: the loss's settings from sql.yaml, the rest the code's defaults
    cfg = algo_config("sql")
    raw = OmegaConf.create(algo_defaults("sql"))
    assert raw.networks.hidden_sizes == [256, 256]
    assert raw.optim.actor_lr == raw.optim.critic_lr == 3e-4
    assert (raw.gamma, raw.batch_size, raw.tau) == (0.99, 256, 0.005)
    assert (raw.loss.num_qvalue_nets, raw.loss.alpha, raw.loss.policy_noise) == (4, 20.0, 0.2)
    assert raw.loss.actor_q_aggregation == "mean"
    assert cfg["policy_delay"] == 2


@pytest.mark.parametrize(
    "change, match",
    [
        ({"gamma": 1.0}, "algo.gamma"),
        ({"policy_delay": 0}, "algo.policy_delay"),
        ({"optim": {"actor_lr": -1.0}}, "algo.optim.actor_lr"),
        ({"optim": {"actorlr": 1e-3}}, "algo.optim: unknown"),
        ({"networks": {"hidden_sizes": []}}, "algo.networks.hidden_sizes"),
        ({"networks": {"activation": "gelu2"}}, "algo.networks.activation"),
        ({"loss": {"_target_": "flatness.objectives.SQLLoss", "alpha": -2.0}}, "algo.loss.*alpha"),
        ({"loss": {"_target_": "flatness.objectives.SQLLoss", "alpah": 2.0}}, "algo.loss.*alpah"),
        ({"loss": {"_target_": "torch.nn.Linear"}}, "not one of the supported losses"),
        ({"loss": {"_target_": "flatness.nothing.Here"}}, "cannot import"),
        ({"lr": 3e-4}, "algo: unknown key"),
        ({"loss": {"alpha": 2.0}}, "algo.loss must be a mapping with a _target_"),
    ],
)
def test_bad_algo_config_names_the_key(change, match):
    cfg = {**algo_config("sql"), **change}
    with pytest.raises(ConfigError, match=match):
        make_updater(make_loss(cfg, STATS, 4), cfg)


# ------------------------------------------------------------ on the simulated mill
def test_updates_on_the_mill_dataset_and_the_policy_stays_in_the_mills_range(tmp_path):
    cfg = compose_config(
        "data.num_coils=6",
        "data.coil_length=80",
        "algo=sql",
        "algo.networks.hidden_sizes=[32,32]",
        "algo.batch_size=64",
        cache_dir=tmp_path / "cache",
    )
    path, meta, _ = build(cfg)
    torch.manual_seed(0)
    rb = make_replay_buffer(path, "train", cfg.algo.batch_size, seed=0, scale_actions=True)
    loss = make_loss(cfg.algo, meta["normalisation"]["observation"], 4)
    updater = make_updater(loss, cfg.algo)
    for _ in range(20):
        out = updater.update(rb.sample())
    assert all(torch.isfinite(v) for v in out.values())
    assert out["target_value"] < -0.5  # rewards are -mean |flatness|, about -1.3 under PI

    action = meta["normalisation"]["action"]
    low, high = torch.tensor(action["low"]), torch.tensor(action["high"])
    policy = physical_policy(loss.get_stateful_net("actor_network"), low, high)
    obs = torch.randn(1000, 4) * 100  # far outside anything logged
    with torch.no_grad():
        act = policy(TensorDict({"observation": obs}, [1000]))["action"]
    assert ((act >= low) & (act <= high)).all()
    assert act[:, 0].min() > 7000  # rolling force in kN: physical units come out


def test_unknown_algo_name():
    with pytest.raises(ConfigError, match="algo 'sqll' is not shipped; choose one of"):
        algo_defaults("sqll")
    with pytest.raises(ConfigError, match="algo must be a mapping as in flatness/conf/algo/"):
        make_loss("sql", STATS, 4)  # no YAML is read below the commands


def test_loop_instead_of_vmap_and_keyword_call_give_the_same_losses():
    data = batch()
    vmapped, looped = sql(3, impl="vmap"), sql(3, impl="vmap", deactivate_vmap=True)
    torch.manual_seed(0)
    a = vmapped(data.clone())
    torch.manual_seed(0)
    b = looped(data.clone())
    for key in ("loss_actor", "loss_qvalue", "q_policy_spread"):
        torch.testing.assert_close(a[key], b[key])
    # TorchRL's tensordict-free call: keyword tensors in, the out_keys' tensors out
    torch.manual_seed(0)
    loss_actor, loss_qvalue, *_ = vmapped(
        observation=data["observation"],
        action=data["action"],
        next_observation=data["next", "observation"],
        next_reward=data["next", "reward"],
        next_done=data["next", "done"],
        next_terminated=data["next", "terminated"],
    )
    torch.testing.assert_close(loss_qvalue, a["loss_qvalue"])
    torch.testing.assert_close(loss_actor, a["loss_actor"])
