"""The history MDP's cost: building its dataset, its size, and sampling stacked batches.

    python -m benchmarks.speed.bench_history [--coils 100] [--history 8]

Simulates the default log once (``--coils`` coils of 1000 samples, the embedded mill under
its PI, as ``flatness-data`` does), writes it as Parquet and ingests it with the paper's MDP,
with ``mdp=history`` at ``--history`` (absolute setpoints and increments) and at 1, timing
each build (validation + writing, best of 2). Then it prints the bytes on disk of each
dataset, the bytes of the in-memory replay storage of the train split, what a store of the
stacked observations would take, and the batches/s of sampling 256 transitions from each.

Targets: the history dataset builds in <= 2x the paper MDP's time; the replay stores each
frame once, so the dataset grows by <= 1.5x from history 1 to history 8.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path


def build(log: Path, out: Path, mdp: str, action: str, history: int) -> tuple[float, dict]:
    from flatness.data.historian import HistorianSpec
    from flatness.data.ingest import ingest
    from flatness.data.validate import ValidationParams

    best, meta = float("inf"), None
    for attempt in range(2):
        target = out / f"{mdp}-{action}-{history}-{attempt}"
        t0 = time.perf_counter()
        meta, _ = ingest(
            [log],
            HistorianSpec(),
            ValidationParams(),
            target,
            mdp=mdp,
            action=action,
            history=history,
            split_fractions={"train": 0.8, "val": 0.1, "test": 0.1},
        )
        best = min(best, time.perf_counter() - t0)
    return best, meta


def disk_bytes(path: Path) -> int:
    return sum(f.stat().st_size for f in path.rglob("*") if f.is_file())


def sampling(td, meta, seconds: float = 2.0) -> tuple[float, int]:
    """Batches of 256 per second from the packed train split, and the storage's bytes."""
    from benchmarks.speed.bench_ingest import batches_per_second
    from flatness.data.replay import make_replay_buffer

    rb = make_replay_buffer((td, meta), "train", batch_size=256, seed=0, in_memory=True)
    stored = sum(block.numel() * block.element_size() for block in rb.storage._blocks)
    return batches_per_second(rb, seconds), stored


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--coils", type=int, default=100)
    parser.add_argument("--history", type=int, default=8)
    args = parser.parse_args()
    from tensordict import TensorDict

    from flatness.plant.simulate import simulate_log
    from flatness.stand import paper

    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp)
        log = out / "log.parquet"
        frame = simulate_log(num_coils=args.coils, coil_length=1000)
        frame[list(paper().log_columns)].to_parquet(log, index=False)
        print(f"default log: {args.coils} coils x 1000 samples ({len(frame)} rows)")
        cases = [
            ("paper", "absolute", 1),
            ("history", "absolute", 1),
            ("history", "absolute", args.history),
            ("history", "increment", args.history),
        ]
        rows = []
        for mdp, action, k in cases:
            sec, meta = build(log, out, mdp, action, k)
            path = out / f"{mdp}-{action}-{k}-1"
            td = TensorDict.load_memmap(path / "td")
            rate, stored = sampling(td, meta)
            n_train = meta["split_transitions"]["train"]
            obs = len(meta["mdp"].get("policy_observation", meta["mdp"]["observation"]))
            stacked = stored + 2 * 4 * n_train * (obs - len(meta["mdp"]["observation"]))
            rows.append(
                (f"{mdp} {action} history={k}", sec, disk_bytes(path / "td"), stored, stacked, rate)
            )
        print(
            f"{'dataset':34s} {'build s':>8s} {'disk MB':>8s} {'replay MB':>10s} "
            f"{'stacked MB':>11s} {'batches/s':>10s}"
        )
        for name, sec, disk, stored, stacked, rate in rows:
            print(
                f"{name:34s} {sec:8.2f} {disk / 2**20:8.1f} {stored / 2**20:10.1f} "
                f"{stacked / 2**20:11.1f} {rate:10.0f}"
            )
        paper, h1, hk = rows[0], rows[1], rows[2]
        print(f"build time history={args.history} / paper: {hk[1] / paper[1]:.2f}x (target <= 2)")
        print(f"increments / paper: {rows[3][1] / paper[1]:.2f}x")
        print(
            f"dataset size history={args.history} / history=1: {hk[2] / h1[2]:.2f}x "
            f"(target <= 1.5); a stacked store would be {hk[4] / h1[3]:.2f}x the replay's"
        )


if __name__ == "__main__":
    main()
