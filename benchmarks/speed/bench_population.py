"""Member-updates/s of a population (one process, one batched update for K runs) against the
best arrangement of lone runs on the same machine and against d3rlpy.

    python -m benchmarks.speed.bench_population                 # K = 5 and 35, N = 4, 2 cores
    python -m benchmarks.speed.bench_population --members 5,35 --rounds 5 --seconds 5
    python -m benchmarks.speed.bench_population --tiny          # a smoke run (the tests)

Every arrangement runs the trainer's own step on the machine's cores (the update of
:mod:`benchmarks.speed.bench_losses`: batch 256, 256x256 networks, N = 4 critics, critic every
update, actor and targets every 2nd, 1,000,000 stored transitions, actions scaled):

* ``lone, 2 jobs x 1 thread``: what ``hydra/launcher=local`` runs: two processes side by
  side, each one lone SQL run (``SQLLoss`` batched, fused Adam, the trainer's replay
  buffer) with one thread; the two rates summed.
* ``population K, 1 process x T threads``: :class:`flatness.training.population.Population`
  of K members (seeds 0..K-1, α cycling over Fig. 3(b)'s 1.5 … 30, each with its own
  generator over one shared storage: :class:`flatness.training.population.SharedSampler`), in one
  process with all the cores (``hydra/launcher=population``).
* ``population K, 2 jobs x 1 thread``: two such processes of K/2 members each, side by side
  (``hydra/launcher=population hydra.launcher.n_jobs=2 hydra.launcher.max_members=K/2``).
* ``d3rlpy TD3PlusBC 4 critics, 2 jobs x 1 thread``: d3rlpy's update with its own buffer,
  two processes side by side (when d3rlpy is installed: ``pip install -e ".[bench]"``).

The arrangements take turns, round after round (the median of the rounds is printed), each
for ``--seconds`` of timed updates after a warm-up, its processes started together. The
roofline column: member-updates/s × the floating-point work of one member's update
(:func:`bench_losses.flops_per_update`) over the machine's GEMM rate on the update's
product shapes with all its cores.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

# the workers run this module from the repository root, as it is run itself
MODULE, ROOT = "benchmarks.speed.bench_population", Path(__file__).resolve().parents[2]

ALPHAS = (1.5, 2.5, 3.5, 5.0, 10.0, 20.0, 30.0)  # Fig. 3(b): experiment=paper_fig3b


def _step(kind: str, members: int, hidden: int, transitions: int):
    """A callable that makes one update of the arrangement; returns member-updates."""
    import torch

    from benchmarks.speed.bench_losses import algo, d3rlpy_step, dataset

    data = dataset(transitions)
    sql = "flatness.objectives.SQLLoss"
    if kind == "d3rlpy":
        step = d3rlpy_step(4, hidden, data)
        if step is None:
            return None
        return lambda: (step(), 1)[1]
    from flatness.data.replay import make_replay_buffer
    from flatness.objectives import make_loss, make_updater

    if kind == "lone":
        cfg = algo(sql, 4, hidden, True, alpha=20.0, impl="batched")
        torch.manual_seed(0)
        updater = make_updater(make_loss(cfg, _stats(), 4), cfg)
        buffer = make_replay_buffer(data, "train", 256, seed=0, scale_actions=True, in_memory=True)
        return lambda: (updater.update(buffer.sample()), 1)[1]
    from flatness.training.population import MemberRandom, Population, SharedSampler

    losses, updaters, states, generators = [], [], [], []
    for k in range(members):
        cfg = algo(sql, 4, hidden, True, alpha=ALPHAS[k % len(ALPHAS)], impl="batched")
        torch.manual_seed(k)
        loss = make_loss(cfg, _stats(), 4)
        losses.append(loss)
        updaters.append(make_updater(loss, cfg))
        states.append(MemberRandom.capture("cpu"))
        generators.append(torch.Generator().manual_seed(k))
    buffer = make_replay_buffer(data, "train", 256, seed=0, scale_actions=True, in_memory=True)
    sampler = SharedSampler(buffer._storage, 256, generators)
    pop = Population(losses, updaters, states)
    return lambda: (pop.update(sampler.sample(pop.active)), members)[1]


def _stats():
    return {"mean": [0.0] * 4, "std": [1.0] * 4}


def worker(args) -> None:
    """One process of an arrangement: build, warm up, say ready; then for every "go" on
    stdin time ``--seconds`` of updates and print the member-updates/s."""
    import torch

    torch.set_num_threads(args.threads)
    step = _step(args.worker, args.members, args.hidden, args.transitions)
    if step is None:
        print(json.dumps({"ready": False}), flush=True)
        return
    for _ in range(3 if args.tiny else 10):
        step()
    print(json.dumps({"ready": True}), flush=True)
    for line in sys.stdin:
        if line.strip() != "go":
            break
        done, t0 = 0, time.perf_counter()
        while True:
            done += step()
            elapsed = time.perf_counter() - t0
            if elapsed >= args.seconds:
                break
        print(json.dumps({"rate": done / elapsed}), flush=True)


class Arrangement:
    """Processes that run side by side and whose rates add up."""

    def __init__(self, name, kind, members, processes, threads, args) -> None:
        self.name, self.kind, self.members = name, kind, members
        cmd = [
            sys.executable,
            "-m",
            MODULE,
            "--worker",
            kind,
            "--threads",
            str(threads),
            "--members",
            str(members),
            "--hidden",
            str(args.hidden),
            "--transitions",
            str(args.transitions),
            "--seconds",
            str(args.seconds),
        ]
        if args.tiny:
            cmd.append("--tiny")
        env = {**os.environ, "OMP_NUM_THREADS": str(threads)}
        self.procs = [
            subprocess.Popen(
                cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, env=env, cwd=ROOT
            )
            for _ in range(processes)
        ]
        self.ready = all(self._read(p)["ready"] for p in self.procs)
        self.rates: list[float] = []

    def round(self) -> None:
        for p in self.procs:
            p.stdin.write("go\n")
            p.stdin.flush()
        self.rates.append(sum(self._read(p)["rate"] for p in self.procs))

    @staticmethod
    def _read(proc) -> dict:
        """The worker's next message (skipping what its libraries print, e.g. d3rlpy's log)."""
        for line in proc.stdout:
            if line.startswith("{"):
                return json.loads(line)
        raise RuntimeError(f"a benchmark worker ended early (exit code {proc.wait()})")

    def close(self) -> None:
        for p in self.procs:
            p.stdin.close()
            p.wait()


def main(argv=None) -> dict[str, float]:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--members", default="5,35", help="population sizes K, comma-separated")
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--seconds", type=float, default=5.0, help="timed seconds per turn")
    ap.add_argument("--transitions", type=int, default=1_000_000)
    ap.add_argument("--hidden", type=int, default=256)
    ap.add_argument("--cores", type=int, default=2, help="threads of a one-process arrangement")
    ap.add_argument("--no-d3rlpy", action="store_true")
    ap.add_argument("--tiny", action="store_true", help="a smoke run: small nets, short turns")
    ap.add_argument("--worker", help=argparse.SUPPRESS)
    ap.add_argument("--threads", type=int, default=1, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.tiny:
        args.rounds, args.seconds, args.transitions, args.hidden = 1, 0.2, 2000, 32
    if args.worker:
        args.members = int(args.members)
        return worker(args)
    sizes = [int(k) for k in str(args.members).split(",")]
    arrangements = [Arrangement("lone, 2 jobs x 1 thread", "lone", 1, 2, 1, args)]
    for k in sizes:
        arrangements.append(
            Arrangement(
                f"population K={k}, 1 process x {args.cores} threads",
                "population",
                k,
                1,
                args.cores,
                args,
            )
        )
        if k >= 2:
            arrangements.append(
                Arrangement(
                    f"population K={k}, 2 jobs x 1 thread (K/2 each)",
                    "population",
                    k // 2,
                    2,
                    1,
                    args,
                )
            )
    if not args.no_d3rlpy:
        d3 = Arrangement("d3rlpy TD3PlusBC 4 critics, 2 jobs x 1 thread", "d3rlpy", 1, 2, 1, args)
        if d3.ready:
            arrangements.append(d3)
        else:
            d3.close()
    for _ in range(args.rounds):
        for a in arrangements:
            a.round()
    for a in arrangements:
        a.close()
    return report(arrangements, args)


def report(arrangements, args) -> dict[str, float]:
    import torch

    from benchmarks.speed.bench_losses import flops_per_update, gemm_rate

    torch.set_num_threads(args.cores)
    gemm = gemm_rate(4, args.hidden, 0.05 if args.tiny else 1.0)
    flops = flops_per_update(4, args.hidden)
    med = {a.name: statistics.median(a.rates) for a in arrangements}
    lone = med[arrangements[0].name]
    d3 = next((m for n, m in med.items() if n.startswith("d3rlpy")), None)
    print(
        f"member-updates/s: batch 256, {args.hidden}x{args.hidden} networks, N = 4, critic "
        f"every update, actor + targets every 2nd; {args.transitions:,} transitions; torch "
        f"{torch.__version__}; median of {args.rounds} turns of {args.seconds:g} s"
    )
    print(
        f"GEMM rate ({args.cores} threads, 4 stacked 256x{args.hidden} @ {args.hidden}x"
        f"{args.hidden}): {gemm / 1e9:.0f} GFLOP/s"
    )
    print(
        f"  {'arrangement':52s} {'member-upd/s':>12s} {'roofline':>8s} {'x lone':>7s} "
        f"{'x d3rlpy':>8s}"
    )
    for name, m in med.items():
        vs_d3 = f"{m / d3:8.2f}" if d3 else f"{'-':>8s}"
        print(f"  {name:52s} {m:12.1f} {m * flops / gemm:8.1%} {m / lone:7.2f} {vs_d3}")
    return med


if __name__ == "__main__":
    main()
