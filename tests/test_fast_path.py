"""The fast training step: batched critics, fused optimiser and target update, index sampling.

Each piece is checked against the reference it replaces (TorchRL's vmap over the critic
module, torch's default Adam, TorchRL's SoftUpdate, TorchRL's replay buffer): same losses,
same gradients, same parameters, same batches.
"""

from __future__ import annotations

import copy
import sys
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict
from torch import nn
from torchrl.modules import MLP, ValueOperator
from torchrl.objectives import SoftUpdate

from flatness.data.replay import IndexSampler, make_replay_buffer
from flatness.models import make_actor, make_critics, plan_of, run_plan
from flatness.models.networks import Normalize, QValueNet
from flatness.objectives import NonFiniteError, SQLLoss, make_loss, make_updater
from flatness.objectives.recipes import ForeachSoftUpdate

STATS = {"mean": [0.5, -1.0, 2.0, 0.0], "std": [1.5, 0.5, 2.0, 1.0]}
BENCH = Path(__file__).resolve().parents[1] / "benchmarks"


def batch(n: int = 96, seed: int = 0) -> TensorDict:
    g = torch.Generator().manual_seed(seed)
    terminated = torch.zeros(n, 1, dtype=torch.bool)
    terminated[::7] = True
    return TensorDict(
        {
            "observation": torch.randn(n, 4, generator=g) * 2,
            "action": torch.rand(n, 4, generator=g) * 2 - 1,
            ("next", "observation"): torch.randn(n, 4, generator=g) * 2,
            ("next", "reward"): -torch.rand(n, 1, generator=g),
            ("next", "done"): terminated.clone(),
            ("next", "terminated"): terminated,
        },
        [n],
    )


def pair(n: int, **kwargs) -> tuple[SQLLoss, SQLLoss]:
    """The same loss twice, batched and vmap, with target networks apart from the online."""
    torch.manual_seed(1)
    actor = make_actor(STATS, 4, hidden_sizes=[48, 40])
    critics = make_critics(n, STATS, 4, hidden_sizes=[48, 40], activation="elu")
    fast = SQLLoss(copy.deepcopy(actor), copy.deepcopy(critics), impl="batched", **kwargs)
    ref = SQLLoss(copy.deepcopy(actor), copy.deepcopy(critics), impl="vmap", **kwargs)
    with torch.no_grad():
        g = torch.Generator().manual_seed(2)
        for name in ("target_actor_network_params", "target_qvalue_network_params"):
            getattr(fast, name).apply_(
                lambda p: (
                    p + 0.05 * torch.randn(p.shape, generator=g)
                    if p.is_floating_point() and p.ndim > 1
                    else p
                )  # fmt: skip
            )
            getattr(ref, name).data.update_(getattr(fast, name).data)
    for loss in (fast, ref):
        loss.make_value_estimator(gamma=0.97)
    return fast, ref


def grads(params) -> dict:
    return {k: v.grad for k, v in params.items(True, True) if v.requires_grad}


