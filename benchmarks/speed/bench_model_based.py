"""Model-based training speed: updates/s of MOPO-style SQL against model-free SQL at the same N.

    python -m benchmarks.speed.bench_model_based [--updates 1500] [--coils 100] [--algo sql]
    python -m benchmarks.speed.bench_model_based --algo residual   # residual_sql against mopo_sql

Builds the embedded mill's history-MDP dataset (``mdp=history``, ``--coils`` coils) and its
offset-free model in a temporary cache, then times, in one process and alternating in
blocks of 250 updates (so that both see the same machine), ``--updates`` training steps of
``algo=<algo>`` and of ``algo=mopo_<algo>`` (``flatness/conf/algo/mopo_<algo>.yaml``: half of each
batch from model rollouts refreshed every 250 updates), each step a sample and an update
as the training loop makes it, the rollouts' refreshes included. Target: model-based
>= 50 % of the model-free updates/s.

``--algo residual``: ``algo=residual_sql`` (the residual on the learned MPC, whose every actor
call runs the MPC) against ``algo=mopo_sql`` on the MDP it needs (``mdp.history=28``,
``mdp.action=absolute``): what the base controller in the actor costs.
"""

from __future__ import annotations

import argparse
import tempfile
import time

import torch

from flatness.cli.compose import build_and_load, compose_config, evaluation_model_of
from flatness.cli.config import run_settings
from flatness.training import Agent, design_for_run


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--updates", type=int, default=1500)
    ap.add_argument("--coils", type=int, default=100)
    ap.add_argument("--algo", default="sql", choices=["sql", "td3bc", "residual"])
    args = ap.parse_args()
    common = ["mdp=history", "model=offset_free", f"data.num_coils={args.coils}"]
    names = (args.algo, f"mopo_{args.algo}")
    if args.algo == "residual":
        common += ["mdp.history=28", "mdp.action=absolute"]
        names = ("mopo_sql", "residual_sql")
    with tempfile.TemporaryDirectory() as tmp:
        cfg = compose_config(*common, f"algo={names[0]}", cache_dir=tmp)
        free = run_settings(cfg)
        based = run_settings(compose_config(*common, f"algo={names[1]}", cache_dir=tmp))
        path, td, meta = dataset = build_and_load(cfg)
        model, _, _ = evaluation_model_of(cfg, dataset, verbose=False)
        base = None
        if based.algo.residual is not None:
            base = design_for_run(based, based.algo.residual.mpc, path, td, meta, progress=False)
        agents = {
            names[0]: Agent.build(free, td, meta, model),
            names[1]: Agent.build(based, td, meta, model, base),
        }
        seconds = dict.fromkeys(agents, 0.0)
        block, done = 250, 0
        for agent in agents.values():  # warm-up (allocations, the first refresh)
            for _ in range(20):
                agent.updater.update(agent.sample())
        while done < args.updates:
            for name, agent in agents.items():
                t0 = time.perf_counter()
                for _ in range(block):
                    agent.updater.update(agent.sample())
                seconds[name] += time.perf_counter() - t0
            done += block
        rate = {name: done / s for name, s in seconds.items()}
        threads = torch.get_num_threads()
        print(f"{done} updates each, batch {free.algo.update.batch_size}, {threads} threads")
        for name, r in rate.items():
            print(f"  {name:12s} {r:7.1f} updates/s")
        mb = based.algo.model_based
        ratio = rate[names[1]] / rate[names[0]]
        print(
            f"{names[1]} / {names[0]}: {ratio:.2f} (rollouts: {mb.rollout_starts} starts x "
            f"{mb.rollout_length} steps every {mb.refresh_every} updates, real share "
            f"{mb.real_ratio})"
        )


if __name__ == "__main__":
    main()
