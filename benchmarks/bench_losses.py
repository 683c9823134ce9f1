"""Update speed of SQL (N = 2, 4, 10) against TorchRL's TD3BCLoss (N = 2), in one run.

    python benchmarks/bench_losses.py [--updates 300] [--rounds 3] [--transitions 1000000]

One update as the trainer runs it (:class:`flatness.objectives.Updater`): sample a batch of
256 from a replay buffer over ``--transitions`` stored transitions (actions scaled to
[-1, 1] on sampling), a critic step every update, an actor step and a soft target update
every 2nd; 256x256 networks, observation and action dim 4. The configurations run in
interleaved rounds (noise on a shared machine hits them alike) and the median of the rounds
is printed, with the ratio to TD3BCLoss.
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch
from tensordict import TensorDict

from flatness.data.replay import make_replay_buffer
from flatness.objectives import make_loss, make_updater

STATS = {"mean": [0.0] * 4, "std": [1.0] * 4}


def dataset(n: int) -> tuple[TensorDict, dict]:
    g = torch.Generator().manual_seed(0)
    low, high = [7056.0, 65.0, 77.0, -0.01], [7448.0, 104.0, 180.0, 0.18]
    action = torch.tensor(low) + torch.rand(n, 4, generator=g) * (
        torch.tensor(high) - torch.tensor(low)
    )
    td = TensorDict(
        {
            "observation": torch.randn(n, 4, generator=g),
            "action": action,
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
        "normalisation": {"action": {"low": low, "high": high}},
    }
    return td, meta


def algo(target: str, n: int, **loss) -> dict:
    return {
        "name": target.rsplit(".", 1)[-1],
        "loss": {"_target_": target, "num_qvalue_nets": n, "loss_function": "l2", **loss},
        "networks": {"hidden_sizes": [256, 256], "activation": "relu"},
        "policy_delay": 2,
        "batch_size": 256,
    }


CONFIGS = {
    "TorchRL TD3BCLoss, N=2": algo("torchrl.objectives.TD3BCLoss", 2, alpha=2.5),
    "SQLLoss N=2": algo("flatness.objectives.SQLLoss", 2, alpha=20.0),
    "SQLLoss N=4": algo("flatness.objectives.SQLLoss", 4, alpha=20.0),
    "SQLLoss N=10": algo("flatness.objectives.SQLLoss", 10, alpha=20.0),
}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--updates", type=int, default=300, help="timed updates per round")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--transitions", type=int, default=1_000_000)
    args = ap.parse_args()
    torch.manual_seed(0)
    rb = make_replay_buffer(dataset(args.transitions), "train", 256, seed=0, scale_actions=True)
    updaters = {}
    for name, cfg in CONFIGS.items():
        updaters[name] = make_updater(make_loss(cfg, STATS), cfg)
        for _ in range(20):  # warm-up
            updaters[name].update(rb.sample())
    t0 = time.perf_counter()
    for _ in range(args.updates):
        rb.sample()
    sample_rate = args.updates / (time.perf_counter() - t0)
    rates: dict[str, list[float]] = {name: [] for name in CONFIGS}
    for _ in range(args.rounds):
        for name, updater in updaters.items():
            t0 = time.perf_counter()
            for _ in range(args.updates):
                updater.update(rb.sample())
            rates[name].append(args.updates / (time.perf_counter() - t0))
    print(
        f"updates/s, batch 256, 256x256, critic every update, actor + targets every 2nd; "
        f"{args.transitions:,} transitions; torch {torch.__version__}, "
        f"{torch.get_num_threads()} threads; median of {args.rounds} rounds of {args.updates}"
    )
    print(f"  replay sampling alone: {sample_rate:,.0f} batches/s")
    ref = statistics.median(rates["TorchRL TD3BCLoss, N=2"])
    for name, r in rates.items():
        med = statistics.median(r)
        print(f"  {name:24s} {med:7.1f} updates/s   x{med / ref:4.2f} of TD3BCLoss")


if __name__ == "__main__":
    main()
