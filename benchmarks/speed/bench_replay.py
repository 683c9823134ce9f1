"""Replay sampling speed: the TorchRL buffer against the index sampler it replaced.

    python -m benchmarks.speed.bench_replay [--transitions 100000] [--rounds 7] [--threads 0]
    python -m benchmarks.speed.bench_replay --tiny   # a smoke run (the tests)

Prints, from one process, microseconds per call (the median of interleaved rounds, so that
the noise of a shared machine hits all alike) of:

* (a) the old path: a private copy of the ``IndexSampler`` that sampled for the trainer
  before :func:`flatness.data.replay.make_replay_buffer` took over (draw
  ``torch.randint(0, n, (256,))``, one row gather per per-dtype block, scale the actions),
  in memory; and, for reference, over the memory-mapped view;
* (b) ``make_replay_buffer(..., in_memory=True, scale_actions=True).sample()``: a TorchRL
  ``TensorDictReplayBuffer`` with ``RandomSampler`` over a packed ``GatherStorage``;
* (c) the same buffer over the memory-mapped view (``in_memory=False``);
* (d) one SQL update (N = 4 critics, batch 256, 256x256 networks, built as
  ``benchmarks/speed/bench_losses.py`` builds its ``fast`` configuration), on a fixed batch;

and the cost the buffer adds per update, (b) - (a), as a share of (d). The batches of (a)
and (b) are checked to be bitwise equal first.

The data: a synthetic dataset (:func:`dataset`) of ``--transitions`` transitions in coils
of 1000 steps, with the keys and dtypes of a ``flatness-data`` dataset, written to a
temporary directory as memory-mapped tensors and read back as ``load_dataset`` reads it;
the train split is its first 80 %.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from collections.abc import Callable

import torch
from tensordict import TensorDict, TensorDictBase

from flatness.data.replay import action_scaling, make_replay_buffer, split_view
from flatness.objectives import make_loss, make_updater

STATS = {"mean": [0.0] * 4, "std": [1.0] * 4}
LOW, HIGH = [7056.0, 65.0, 77.0, -0.01], [7448.0, 104.0, 180.0, 0.18]
COIL = 1000


def dataset(n: int, coil: int = COIL, seed: int = 0) -> tuple[TensorDict, dict]:
    """``n`` transitions in coils of ``coil`` steps, split 80/10/10 by coil, with a meta."""
    g = torch.Generator().manual_seed(seed)
    low, high = torch.tensor(LOW), torch.tensor(HIGH)
    step = torch.arange(n) % coil
    last = (step == coil - 1) | (torch.arange(n) == n - 1)
    zeros = torch.zeros(n, 1, dtype=torch.bool)
    td = TensorDict(
        {
            "observation": torch.randn(n, 4, generator=g),
            "action": low + torch.rand(n, 4, generator=g) * (high - low),
            "done": zeros.clone(),
            "terminated": zeros.clone(),
            "truncated": zeros.clone(),
            ("next", "observation"): torch.randn(n, 4, generator=g),
            ("next", "reward"): -torch.rand(n, 1, generator=g),
            ("next", "done"): last[:, None].clone(),
            ("next", "terminated"): zeros.clone(),
            ("next", "truncated"): last[:, None].clone(),
            "coil_id": torch.arange(n) // coil,
            "step": step,
        },
        [n],
    )
    coils = -(-n // coil)
    a, b = round(0.8 * coils) * coil, round(0.9 * coils) * coil
    a, b = min(a, n), min(b, n)
    meta = {
        "split_ranges": {"train": [0, a], "val": [a, b], "test": [b, n]},
        "normalisation": {"action": {"low": LOW, "high": HIGH}},
    }
    return td, meta


class OldIndexSampler:
    """The trainer's sampler before the replay buffer took over (reference copy).

    Draws ``torch.randint(0, n, (batch_size,), generator=g)``; in memory, gathers the rows
    of one ``[n, width]`` block per dtype and slices the keys out; over a view, gathers key
    by key; then ``(action - loc) / scale``.
    """

    def __init__(self, data, split, batch_size, generator, in_memory=False, scale_actions=True):
        td, meta = data
        view = split_view(td, meta, split)
        self.generator, self.batch_size, self._n = generator, batch_size, view.batch_size[0]
        self._packed = in_memory
        if in_memory:
            self._blocks, self._layout = _old_pack(view)
        else:
            self._leaves = {key: view.get(key) for key in view.keys(True, True)}
        self._scaling = None
        if scale_actions:
            scaling = action_scaling(meta)
            self._scaling = (scaling.loc, scaling.scale)

    def sample(self) -> TensorDict:
        index = torch.randint(0, self._n, (self.batch_size,), generator=self.generator)
        if self._packed:
            rows = [block[index] for block in self._blocks]
            batch = TensorDict(
                {key: rows[b][:, lo:hi].view(-1, *shape) for key, b, lo, hi, shape in self._layout},
                [self.batch_size],
            )
        else:
            batch = TensorDict({k: v[index] for k, v in self._leaves.items()}, [self.batch_size])
        if self._scaling is not None:
            loc, scale = self._scaling
            batch.set("action", (batch.get("action") - loc) / scale)
        return batch


def _old_pack(view: TensorDictBase) -> tuple[list[torch.Tensor], list[tuple]]:
    n = view.batch_size[0]
    groups: dict[torch.dtype, list] = {}
    for key in view.keys(True, True):
        groups.setdefault(view.get(key).dtype, []).append(key)
    blocks, layout = [], []
    for b, keys in enumerate(groups.values()):
        columns, lo = [], 0
        for key in keys:
            leaf = view.get(key)
            columns.append(leaf.reshape(n, -1))
            width = columns[-1].shape[1]
            layout.append((key, b, lo, lo + width, tuple(leaf.shape[1:])))
            lo += width
        blocks.append(torch.cat(columns, 1))
    return blocks, layout


def sql_update(hidden: int, batch: TensorDict) -> Callable[[], object]:
    """One update of ``bench_losses``'s ``fast SQLLoss N=4`` on a fixed batch."""
    from benchmarks.speed.bench_losses import algo

    cfg = algo("flatness.objectives.SQLLoss", 4, hidden, True, alpha=20.0, impl="batched")
    updater = make_updater(make_loss(cfg, STATS, 4), cfg)
    return lambda: updater.update(batch)


