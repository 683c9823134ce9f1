"""Do the evaluation models rank controllers the way the plant does?

    python -m benchmarks.studies.bench_ranking [--episodes 64] [--steps 2000] [--zoo FILE.py]
        [--fqe] [--overrides data.num_coils=100 ...]

Builds the default dataset with ``mdp=history`` (the embedded mill, 100 coils, as
``flatness-data mdp=history``), fits the evaluation models on it (the PNN, ``model=pnn``,
and the offset-free ensemble, ``model=offset_free``, both cached like the main job's) and a
zoo of controllers (:mod:`flatness.evaluation.ranking`): 9 PI variants (factory, quiet,
retargeted to the Table 1 curve, half and no deadband, slower and faster, re-tuned), holding
the setpoints, 6 integral controllers over gains up to ones the dead time makes unstable, and
4 learned
policies trained ``--steps`` updates on the dataset (BC, TD3+BC and SQL at alpha 2.5, SQL at
the paper's alpha 20); ``--zoo FILE.py`` adds a user's own (``zoo(context)`` returns
``{name: policy}``, docs/evaluation.md, "Your own candidates").

Every controller is scored with the steady protocol: ``--episodes`` episodes of 250 samples
from sample 50 of a coil, the same coils and random numbers for all; on the true plant
(taking over from the factory PI's head end) and in each model (warm-started from logged
test-coil states); and, with ``--fqe``, by FQE on the train coils (value at the same logged
starts: it ranks the zoo unlike the plant and takes most of the benchmark's time,
docs/evaluation.md, "FQE: why it is not a second opinion"). It
prints each controller's scores, then per model Spearman's rho against the plant, the
plant score of the model's pick against the plant's best, how many controllers the
out-of-data warning flags (each against the factory PI's share of outside steps in that
model, the baseline a run's warning uses: :func:`flatness.evaluation.ood.ood_flagged`), and as
its last line ``rho <model>=<value> ...``.
"""

from __future__ import annotations

import argparse
import sys
import time

import torch

from flatness.cli.compose import build_and_load, compose_config
from flatness.cli.config import run_settings


