"""Speed where the stand grows: the learned MPC's control step and SQL's update, per stand.

    python -m benchmarks.speed.bench_stands [--stands agc wide] [--coils 40] [--calls 1000]
        [--updates 200]

For each shipped stand description of ``--stands`` (default: ``agc``, the embedded stand's four
reference points, three actuators and the measured force, against ``wide``, 24 zones, 11
actuators and the force), in one run on this machine:

* the recommended configuration's dataset (``experiment=recommended stand=<name>``, ``--coils``
  coils of the simulated twin) in a temporary cache, its offset-free model and the learned
  MPC designed from it, exported as ``flatness-export`` writes it (ONNX, run by onnxruntime,
  where installed, and TorchScript), timed one control step per call on logged test-coil
  observations, one stand (batch 1), ``torch.set_num_threads(1)``: median and 99th
  percentile [ms] against the 20 ms a step may take at the 0.2 s sample period;
* SQL's update (``algo=sql`` on the same history MDP, the trainer's loss, optimiser and
  replay buffer: ``flatness.training.Agent``), ``--updates`` updates after a warm-up, one
  thread: updates per second.

It prints the observation and action sizes beside each figure, so the ratios between the
stands can be read from one run.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import torch

from benchmarks.speed.bench_mpc import timed
from flatness.cli.compose import build_and_load, compose_config
from flatness.cli.config import run_settings
from flatness.data.limits import operating_limits
from flatness.data.mdp import history_index, piece_offsets, previous_slice
from flatness.data.replay import split_view
from flatness.export import ExportedController, export
from flatness.runs import RunDir
from flatness.training import MPCAgent
from flatness.training.agent import Agent


def control_step(stand: str, coils: int, calls: int, tmp: str) -> None:
    """The exported MPC's control step on ``stand``, one coil, one thread."""
    cfg = compose_config("experiment=recommended", f"stand={stand}", f"data.num_coils={coils}",
                         cache_dir=tmp)  # fmt: skip
    settings = run_settings(cfg)
    path, td, meta = build_and_load(cfg)
    t0 = time.perf_counter()
    agent = MPCAgent.build(settings, path, td, meta, None, progress=False)
    design = time.perf_counter() - t0
    Path(tmp, stand).mkdir()
    run = RunDir(f"{tmp}/{stand}")
    limits = operating_limits(td, meta, cfg.data.validation.flatness_limit)
    agent.save_policy(run / "policy.pt", {"limits": limits}, meta)
    test = split_view(td, meta, "test")
    window = int(meta["mdp"]["history"])
    rows = torch.arange(window, len(test), 13)
    index = history_index(piece_offsets(test["coil_id"], test["step"]), window, rows)
    obs = test["observation"][index].float()  # [n, window, frame]
    prev = obs[:, -1, previous_slice(meta)]
    inputs = [
        (o.reshape(1, -1).numpy(), p.reshape(1, -1).numpy()) for o, p in zip(obs, prev, strict=True)
    ]
    frame, actions = obs.shape[-1], prev.shape[-1]
    print(
        f"stand={stand}: frame {frame} entries x {window} = observation {frame * window}, "
        f"{actions} actuators; model fit and MPC design {design:.1f} s"
    )
    files = {"torchscript": export(run / "policy.pt", "torchscript", f"{tmp}/{stand}.pt")}
    try:
        files["onnx"] = export(run / "policy.pt", "onnx", f"{tmp}/{stand}.onnx")
    except (ImportError, torch.onnx.OnnxExporterError) as err:
        print(f"  onnx: not measured ({err})")
    for name, file in files.items():
        ctrl = ExportedController(file)
        med, p99 = timed(lambda x, c=ctrl: c(*x), inputs, calls)
        print(f"  exported MPC ({name}), one control step: {med:.2f} / {p99:.2f} ms (median / p99)")


def sql_updates(stand: str, coils: int, updates: int, tmp: str) -> None:
    """SQL's updates per second on ``stand``'s history MDP, one thread."""
    cfg = compose_config("experiment=recommended", f"stand={stand}", "algo=sql",
                         f"data.num_coils={coils}", cache_dir=tmp)  # fmt: skip
    settings = run_settings(cfg)
    _, td, meta = build_and_load(cfg)
    agent = Agent.build(settings, td, meta)
    for _ in range(20):
        agent.updater.update(agent.sample())
    t0 = time.perf_counter()
    for _ in range(updates):
        agent.updater.update(agent.sample())
    rate = updates / (time.perf_counter() - t0)
    obs = len(meta["mdp"]["policy_observation"])
    print(f"  SQL (N={settings.algo.loss['num_qvalue_nets']}), observation {obs}: {rate:.0f} "
          f"updates per second")  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--stands", nargs="+", default=["agc", "wide"])
    ap.add_argument("--coils", type=int, default=40)
    ap.add_argument("--calls", type=int, default=1000)
    ap.add_argument("--updates", type=int, default=200)
    args = ap.parse_args()
    torch.set_num_threads(1)
    with tempfile.TemporaryDirectory() as tmp:
        for stand in args.stands:
            control_step(stand, args.coils, args.calls, tmp)
            sql_updates(stand, args.coils, args.updates, tmp)


if __name__ == "__main__":
    main()
