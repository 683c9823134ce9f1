"""Training-step speed of SQL against TorchRL and d3rlpy, with the machine's GEMM roofline.

    python -m benchmarks.speed.bench_losses [--updates 300] [--rounds 5] [--transitions 1000000]
    python -m benchmarks.speed.bench_losses --threads 1   # as one job of a 2-job local sweep
    python -m benchmarks.speed.bench_losses --tiny        # a few updates of small nets (the tests)

One update as a trainer runs it: sample a batch of 256 from ``--transitions`` stored
transitions (actions scaled to [-1, 1]), a critic step every update, an actor step and a
soft target update every 2nd; 256x256 networks, observation and action dim 4.

Configurations (all in one process, timed in interleaved rounds so that the noise of a
shared machine hits them alike; the median of the rounds is printed):

* ``stock``: what one writes with TorchRL's building blocks as documented: the loss's
  ``vmap`` over the critics, ``torch.optim.Adam`` with its defaults, TorchRL's
  ``SoftUpdate`` and ``TensorDictReplayBuffer``. TorchRL's ``TD3BCLoss`` (N = 2), the
  straightforward ``TD3BCLoss`` subclass whose actor maximises the mean of the N critics
  (SQL's actor, N = 4), and this project's ``SQLLoss`` on its reference path
  (``impl="vmap"``).
* ``fast``: this project's training step as ``flatness-train`` runs it: ``SQLLoss`` with
  ``impl="batched"`` (critics evaluated from their stacked weights with batched matrix
  products), fused Adam, one fused target update, the trainer's replay buffer
  (:func:`flatness.data.replay.make_replay_buffer` with ``in_memory=True``: TorchRL's
  buffer and ``RandomSampler`` over a packed ``GatherStorage``); N = 2, 4, 10.
* d3rlpy's ``TD3PlusBC`` with 2 and 4 critics, when d3rlpy is installed
  (``pip install -e ".[bench]"``), with its own replay buffer and update.

The roofline: the machine's single-precision GEMM rate is measured on the update's own
product shapes (N stacked 256x256 by 256x256 products); a configuration's floating-point
work per update (:func:`flops_per_update`: every matrix product of the forward and backward
passes, all N critics in every pass) divided by that rate is the fastest an update can be,
and ``roofline`` is that time over the measured time.
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Callable

import numpy as np
import torch
from tensordict import TensorDict
from torchrl.data import RandomSampler, TensorDictReplayBuffer, TensorStorage
from torchrl.objectives import TD3BCLoss

from flatness.data.replay import action_scaling, make_replay_buffer, split_view
from flatness.objectives import make_loss, make_updater

STATS = {"mean": [0.0] * 4, "std": [1.0] * 4}
LOW, HIGH = [7056.0, 65.0, 77.0, -0.01], [7448.0, 104.0, 180.0, 0.18]


class MeanActorTD3BCLoss(TD3BCLoss):
    """The straightforward way to SQL in TorchRL: ``TD3BCLoss`` whose actor maximises the
    mean of the N critics instead of the first (everything else TorchRL's)."""

    def actor_loss(self, tensordict):
        actor_td = tensordict.select(*self.actor_network.in_keys, strict=False)
        with self.actor_network_params.to_module(self.actor_network, preserve_module_state=False):
            actor_td = self.actor_network(actor_td)
        critic_td = actor_td.select(*self.qvalue_network.in_keys, strict=False)
        critic_td = critic_td.expand(self.num_qvalue_nets, *actor_td.batch_size)
        q = self._vmap_qvalue_network00(critic_td, self._cached_detach_qvalue_network_params)
        q = q.get(self.tensor_keys.state_action_value).squeeze(-1).mean(0)
        bc = torch.nn.functional.mse_loss(
            actor_td.get(self.tensor_keys.action), tensordict.get(self.tensor_keys.action)
        )
        lmbd = self.alpha / q.abs().mean().detach()
        return (-lmbd * q + bc).mean(), {"bc_loss": bc.detach(), "lmbd": lmbd}


def dataset(n: int) -> tuple[TensorDict, dict]:
    g = torch.Generator().manual_seed(0)
    low, high = torch.tensor(LOW), torch.tensor(HIGH)
    td = TensorDict(
        {
            "observation": torch.randn(n, 4, generator=g),
            "action": low + torch.rand(n, 4, generator=g) * (high - low),
            ("next", "observation"): torch.randn(n, 4, generator=g),
            ("next", "reward"): -torch.rand(n, 1, generator=g),
            ("next", "done"): torch.zeros(n, 1, dtype=torch.bool),
            ("next", "terminated"): torch.zeros(n, 1, dtype=torch.bool),
            ("next", "truncated"): torch.zeros(n, 1, dtype=torch.bool),
        },
        [n],
    )
    meta = {
        "split_ranges": {"train": [0, n], "val": [n, n], "test": [n, n]},
        "normalisation": {"action": {"low": LOW, "high": HIGH}},
    }
    return td, meta


def algo(target: str, n: int, hidden: int, fused: bool, **loss) -> dict:
    return {
        "name": target.rsplit(".", 1)[-1],
        "loss": {"_target_": target, "num_qvalue_nets": n, "loss_function": "l2", **loss},
        "networks": {"hidden_sizes": [hidden, hidden], "activation": "relu"},
        "optim": {"fused": fused},
        "policy_delay": 2,
        "batch_size": 256,
    }


def flops_per_update(n: int, hidden: int, batch: int = 256, delay: int = 2) -> float:
    """Multiply-adds x 2 of one update: N critics and one actor of 2 hidden layers.

    Critic step: target actor and N target critics forward, N critics forward and backward
    (weight and input gradients). Actor step, every ``delay``-th: actor forward, N critics
    forward and backward to the action, actor backward.
    """
    obs = act = 4
    critic = 2 * ((obs + act) * hidden + hidden * hidden + hidden)
    actor = 2 * (obs * hidden + hidden * hidden + hidden * act)
    critic_step = actor + n * critic + 3 * n * critic
    actor_step = actor + 2 * n * critic + 2 * actor
    return batch * (critic_step + actor_step / delay)


def gemm_rate(n: int, hidden: int, seconds: float = 1.0) -> float:
    """FLOP/s of N stacked ``[256, hidden] @ [hidden, hidden]`` products, best of 5 runs."""
    x, w = torch.randn(n, 256, hidden), torch.randn(n, hidden, hidden)
    per = 2.0 * n * 256 * hidden * hidden
    reps = max(3, int(seconds * 1e11 / per / 5))
    best = 0.0
    for _ in range(5):
        torch.bmm(x, w)
        t0 = time.perf_counter()
        for _ in range(reps):
            torch.bmm(x, w)
        best = max(best, per * reps / (time.perf_counter() - t0))
    return best


def torch_step(cfg: dict, data: tuple, fast: bool) -> Callable[[], object]:
    updater = make_updater(make_loss(cfg, STATS, 4), cfg)
    if fast:  # as flatness-train samples (train.in_memory=true)
        sampler = make_replay_buffer(data, "train", 256, seed=0, scale_actions=True, in_memory=True)
    else:  # TorchRL's buffer as documented: TensorStorage, RandomSampler, ActionScaling
        td, meta = data
        sampler = TensorDictReplayBuffer(
            storage=TensorStorage(split_view(td, meta, "train")),
            sampler=RandomSampler(),
            batch_size=256,
            generator=torch.Generator().manual_seed(0),
            transform=action_scaling(meta),
        )
    return lambda: updater.update(sampler.sample())


def d3rlpy_step(n_critics: int, hidden: int, data: tuple) -> Callable[[], object] | None:
    try:
        import d3rlpy
    except ImportError:
        return None
    td, _ = data
    size = td.batch_size[0]
    timeouts = np.zeros(size, dtype=np.float32)
    timeouts[999::1000] = 1.0  # 1000-step episodes, truncated (as the coils)
    dataset = d3rlpy.dataset.MDPDataset(
        observations=td["observation"].numpy(),
        actions=(
            2 * (td["action"] - torch.tensor(LOW)) / (torch.tensor(HIGH) - torch.tensor(LOW)) - 1
        ).numpy(),
        rewards=td["next", "reward"].numpy(),
        terminals=np.zeros(size, dtype=np.float32),
        timeouts=timeouts,
    )
    encoder = d3rlpy.models.VectorEncoderFactory(hidden_units=[hidden, hidden])
    algo = d3rlpy.algos.TD3PlusBCConfig(
        batch_size=256,
        n_critics=n_critics,
        update_actor_interval=2,
        actor_encoder_factory=encoder,
        critic_encoder_factory=encoder,
    ).create(device="cpu:0")
    algo.build_with_dataset(dataset)
    return lambda: algo.update(dataset.sample_transition_batch(256))


def main(argv: list[str] | None = None) -> dict[str, float]:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--updates", type=int, default=300, help="timed updates per round")
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--transitions", type=int, default=1_000_000)
    ap.add_argument("--hidden", type=int, default=256)
    ap.add_argument(
        "--threads",
        type=int,
        default=0,
        help="torch threads (0: torch's default); 1 is what each job of a "
        "2-job local sweep gets with OMP_NUM_THREADS=1",
    )
    ap.add_argument("--no-d3rlpy", action="store_true", help="skip d3rlpy even if installed")
    ap.add_argument("--tiny", action="store_true", help="a smoke run: 32-wide nets, 3 updates")
    args = ap.parse_args(argv)
    if args.tiny:
        args.updates, args.rounds, args.transitions, args.hidden = 3, 1, 2000, 32
    if args.threads:
        torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    data = dataset(args.transitions)
    h = args.hidden
    sql, td3bc = "flatness.objectives.SQLLoss", "torchrl.objectives.TD3BCLoss"
    mean_td3bc = f"{__name__}.MeanActorTD3BCLoss"
    configs: dict[str, tuple[int, Callable | None]] = {
        "stock  TorchRL TD3BCLoss N=2": (2, torch_step(algo(td3bc, 2, h, False), data, False)),
        "stock  TD3BCLoss + mean actor N=4": (
            4,
            torch_step(algo(mean_td3bc, 4, h, False, alpha=20.0), data, False),
        ),
        "stock  SQLLoss impl=vmap N=4": (
            4,
            torch_step(algo(sql, 4, h, False, alpha=20.0, impl="vmap"), data, False),
        ),
    }
    for n in (2, 4, 10):
        cfg = algo(sql, n, h, True, alpha=20.0, impl="batched")
        configs[f"fast   SQLLoss N={n}"] = (n, torch_step(cfg, data, True))
    if not args.no_d3rlpy:
        for n in (2, 4):
            step = d3rlpy_step(n, h, data)
            if step is not None:
                configs[f"d3rlpy TD3PlusBC {n} critics"] = (n, step)
    for _, step in configs.values():
        for _ in range(3 if args.tiny else 20):  # warm-up
            step()
    rates: dict[str, list[float]] = {name: [] for name in configs}
    for _ in range(args.rounds):
        for name, (_, step) in configs.items():
            t0 = time.perf_counter()
            for _ in range(args.updates):
                step()
            rates[name].append(args.updates / (time.perf_counter() - t0))
    gemm = {
        n: gemm_rate(n, h, 0.05 if args.tiny else 1.0)
        for n in sorted({n for n, _ in configs.values()})
    }
    medians = {name: statistics.median(r) for name, r in rates.items()}

    print(
        f"updates/s: batch 256, {h}x{h} networks, critic every update, actor + targets every "
        f"2nd; {args.transitions:,} transitions; torch {torch.__version__}, "
        f"{torch.get_num_threads()} threads; median of {args.rounds} rounds of {args.updates}"
    )
    print(
        f"GEMM rate (N stacked 256x{h} @ {h}x{h}, fp32): "
        + ", ".join(f"N={n} {r / 1e9:.0f} GFLOP/s" for n, r in gemm.items())
    )
    ref = "stock  TD3BCLoss + mean actor N=4"
    d3 = "d3rlpy TD3PlusBC 4 critics"
    print(
        f"  {'configuration':36s} {'upd/s':>7s} {'GFLOP/upd':>9s} {'roofline':>8s} "
        f"{'x mean-actor':>12s} {'x d3rlpy-4':>10s}"
    )
    for name, med in medians.items():
        n = configs[name][0]
        flops = flops_per_update(n, h)
        roof = med * flops / gemm[n]
        vs_d3 = f"{med / medians[d3]:10.2f}" if d3 in medians else f"{'-':>10s}"
        print(
            f"  {name:36s} {med:7.1f} {flops / 1e9:9.3f} {roof:8.0%} "
            f"{med / medians[ref]:12.2f} {vs_d3}"
        )
    return medians


if __name__ == "__main__":
    main()
