"""Speed of the simulated mill: 100 coils x 1000 steps under PI control (target <= 10 s).

    python -m benchmarks.speed.bench_simulate [--coils 100] [--steps 1000] [--repeat 3]

Prints the best of ``--repeat`` runs for: the bare plant physics with the PI (no TorchRL),
the same through ``MillEnv.rollout`` (TorchRL env overhead included), and the whole
``simulate_log`` (rollout + the per-step log as a DataFrame) that ``flatness-data`` runs.
"""

from __future__ import annotations

import argparse
import time

import torch
from torchrl.envs import InitTracker, TransformedEnv

from flatness.controllers.pi import PIController
from flatness.envs import MillEnv
from flatness.plant import MillPlant
from flatness.plant.simulate import simulate_log


def best_of(fn, repeat: int) -> float:
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--coils", type=int, default=100)
    ap.add_argument("--steps", type=int, default=1000)
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    c, t = args.coils, args.steps
    torch.set_num_threads(max(1, torch.get_num_threads()))

    def bare():
        plant, pi = MillPlant(batch_size=c, seed=0), PIController(batch_size=c, seed=1)
        y = plant.reset()
        init = torch.ones(c, dtype=torch.bool)
        for k in range(t):
            y = plant.step(pi.control(y, init if k == 0 else ~init))

    def rollout():
        env = TransformedEnv(MillEnv(c, coil_length=t, seed=0), InitTracker())
        with torch.no_grad():
            env.rollout(t, PIController(batch_size=c, seed=1), break_when_any_done=False)

    def full():
        simulate_log(num_coils=c, coil_length=t, seed=0)

    print(
        f"simulating {c} coils x {t} steps, torch {torch.__version__}, "
        f"{torch.get_num_threads()} threads, best of {args.repeat}"
    )
    results = {
        "plant + PI, no TorchRL": best_of(bare, args.repeat),
        "MillEnv.rollout with PI": best_of(rollout, args.repeat),
        "simulate_log (flatness-data)": best_of(full, args.repeat),
    }
    for name, sec in results.items():
        rate = c * t / sec
        print(f"  {name:30s} {sec:7.3f} s   {rate / 1e3:8.1f} k coil-steps/s")
    overhead = results["MillEnv.rollout with PI"] / results["plant + PI, no TorchRL"]
    print(f"  TorchRL env overhead: x{overhead:.2f}; target for simulate_log: <= 10 s")


if __name__ == "__main__":
    main()