@pytest.mark.parametrize(
    ("n", "aggregation"), [(1, "mean"), (2, "first"), (4, "mean"), (4, "min"), (10, "mean")]
)
def test_batched_path_gives_the_losses_and_gradients_of_the_vmap_path(n, aggregation):
    fast, ref = pair(n, actor_q_aggregation=aggregation, policy_noise=0.3)
    assert (fast.impl, ref.impl) == ("batched", "vmap")
    data = batch()
    outs = []
    for loss in (fast, ref):
        torch.manual_seed(5)  # the same smoothing noise
        td = data.clone()
        out = loss(td)
        (out["loss_actor"] + out["loss_qvalue"]).backward()
        outs.append((out, td["td_error"]))
    (out_fast, err_fast), (out_ref, err_ref) = outs
    assert set(out_fast.keys()) == set(out_ref.keys())
    for key in out_ref.keys():
        torch.testing.assert_close(out_fast[key], out_ref[key], msg=key, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(err_fast, err_ref, rtol=1e-5, atol=1e-6)
    for name in ("actor_network_params", "qvalue_network_params"):
        g_fast, g_ref = grads(getattr(fast, name)), grads(getattr(ref, name))
        assert g_fast.keys() == g_ref.keys()
        for k in g_ref:
            assert g_ref[k] is not None and g_ref[k].abs().sum() > 0, (name, k)
            torch.testing.assert_close(g_fast[k], g_ref[k], msg=f"{name}.{k}",
                                       rtol=1e-4, atol=1e-6)  # fmt: skip


def test_plans_evaluate_the_networks_exactly():
    actor = make_actor(STATS, 4, hidden_sizes=[16, 8, 12])
    critic = make_critics(1, STATS, 4, hidden_sizes=[16], activation="tanh")[0]
    td = batch(20)
    actor_plan, critic_plan = plan_of(actor), plan_of(critic)
    assert len(actor_plan.layers) == 4 and isinstance(actor_plan.layers[-1][2], nn.Tanh)
    out = run_plan(actor_plan, TensorDict.from_module(actor), td["observation"])
    torch.testing.assert_close(out, actor(td.clone())["action"])
    q = run_plan(critic_plan, TensorDict.from_module(critic), td["observation"], td["action"])
    torch.testing.assert_close(q, critic(td.clone())["state_action_value"])


def test_a_critic_the_batched_path_cannot_read_falls_back_to_vmap_or_is_refused():
    norm = Normalize(STATS["mean"], STATS["std"])
    mlp = MLP(in_features=8, out_features=1, num_cells=[16], dropout=0.1)
    critic = ValueOperator(QValueNet(norm, mlp), in_keys=["observation", "action"])
    actor = make_actor(STATS, 4, hidden_sizes=[16])
    assert plan_of(critic) is None
    assert SQLLoss(actor, [copy.deepcopy(critic) for _ in range(2)]).impl == "vmap"
    with pytest.raises(ValueError, match="impl='batched' needs a critic built like"):
        SQLLoss(actor, [copy.deepcopy(critic) for _ in range(2)], impl="batched")
    with pytest.raises(ValueError, match="impl must be one of"):
        SQLLoss(actor, make_critics(2, STATS, 4, hidden_sizes=[16]), impl="fast")


def test_foreach_soft_update_equals_torchrl_soft_update():
    fast, ref = pair(3)
    with torch.no_grad():
        for loss in (fast, ref):  # the same online weights, targets still apart
            loss.qvalue_network_params.apply_(lambda p: p * 1.1)
            loss.actor_network_params.apply_(lambda p: p - 0.01)
    ForeachSoftUpdate(fast, tau=0.3).step()
    SoftUpdate(ref, tau=0.3).step()
    for name in ("target_actor_network_params", "target_qvalue_network_params"):
        for k, v in getattr(ref, name).items(True, True):
            torch.testing.assert_close(getattr(fast, name).get(k), v, msg=f"{name}.{k}")


def test_fused_updates_track_the_default_ones():
    algo = {"name": "sql", "networks": {"hidden_sizes": [32, 32]},
            "loss": {"_target_": "flatness.objectives.SQLLoss", "num_qvalue_nets": 3}}  # fmt: skip
    runs = []
    for fused, impl in ((True, "batched"), (False, "vmap")):
        cfg = {**algo, "optim": {"fused": fused},
               "loss": {**algo["loss"], "impl": impl}}  # fmt: skip
        torch.manual_seed(0)
        updater = make_updater(make_loss(cfg, STATS), cfg)
        assert updater.optimizers["critic"].defaults["fused"] is fused
        torch.manual_seed(1)
        for i in range(6):
            updater.update(batch(64, seed=i))
        runs.append(updater.loss)
    for name in ("actor_network_params", "qvalue_network_params",
                 "target_actor_network_params", "target_qvalue_network_params"):  # fmt: skip
        for k, v in getattr(runs[1], name).items(True, True):
            torch.testing.assert_close(getattr(runs[0], name).get(k), v, msg=f"{name}.{k}",
                                       rtol=1e-4, atol=1e-6)  # fmt: skip


def test_index_sampler_draws_the_replay_buffers_batches():
    sys.path.insert(0, str(BENCH))
    from bench_losses import dataset

    data = dataset(500)
    rb = make_replay_buffer(data, "train", 32, seed=4, scale_actions=True)
    sampler = IndexSampler(data, "train", 32, seed=4, scale_actions=True, in_memory=True)
    unpacked = IndexSampler(data, "train", 32, seed=4, scale_actions=True)
    assert len(sampler) == 500 and sampler._packed and not unpacked._packed
    for _ in range(3):
        a, b, c = rb.sample(), sampler.sample(), unpacked.sample()
        assert set(a.keys(True, True)) - set(b.keys(True, True)) == {"index"}
        assert set(b.keys(True, True)) == set(c.keys(True, True))
        for k in b.keys(True, True):
            torch.testing.assert_close(b[k], a[k], msg=str(k))
            torch.testing.assert_close(c[k], a[k], msg=str(k))
    assert b["action"].abs().max() <= 1


def test_the_speed_benchmark_runs(capsys):
    sys.path.insert(0, str(BENCH))
    import bench_losses

    medians = bench_losses.main(["--tiny", "--no-d3rlpy"])
    out = capsys.readouterr().out
    assert "GEMM rate" in out and "fast   SQLLoss N=4" in out
    assert all(rate > 0 for rate in medians.values()) and len(medians) == 6


# ------------------------------------------------------------------ numerical failure
def _sql_updater(on_nonfinite: str):
    algo = {"name": "sql", "networks": {"hidden_sizes": [16, 16]},
            "loss": {"_target_": "flatness.objectives.SQLLoss", "num_qvalue_nets": 2}}  # fmt: skip
    torch.manual_seed(0)
    return make_updater(make_loss(algo, STATS), algo, on_nonfinite=on_nonfinite)


def test_a_non_finite_loss_stops_naming_the_term_and_update_and_changes_nothing():
    updater = _sql_updater("stop")
    updater.update(batch())
    before = updater.loss.state_dict()
    bad = batch()
    bad["next", "reward"][3] = float("nan")
    with pytest.raises(NonFiniteError, match=r"loss_qvalue = nan at update 2") as info:
        updater.update(bad)
    assert info.value.update == 2 and "loss_qvalue" in info.value.terms
    after = updater.loss.state_dict()
    assert all(torch.equal(before[k], after[k]) for k in before)


def test_a_non_finite_batch_can_be_skipped_and_is_counted():
    updater = _sql_updater("skip")
    bad = batch()
    bad["observation"][0] = 1e38  # finite inputs whose squared error overflows to inf
    before = updater.loss.state_dict()
    out = updater.update(bad)
    assert "skipped" in out and updater.skipped == 1 and updater.steps == 1
    after = updater.loss.state_dict()
    assert all(torch.equal(before[k], after[k]) for k in before)
    out = updater.update(batch())  # the next good batch trains as usual
    assert "loss_qvalue" in out and torch.isfinite(out["loss_qvalue"])
    assert updater.state_dict()["skipped"] == 1


def test_a_step_that_overflows_the_parameters_stops_even_under_skip():
    updater = _sql_updater("skip")
    for opt in updater.optimizers.values():
        for group in opt.param_groups:
            group["lr"] = 1e39  # Adam's first step is about lr: finite grads, inf weights
    with pytest.raises(NonFiniteError, match="critic parameters after the optimiser step"):
        updater.update(batch())
