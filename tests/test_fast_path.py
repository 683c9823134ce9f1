"""The fast training step: batched critics, fused optimiser and target update, replay buffer.

Each piece is checked against the reference it replaces (TorchRL's vmap over the critic
module, torch's default Adam, TorchRL's SoftUpdate, TorchRL's replay buffer): same losses,
same gradients, same parameters, same batches.
"""

from __future__ import annotations

import copy

import pytest
import torch
from tensordict import TensorDict
from torch import nn
from torchrl.data import (
    PrioritizedSampler,
    RandomSampler,
    SamplerWithoutReplacement,
    SliceSampler,
    TensorDictReplayBuffer,
    TensorStorage,
)
from torchrl.envs.transforms import ActionScaling
from torchrl.modules import MLP, ValueOperator
from torchrl.objectives import SoftUpdate

from flatness.data.replay import GatherStorage, action_scaling, make_replay_buffer
from flatness.models import make_actor, make_critics, plan_of, run_plan
from flatness.models.networks import Normalize, QValueNet
from flatness.objectives import NonFiniteError, SQLLoss, make_loss, make_updater
from flatness.objectives.updater import ForeachSoftUpdate

STATS = {"mean": [0.5, -1.0, 2.0, 0.0], "std": [1.5, 0.5, 2.0, 1.0]}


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
                )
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
            torch.testing.assert_close(g_fast[k], g_ref[k], msg=f"{name}.{k}", rtol=1e-4, atol=1e-6)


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
    algo = {
        "name": "sql",
        "networks": {"hidden_sizes": [32, 32]},
        "loss": {"_target_": "flatness.objectives.SQLLoss", "num_qvalue_nets": 3},
    }
    runs = []
    for fused, impl in ((True, "batched"), (False, "vmap")):
        cfg = {**algo, "optim": {"fused": fused}, "loss": {**algo["loss"], "impl": impl}}
        torch.manual_seed(0)
        updater = make_updater(make_loss(cfg, STATS, 4), cfg)
        assert updater.optimizers["critic"].defaults["fused"] is fused
        torch.manual_seed(1)
        for i in range(6):
            updater.update(batch(64, seed=i))
        runs.append(updater.loss)
    for name in (
        "actor_network_params",
        "qvalue_network_params",
        "target_actor_network_params",
        "target_qvalue_network_params",
    ):
        for k, v in getattr(runs[1], name).items(True, True):
            torch.testing.assert_close(
                getattr(runs[0], name).get(k), v, msg=f"{name}.{k}", rtol=1e-4, atol=1e-6
            )


def replay_data(tmp_path, n: int = 3000, coil: int = 100):
    """``bench_replay``'s synthetic dataset (coils of ``coil`` steps), memory-mapped."""
    from benchmarks.speed.bench_replay import dataset

    td, meta = dataset(n, coil=coil)
    td.memmap(tmp_path / "td")
    return TensorDict.load_memmap(tmp_path / "td"), meta


def plain_buffer(data, split: str, batch_size: int, generator, sampler=None, scale=True):
    """TorchRL's buffer as documented: TensorStorage, a sampler and ActionScaling."""
    td, meta = data
    start, stop = meta["split_ranges"][split]
    low, high = (torch.tensor(meta["normalisation"]["action"][k]) for k in ("low", "high"))
    transform = None
    if scale:
        transform = ActionScaling(
            in_keys_inv=[], in_keys=["action"], loc=(high + low) / 2, scale=(high - low) / 2
        )
    return TensorDictReplayBuffer(
        storage=TensorStorage(td[start:stop]),
        sampler=RandomSampler() if sampler is None else sampler,
        batch_size=batch_size,
        generator=generator,
        transform=transform,
    )


def assert_same_batches(a: TensorDict, b: TensorDict) -> None:
    assert set(a.keys(True, True)) == set(b.keys(True, True))
    for key in a.keys(True, True):
        assert a[key].dtype == b[key].dtype and torch.equal(a[key], b[key]), key


@pytest.mark.parametrize(
    ("in_memory", "split", "scale"),
    [(True, "train", True), (False, "train", True), (True, "val", True), (False, "test", False)],
)
def test_the_buffer_draws_the_batches_of_torchrls_plain_buffer(tmp_path, in_memory, split, scale):
    data = replay_data(tmp_path)
    g, g_ref = torch.Generator().manual_seed(4), torch.Generator().manual_seed(4)
    rb = make_replay_buffer(data, split, 32, generator=g, in_memory=in_memory, scale_actions=scale)
    ref = plain_buffer(data, split, 32, g_ref, scale=scale)
    assert isinstance(rb.storage, GatherStorage) and isinstance(rb.storage, TensorStorage)
    assert rb.storage.packed is in_memory and isinstance(rb.sampler, RandomSampler)
    start, stop = data[1]["split_ranges"][split]
    assert len(rb) == len(ref) == stop - start > 0
    for _ in range(3):
        a, b = rb.sample(), ref.sample()
        assert_same_batches(a, b)
        assert torch.equal(g.get_state(), g_ref.get_state())
    stored = ref.storage[b["index"]]["action"]  # physical units, untouched
    assert stored[:, 0].min() > 7000
    if scale:
        assert a["action"].abs().max() <= 1 and not torch.equal(a["action"], stored)