def learned(overrides: list[str], td, meta, steps: int, seed: int) -> dict:
    """The learned candidates: short runs of BC, TD3+BC, SQL (alpha 2.5 and 20)."""
    from flatness.training import Agent

    runs = {
        "bc": ["algo=bc"],
        "td3bc_a2.5": ["algo=td3bc"],
        "sql_a2.5": ["algo=sql", "algo.loss.alpha=2.5"],
        "sql_a20": ["algo=sql"],
    }
    out = {}
    for name, extra in runs.items():
        settings = run_settings(compose_config(*overrides, *extra, f"seed={seed}"))
        agent = Agent.build(settings, td, meta)
        t0 = time.perf_counter()
        for _ in range(steps):
            agent.updater.update(agent.buffer.sample())
        policy = agent.policy()
        out[name] = lambda env, policy=policy: policy
        print(f"trained {name}: {steps} updates in {time.perf_counter() - t0:.0f} s", flush=True)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--episodes", type=int, default=64)
    ap.add_argument("--steps", type=int, default=2000, help="updates of each learned policy")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--zoo", default=None, help="a file defining zoo(context) -> {name: policy}")
    ap.add_argument(
        "--fqe", action="store_true", help="FQE's ranking too (slow; ranks unlike the plant)"
    )
    ap.add_argument("--overrides", nargs="*", default=[], help="config overrides")
    args = ap.parse_args()
    torch.manual_seed(args.seed)

    from flatness.envs import MillEnv
    from flatness.evaluation import EvalParams, Evaluator, factory_pi
    from flatness.evaluation.ood import ood_flagged, ood_share
    from flatness.evaluation.ranking import (
        default_zoo,
        load_user_zoo,
        pick_versus_best,
        spearman,
        steady_scores,
    )
    from flatness.models.dynamics import evaluation_model, read_model_config
    from flatness.objectives.fqe import fqe_scores
    from flatness.stand import Stand

    t_start = time.perf_counter()
    overrides = ["mdp=history", *args.overrides]
    cfg = compose_config(*overrides)
    settings = run_settings(cfg)
    config, request = settings.config, settings.dataset
    path, td, meta = build_and_load(cfg)
    dt = meta["sample_period_s"]
    stand = Stand.from_meta(meta)
    pi_params, mill = request.controller, request.mill
    ep = EvalParams.from_dict({**config["eval"], "final_episodes": args.episodes}, "eval")
    start, horizon, seed = ep.steady_start, ep.steady_horizon, ep.seed

    zoo = default_zoo(pi_params, mill, dt, stand, seed)
    if args.zoo:
        zoo.update(load_user_zoo(args.zoo, dt, stand))
    zoo.update(learned(overrides, td, meta, args.steps, args.seed))
    print(f"zoo: {len(zoo)} controllers", flush=True)

    history = int(meta["mdp"]["history"])
    actual = any(n.endswith("_actual") for n in meta["mdp"]["frame"])

    def plant_env(s):
        return MillEnv(
            args.episodes,
            mill,
            coil_length=start + horizon,
            mdp="history",
            stand=stand,
            seed=s,
            target=meta["mdp"].get("target"),
            history=history,
            actual=actual,
        )

    t0 = time.perf_counter()
    scores = {
        "plant": steady_scores(
            plant_env,
            zoo,
            start,
            horizon,
            seed,
            warmup=lambda env: factory_pi(env, seed, pi_params, dt, stand),
        )
    }
    print(f"plant: {time.perf_counter() - t0:.0f} s", flush=True)
    flags = {}
    for name in ("pnn", "offset_free"):
        model_cfg = {**config["model"], "name": name}
        model_settings = read_model_config(model_cfg)
        t0 = time.perf_counter()
        model, _, _ = evaluation_model(path, model_settings, settings.cache_dir, verbose=False)
        fit_s = time.perf_counter() - t0
        ev = Evaluator(model, td, meta, ep, pi_params, mill, request.data.get("coil_length", 0))
        ref = ev.out_of_data_reference()
        t0 = time.perf_counter()
        scores[name] = steady_scores(
            lambda s, ev=ev: ev.pnn_env(args.episodes, s, steady=True),
            zoo,
            0,
            horizon,
            seed,
            setpoints=ev.logged_setpoints,
            ood=lambda w, ref=ref: ood_share(w, ref),
        )
        pi_share = scores[name]["pi"]["ood"]["share"]  # the baseline: the factory PI
        flags[name] = [
            n for n, v in scores[name].items() if ood_flagged(v["ood"]["share"], pi_share)
        ]
        print(f"{name}: model {fit_s:.0f} s, rollouts {time.perf_counter() - t0:.0f} s", flush=True)
    if args.fqe:
        ev_rows = ev.steady_rows[: args.episodes]
        t0 = time.perf_counter()
        fqe = fqe_scores(zoo, td, meta, ev_rows)
        scores["fqe"] = {n: {"mean_abs": v} for n, v in fqe.items()}
        print(f"fqe: {time.perf_counter() - t0:.0f} s", flush=True)

    plant = {n: v["mean_abs"] for n, v in scores["plant"].items()}
    models = [m for m in scores if m != "plant"]
    print()
    print(
        f"{'controller':22s} {'plant':>8s}"
        + "".join(f"{m:>13s}" for m in models)
        + "   out of data"
    )
    for n in sorted(plant, key=plant.get):
        row = f"{n:22s} {plant[n]:8.3f}" + "".join(
            f"{scores[m][n]['mean_abs']:13.3f}" for m in models
        )
        shares = [
            f"{m}:{100 * scores[m][n]['ood']['share']:.1f}%"
            for m in models
            if "ood" in scores[m][n]
        ]
        print(row + "   " + " ".join(shares))
    print()
    rhos = {}
    for m in models:
        sc = {n: v["mean_abs"] for n, v in scores[m].items()}
        rhos[m] = spearman(sc, plant)
        pick = pick_versus_best(sc, plant)
        flagged = ""
        if m in flags:  # against the factory PI's share in that model
            pi_share = 100 * scores[m]["pi"]["ood"]["share"]
            flagged = f", flags {len(flags[m])} (PI {pi_share:.1f} %): {', '.join(flags[m])}"
        print(
            f"{m}: Spearman rho {rhos[m]:+.2f}; its pick {pick['pick']} scores "
            f"{pick['pick_plant']:.3f} on the plant, the plant's best {pick['best']} "
            f"{pick['best_plant']:.3f} ({pick['regret_pct']:+.1f} %){flagged}"
        )
    print(f"total {time.perf_counter() - t_start:.0f} s", file=sys.stderr)
    print("rho " + " ".join(f"{m}={v:.3f}" for m, v in rhos.items()))


if __name__ == "__main__":
    main()