def main(argv: list[str] | None = None) -> dict[str, float]:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--transitions", type=int, default=100_000)
    ap.add_argument("--rounds", type=int, default=7)
    ap.add_argument("--samples", type=int, default=2000, help="timed samples per round")
    ap.add_argument("--updates", type=int, default=100, help="timed updates per round")
    ap.add_argument("--hidden", type=int, default=256)
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    ap.add_argument("--tiny", action="store_true", help="a smoke run: small data, few calls")
    args = ap.parse_args(argv)
    if args.tiny:
        args.transitions, args.rounds, args.samples, args.updates, args.hidden = (
            5000,
            1,
            20,
            2,
            32,
        )
    if args.threads:
        torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    td, meta = dataset(args.transitions)
    with tempfile.TemporaryDirectory() as tmp:
        td.memmap(tmp)
        data = (TensorDict.load_memmap(tmp), meta)  # as load_dataset reads a dataset
        medians = run(data, args)
        del data
    n = meta["split_ranges"]["train"][1]
    print(
        f"replay sampling, batch 256 from {n:,} train transitions (of {args.transitions:,}), "
        f"actions scaled; torch {torch.__version__}, {torch.get_num_threads()} threads; "
        f"median of {args.rounds} rounds"
    )
    for name, us in medians.items():
        print(f"  {name:58s} {us:9.1f} us")
    a, b, d = (medians[k] for k in (OLD, NEW, UPDATE))
    c, a_view = medians[NEW_VIEW], medians[OLD_VIEW]
    print(f"  (b) - (a): {b - a:+.1f} us per update = {(b - a) / d:+.2%} of one SQL update (d)")
    print(f"  (c) - (a'): {c - a_view:+.1f} us per update = {(c - a_view) / d:+.2%} of (d)")
    return medians


OLD = "(a)  old IndexSampler, in memory"
OLD_VIEW = "(a') old IndexSampler, memory-mapped view"
NEW = "(b)  make_replay_buffer, in memory (GatherStorage packed)"
NEW_VIEW = "(c)  make_replay_buffer, memory-mapped view"
UPDATE = "(d)  one SQL update, N=4, batch 256"


def run(data: tuple, args: argparse.Namespace) -> dict[str, float]:
    def gen() -> torch.Generator:
        return torch.Generator().manual_seed(0)

    samplers: dict[str, Callable[[], object]] = {
        OLD: OldIndexSampler(data, "train", 256, gen(), in_memory=True).sample,
        OLD_VIEW: OldIndexSampler(data, "train", 256, gen()).sample,
        NEW: make_replay_buffer(
            data, "train", 256, generator=gen(), in_memory=True, scale_actions=True
        ).sample,
        NEW_VIEW: make_replay_buffer(
            data, "train", 256, generator=gen(), scale_actions=True
        ).sample,
    }
    batches = {name: [sample() for _ in range(3)] for name, sample in samplers.items()}
    for name in (OLD_VIEW, NEW, NEW_VIEW):  # the same draws, bit for bit
        for ref, got in zip(batches[OLD], batches[name], strict=True):
            for key in ref.keys(True, True):
                assert torch.equal(ref[key], got[key]), (name, key)
    calls = {name: args.samples for name in samplers}
    samplers[UPDATE] = sql_update(args.hidden, batches[NEW][0].exclude("index"))
    calls[UPDATE] = args.updates
    for name, f in samplers.items():  # warm-up
        for _ in range(min(calls[name], 200)):
            f()
    times: dict[str, list[float]] = {name: [] for name in samplers}
    for _ in range(args.rounds):
        for name, f in samplers.items():
            t0 = time.perf_counter()
            for _ in range(calls[name]):
                f()
            times[name].append((time.perf_counter() - t0) / calls[name] * 1e6)
    return {name: statistics.median(t) for name, t in times.items()}


if __name__ == "__main__":
    main()
