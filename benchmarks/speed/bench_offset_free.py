"""Offset-free model speed: the fit on the default dataset (target <= 2 min) and
``OffsetFreeEnv`` rollouts at B = 1024 (target >= 2 * 10^5 env steps/s).

    python -m benchmarks.speed.bench_offset_free [--coils 100] [--batch 1024] [--steps 250]
        [--repeat 3]

The dataset is the embedded mill with ``--coils`` coils of 1000 samples and ``mdp=history``,
built in a temporary cache; the fit uses ``flatness/conf/model/offset_free.yaml``. Rollouts:
``env.rollout`` of ``--steps`` steps from logged mid-coil windows, TS1, holding a mid-range
setpoint (the env alone); best of ``--repeat``.
"""

from __future__ import annotations

import argparse
import tempfile
import time

import torch
from tensordict.nn import TensorDictModule

from flatness.cli.compose import build_and_load, compose_config
from flatness.cli.config import model_settings_of
from flatness.data.replay import split_view
from flatness.envs.offset_free_env import OffsetFreeEnv, context_windows
from flatness.envs.pnn_env import steady_windows
from flatness.models.dynamics import fit_offset_free_on_dataset
from flatness.stand import Stand


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--coils", type=int, default=100)
    ap.add_argument("--batch", type=int, default=1024)
    ap.add_argument("--steps", type=int, default=250)
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        overrides = [f"data.num_coils={args.coils}", "mdp=history", "model=offset_free"]
        cfg = compose_config(*overrides, cache_dir=tmp)
        _, td, meta = build_and_load(cfg)
        params = model_settings_of(cfg).offset_free
        t0 = time.perf_counter()
        model, log = fit_offset_free_on_dataset(td, meta, params)
        fit_s = time.perf_counter() - t0
        test = split_view(td, meta, "test")
        rows = steady_windows(td, meta, "test", 50, args.steps)
        pool = context_windows(test, rows, model.context)
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads")
    print(
        f"fit: {log['train_transitions']:,} train transitions of {log['train_coils']} coils, "
        f"{params.ensemble_size} members, lags {params.lags}, AR({params.ar_order}): "
        f"{fit_s:.1f} s"
    )
    low, high = Stand.from_meta(meta).action_bounds()
    b = args.batch
    env = OffsetFreeEnv(model, pool, (low, high), batch_size=b, horizon=args.steps, seed=0)
    mid = (low + high) / 2
    policy = TensorDictModule(
        lambda o: mid.expand(o.shape[0], 4), in_keys=["observation"], out_keys=["action"]
    )
    times = []
    with torch.no_grad():
        env.rollout(10, policy, break_when_any_done=False)  # warm-up
        for _ in range(args.repeat):
            t0 = time.perf_counter()
            env.rollout(args.steps, policy, break_when_any_done=False)
            times.append(time.perf_counter() - t0)
    rate = b * args.steps / min(times)
    print(
        f"OffsetFreeEnv rollout, B={b}, {args.steps} steps, constant setpoints: "
        f"{rate:,.0f} env steps/s"
    )


if __name__ == "__main__":
    main()