def test_the_buffer_gives_the_old_index_samplers_batches_bit_for_bit(tmp_path):
    from benchmarks.speed.bench_replay import OldIndexSampler

    data = replay_data(tmp_path)
    g, g_old = torch.Generator().manual_seed(7), torch.Generator().manual_seed(7)
    rb = make_replay_buffer(data, "train", 64, generator=g, in_memory=True, scale_actions=True)
    old = OldIndexSampler(data, "train", 64, g_old, in_memory=True, scale_actions=True)
    for _ in range(3):
        a, b = rb.sample(), old.sample()
        assert set(a.keys(True, True)) - set(b.keys(True, True)) == {"index"}
        assert_same_batches(a.exclude("index"), b)
        assert torch.equal(g.get_state(), g_old.get_state())
    # a checkpoint saves the generator's state; restoring it replays the same batches
    state = g.get_state()
    after = [rb.sample() for _ in range(2)]
    g.set_state(state)
    for batch in after:
        assert_same_batches(rb.sample(), batch)


@pytest.mark.parametrize("in_memory", [True, False])
def test_a_slice_sampler_over_coils_can_be_swapped_in(tmp_path, in_memory):
    data = replay_data(tmp_path)
    meta = data[1]

    def sampler():
        return SliceSampler(slice_len=10, traj_key="coil_id", cache_values=True)

    g, g_ref = torch.Generator().manual_seed(1), torch.Generator().manual_seed(1)
    rb = make_replay_buffer(
        data, "val", 40, generator=g, in_memory=in_memory, scale_actions=True, sampler=sampler()
    )
    ref = plain_buffer(data, "val", 40, g_ref, sampler=sampler())
    start, stop = meta["split_ranges"]["val"]
    val_coils = data[0]["coil_id"][start:stop].unique()
    for _ in range(3):
        a, b = rb.sample(), ref.sample()
        assert_same_batches(a, b)
        slices = a.reshape(4, 10)  # 4 slices of 10 consecutive steps of one coil each
        assert (slices["coil_id"] == slices["coil_id"][:, :1]).all()
        assert (slices["step"].diff(dim=1) == 1).all()
        assert torch.isin(slices["coil_id"], val_coils).all()
        assert a["action"].abs().max() <= 1


def test_other_samplers_can_be_swapped_in(tmp_path):
    data = replay_data(tmp_path)
    n = data[1]["split_ranges"]["train"][1]
    rb = make_replay_buffer(
        data, "train", 100, seed=0, in_memory=True, sampler=SamplerWithoutReplacement()
    )
    seen = torch.cat([rb.sample()["index"] for _ in range(n // 100)])
    assert torch.equal(seen.sort().values, torch.arange(n))  # each transition once an epoch
    try:
        prioritized = PrioritizedSampler(max_capacity=n, alpha=1.0, beta=1.0)
    except RuntimeError as err:  # torchrl's C++ sum trees could not be loaded
        pytest.skip(f"PrioritizedSampler is not available in this install: {err}")
    rb = make_replay_buffer(
        data,
        "train",
        64,
        seed=0,
        in_memory=True,
        scale_actions=True,
        sampler=prioritized,
        priority_key="td_error",
    )
    batch = rb.sample()
    assert "priority_weight" in batch.keys() and batch["action"].abs().max() <= 1
    priority = torch.full((n,), 1e-8)
    priority[:10] = 1.0
    rb.update_priority(torch.arange(n), priority)
    batch = rb.sample()
    assert (batch["index"] < 10).float().mean() > 0.9
    batch["td_error"] = torch.rand(64)
    rb.update_tensordict_priority(batch)


def test_the_storage_reads_and_writes_like_a_tensor_storage(tmp_path):
    data = replay_data(tmp_path, n=400)
    td, meta = data
    rb = make_replay_buffer(data, "train", 8, seed=0, in_memory=True, scale_actions=True)
    storage, view = rb.storage, td[: meta["split_ranges"]["train"][1]]
    scale = action_scaling(meta)
    for index in (5, slice(10, 20), torch.tensor([3, 1, 4]), (torch.tensor([3, 1, 4]),)):
        got, want = storage[index], view[index]
        assert torch.equal(got["action"], (want["action"] - scale.loc) / scale.scale)
        assert torch.equal(got["observation"], want["observation"])
    # writes take the scaled actions back to the stored units, into the packed blocks
    batch = rb.sample()
    batch["observation"] += 1.0
    storage.set(batch["index"], batch.exclude("index"), set_cursor=False)
    again = storage[batch["index"]]
    assert torch.equal(again["observation"], batch["observation"])
    torch.testing.assert_close(again["action"], batch["action"])
    assert view["action"][:, 0].min() > 7000  # the dataset itself was copied, not written
    # a state dict loaded into a fresh storage reads back the same rows
    fresh = GatherStorage(
        view.clone().zero_(), pack=True, action_loc=scale.loc, action_scale=scale.scale
    )
    fresh.load_state_dict(storage.state_dict())
    assert_same_batches(fresh[batch["index"]], again)


def test_the_replay_benchmark_runs(capsys):
    from benchmarks.speed import bench_replay

    medians = bench_replay.main(["--tiny"])
    out = capsys.readouterr().out
    assert "(b) - (a)" in out and len(medians) == 5 and all(us > 0 for us in medians.values())


def test_the_speed_benchmark_runs(capsys):
    from benchmarks.speed import bench_losses

    medians = bench_losses.main(["--tiny", "--no-d3rlpy"])
    out = capsys.readouterr().out
    assert "GEMM rate" in out and "fast   SQLLoss N=4" in out
    assert all(rate > 0 for rate in medians.values()) and len(medians) == 6


# ------------------------------------------------------------------ numerical failure
def _sql_updater(on_nonfinite: str):
    algo = {
        "name": "sql",
        "networks": {"hidden_sizes": [16, 16]},
        "loss": {
            "_target_": "flatness.objectives.SQLLoss",
            "num_qvalue_nets": 2,
            "loss_function": "l2",
        },
    }
    torch.manual_seed(0)
    return make_updater(make_loss(algo, STATS, 4), algo, on_nonfinite=on_nonfinite)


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
    assert out is None and updater.skipped == 1 and updater.steps == 1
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
