"""Learned MPC speed: one control step on one core (target <= 20 ms at the 0.2 s sample period).

    python -m benchmarks.speed.bench_mpc [--coils 100] [--calls 2000] [--batch 1 128]
        [--distilled outputs/<a run of experiment=recommended_sql>/policy.pt]

Builds the recommended configuration's dataset (``experiment=recommended``: the embedded mill,
``mdp=history`` with 28 frames) in a temporary cache, fits its offset-free model, designs the
MPC (``flatness/conf/algo/mpc.yaml``) and times, with ``torch.set_num_threads(1)``, one call per
sample on logged test-coil observations:

* ``mpc``: the bare module (prediction, disturbance forecast, bounded QP);
* ``policy``: what the evaluation runs, the TensorDict policy behind the action guard;
* ``torchscript``: the file ``flatness-export --format torchscript`` writes, with its input
  checks, validity flags and rate limit;
* ``onnx``: the ONNX file run by onnxruntime (one thread), where it is installed.

Beside it, in the same run on the same observations, the MPC distilled into SQL's actor
(``experiment=recommended_sql``): its policy file given by ``--distilled``, or else a network of
the shape ``flatness/conf/algo/mpc_sql.yaml`` trains (its weights untrained: they do not change the
time of a call), exported the same two ways (``distilled torchscript``, ``distilled onnx``).

It prints the median and the 99th percentile per call, and the design time.
"""

from __future__ import annotations

import argparse
import tempfile
import time

import numpy as np
import torch
from tensordict import TensorDict

from flatness.cli.compose import build_and_load, compose_config
from flatness.cli.config import run_settings
from flatness.data.limits import operating_limits
from flatness.data.mdp import history_index, piece_offsets, previous_slice
from flatness.data.replay import split_view
from flatness.export import ExportedController, export
from flatness.runs import RunDir
from flatness.training import MPCAgent


def timed(fn, inputs, calls: int) -> tuple[float, float]:
    """Median and 99th percentile of one call [ms] over ``calls`` calls."""
    for x in inputs[:20]:
        fn(x)
    out = []
    for i in range(calls):
        x = inputs[i % len(inputs)]
        t0 = time.perf_counter()
        fn(x)
        out.append(time.perf_counter() - t0)
    ms = 1000 * np.asarray(out)
    return float(np.median(ms)), float(np.percentile(ms, 99))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--coils", type=int, default=100)
    ap.add_argument("--calls", type=int, default=2000)
    ap.add_argument("--batch", type=int, nargs="+", default=[1, 128])
    ap.add_argument("--distilled", help="policy.pt of an experiment=recommended_sql run")
    args = ap.parse_args()
    torch.set_num_threads(1)
    with tempfile.TemporaryDirectory() as tmp:
        cfg = compose_config(
            "experiment=recommended", f"data.num_coils={args.coils}", cache_dir=tmp
        )
        settings = run_settings(cfg)
        run = RunDir(tmp)  # the policy files
        path, td, meta = build_and_load(cfg)
        t0 = time.perf_counter()
        agent = MPCAgent.build(settings, path, td, meta, None, progress=False)
        print(f"model fit, its quality report and the MPC design: {time.perf_counter() - t0:.1f} s")
        t0 = time.perf_counter()
        agent = MPCAgent.build(settings, path, td, meta, None, progress=False)
        print(f"MPC design from the cached model: {time.perf_counter() - t0:.2f} s")
        test = split_view(td, meta, "test")
        window = int(meta["mdp"]["history"])
        rows = torch.arange(window, len(test), 13)
        index = history_index(piece_offsets(test["coil_id"], test["step"]), window, rows)
        obs_all = test["observation"][index].float().reshape(len(rows), -1)
        policy = agent.policy()
        agent.save_policy(run / "policy.pt", {"limits": _limits(settings, td, meta)}, meta)
        ts = export(run / "policy.pt", "torchscript", f"{tmp}/mpc.pt")
        scripted = ExportedController(ts)
        onnx = None
        try:
            onnx = ExportedController(export(run / "policy.pt", "onnx", f"{tmp}/mpc.onnx"))
        except ImportError as err:
            print(f"onnx: not measured ({err})")
        distilled = args.distilled or _distilled_shape(settings, run, meta, td, agent)
        print(f"distilled actor: {args.distilled or 'a network of algo=mpc_sql shape'}")
        files = {"distilled torchscript": export(distilled, "torchscript", f"{tmp}/d.pt")}
        if onnx is not None:
            files["distilled onnx"] = export(distilled, "onnx", f"{tmp}/d.onnx")
        exported = {name: ExportedController(f) for name, f in files.items()}
        print(f"one call per sample, {args.calls} calls, 1 thread: median / p99 [ms]")
        for b in args.batch:
            n = len(obs_all) // b * b
            obs = [obs_all[i : i + b] for i in range(0, n, b)]
            prev = [o.reshape(b, window, -1)[:, -1, previous_slice(meta)] for o in obs]
            rows_in = list(zip(obs, prev, strict=True))
            with torch.no_grad():
                cases = {
                    "mpc": lambda x: agent.design.net(x[0]),
                    "policy": lambda x: policy(TensorDict({"observation": x[0]}, [len(x[0])])),
                    "torchscript": lambda x: scripted(x[0].numpy(), x[1].numpy()),
                }
                if onnx is not None:
                    cases["onnx"] = lambda x: onnx(x[0].numpy(), x[1].numpy())
                for name, ctrl in exported.items():
                    cases[name] = lambda x, c=ctrl: c(x[0].numpy(), x[1].numpy())
                for name, fn in cases.items():
                    med, p99 = timed(fn, rows_in, args.calls)
                    print(
                        f"  B={b:<4d} {name:22s} {med:7.3f} / {p99:7.3f}   "
                        f"({med / b * 1000:.1f} us per coil)"
                    )


def _distilled_shape(settings, run, meta, td, agent):
    """A policy file of the actor ``algo=mpc_sql`` trains (its shape, untrained weights)."""
    from flatness.cli.compose import shipped_algo
    from flatness.data.mdp import policy_observation
    from flatness.models import make_actor
    from flatness.training.policy import save_policy

    names, stats = policy_observation(meta)
    hidden = shipped_algo("mpc_sql")["networks"]["hidden_sizes"]
    torch.manual_seed(0)
    actor = make_actor(stats, len(meta["mdp"]["action"]), hidden_sizes=hidden)
    path = run / "distilled.pt"
    info = {"limits": _limits(settings, td, meta)}
    networks = {"hidden_sizes": hidden}
    bounds = agent.design.low, agent.design.high
    save_policy(
        path, actor, "deterministic", networks, stats, *bounds, info, names,
        action_names=meta["mdp"]["action"], stand=meta["stand"],
    )  # fmt: skip
    return path


def _limits(settings, td, meta):
    return operating_limits(td, meta, settings.dataset.validation.flatness_limit)


if __name__ == "__main__":
    main()
