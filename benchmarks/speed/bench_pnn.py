"""PNN speed: the fit on 10^5 transitions (target <= 2 min) and PNNEnv rollouts at B = 1024
with a deterministic policy (target >= 5 * 10^5 env steps/s).

    python -m benchmarks.speed.bench_pnn [--coils 125] [--batch 1024] [--steps 50] [--repeat 5]

The dataset is the embedded mill with ``--coils`` coils of 1000 steps (125 coils: 10^5
train transitions), built in a temporary cache. The fit uses the defaults of
``flatness/conf/model/pnn.yaml`` (early stopping included). Rollouts: ``env.rollout`` of ``--steps``
steps, TS1 sampling, (a) a constant mid-range action (the env alone), (b) the 256x256 SQL
actor in physical units (what evaluation runs); best of ``--repeat``.
"""

from __future__ import annotations

import argparse
import tempfile
import time

import torch
from tensordict.nn import TensorDictModule

from flatness.cli.compose import build_and_load, compose_config
from flatness.cli.config import model_settings_of
from flatness.envs import PNNEnv, initial_states
from flatness.models import make_actor, physical_policy
from flatness.models.dynamics import fit_on_dataset


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--coils", type=int, default=125)
    ap.add_argument("--batch", type=int, default=1024)
    ap.add_argument("--steps", type=int, default=50)
    ap.add_argument("--repeat", type=int, default=5)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        cfg = compose_config(f"data.num_coils={args.coils}", cache_dir=tmp)
        _, td, meta = build_and_load(cfg)
        params = model_settings_of(cfg).pnn
        t0 = time.perf_counter()
        model, log = fit_on_dataset(td, meta, params)
        fit_s = time.perf_counter() - t0
        pool = initial_states(td, meta, "test", "any")
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads")
    print(
        f"fit: {log['train_transitions']:,} train transitions, {params.ensemble_size} members "
        f"{params.hidden_sizes}, {log['epochs']} epochs (early stop: {log['stopped_early']}): "
        f"{fit_s:.1f} s  ({fit_s / log['epochs']:.2f} s/epoch)"
    )
    action = meta["normalisation"]["action"]
    low, high = torch.tensor(action["low"]), torch.tensor(action["high"])
    b = args.batch
    env = PNNEnv(model, pool, (low, high), batch_size=b, horizon=args.steps, seed=0)
    mid = (low + high) / 2
    policies = {
        "constant action": TensorDictModule(
            lambda o: mid.expand(o.shape[0], 4), in_keys=["observation"], out_keys=["action"]
        ),
        "256x256 actor": physical_policy(
            make_actor(meta["normalisation"]["observation"], len(meta["mdp"]["action"])), low, high
        ),
    }
    for name, policy in policies.items():
        times = []
        with torch.no_grad():
            env.rollout(args.steps, policy, break_when_any_done=False)  # warm-up
            for _ in range(args.repeat):
                t0 = time.perf_counter()
                env.rollout(args.steps, policy, break_when_any_done=False)
                times.append(time.perf_counter() - t0)
        rate = b * args.steps / min(times)
        print(f"PNNEnv rollout, B={b}, {args.steps} steps, {name:16s}: {rate:,.0f} env steps/s")


if __name__ == "__main__":
    main()
