"""Does an evaluation model rank controllers the way the plant does?

A *zoo* of candidate controllers (:func:`default_zoo`: PI variants, fixed integral
controllers over a range of gains, holding the setpoints; the learned policies and a user's
own candidates are added by ``benchmarks/studies/bench_ranking.py``) is scored with the steady
protocol (:func:`steady_scores`) on the true plant and in every learned model, and by FQE on
the log (:func:`flatness.objectives.fqe.fqe_scores`). Each zoo entry is a *factory*: ``env ->
policy``, called anew for every evaluation, so that stateful controllers start fresh.

A user's file of candidates (``--zoo FILE.py``) defines ``zoo(context)`` returning
``{name: policy}`` (:func:`load_user_zoo`): each policy a TensorDict module reading the
env's ``observation`` (the history MDP's stacked frames), ``flatness`` (the 4 measured
values) and ``is_init``, writing ``action`` (the 4 absolute setpoints), stateful if it needs
to be, with an optional ``warm_start(setpoints)`` called where it takes over mid-coil.
"""

from __future__ import annotations

import dataclasses
import importlib.util
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from scipy import stats as scipy_stats
from tensordict import TensorDictBase

from flatness import schema
from flatness.controllers.handover import Handover, HoldSetpoints
from flatness.controllers.integral import pi_loop_law
from flatness.controllers.pi import PIParams, quiet_pi_params, retuned_pi_params
from flatness.evaluation.rollout import closed_loop, env_target, factory_pi, next_flatness
from flatness.evaluation.statistics import finite_mean
from flatness.evaluation.yardsticks import INTEGRAL_GAINS, integral
from flatness.schema import ConfigError
from flatness.stand import Stand, paper

Factory = Callable[[Any], Any]


@dataclass
class Context:
    """What a zoo builder gets: the batch, the sample period, the stand, the target."""

    batch_size: int
    sample_period_s: float
    stand: Stand
    target: list[float]


def _pi(params: PIParams, dt: float, stand, seed: int, target=None) -> Factory:
    return lambda env: factory_pi(env, seed, params, dt, stand, target)


def default_zoo(
    pi: PIParams, mill: Any, dt: float, stand: Stand | None, seed: int
) -> dict[str, Factory]:
    """The non-learned candidates on ``stand`` (default the paper's): 8 PI variants,
    holding, 6 integral controllers."""
    stand = paper() if stand is None else stand
    lam = list(pi.closed_loop_time_s)
    zoo = {
        "pi": _pi(pi, dt, stand, seed),
        "pi_quiet": _pi(quiet_pi_params(pi), dt, stand, seed),
        "pi_retargeted": _pi(quiet_pi_params(pi), dt, stand, seed, schema.TABLE1_TARGET),
        "pi_deadband_half": _pi(
            dataclasses.replace(quiet_pi_params(pi), deadband=[d / 2 for d in pi.deadband]),
            dt,
            stand,
            seed,
        ),
        "pi_deadband_zero": _pi(
            dataclasses.replace(quiet_pi_params(pi), deadband=[0.0] * 4), dt, stand, seed
        ),
        "pi_slow": _pi(
            dataclasses.replace(quiet_pi_params(pi), closed_loop_time_s=[2 * v for v in lam]),
            dt,
            stand,
            seed,
        ),
        "pi_fast": _pi(
            dataclasses.replace(quiet_pi_params(pi), closed_loop_time_s=[v / 4 for v in lam]),
            dt,
            stand,
            seed,
        ),
        "hold": lambda env: HoldSetpoints(),
    }
    if mill is not None:
        zoo["pi_retuned"] = _pi(retuned_pi_params(pi, mill), dt, stand, seed)
    for g in INTEGRAL_GAINS:
        zoo[f"integral_{g:g}"] = integral(g, pi_loop_law(pi, stand), stand)
    return zoo


def load_user_zoo(path: str | Path, dt: float, stand: Stand | None) -> dict[str, Factory]:
    """The candidates of a user's file: its ``zoo(context)`` returns ``{name: policy}``;
    each name becomes a factory that calls ``zoo`` anew (fresh state per evaluation).
    ``stand``: the stand the candidates control (default the paper's), ``context.stand``."""
    stand = paper() if stand is None else stand
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"--zoo {path}: no such file")
    spec = importlib.util.spec_from_file_location(f"user_zoo_{path.stem}", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    build = getattr(module, "zoo", None)
    if not callable(build):
        raise ConfigError(
            f"--zoo {path}: define a function zoo(context) returning {{name: policy}}"
        )

    def context(env) -> Context:
        return Context(int(env.batch_size[0]), dt, stand, env_target(env).tolist())

    probe = build(Context(1, dt, stand, list(stand.target)))
    if not isinstance(probe, dict) or not probe:
        raise ConfigError(f"--zoo {path}: zoo(context) must return a non-empty {{name: policy}}")
    return {f"user:{name}": (lambda env, name=name: build(context(env))[name]) for name in probe}


# --------------------------------------------------------------------------- scoring
@torch.no_grad()
def steady_scores(
    make_env: Callable[[int], Any],
    zoo: dict[str, Factory],
    start: int,
    horizon: int,
    seed: int,
    warmup: Factory | None = None,
    setpoints: Callable[[Any], torch.Tensor] | None = None,
    ood: Callable[[TensorDictBase], dict] | None = None,
) -> dict[str, dict[str, Any]]:
    """Each controller's mean |flatness − target| over the steady window (lower is better),
    every one from the same env seed: on a simulated plant taking over at ``start`` from
    ``warmup`` (the factory PI); in a learned model (``start=0``) warm-started from
    ``setpoints(env)``. With ``ood``, the share of its steps out of the data too."""
    out = {}
    for name, factory in zoo.items():
        env = make_env(seed)
        ctrl = factory(env)
        given = None if setpoints is None else (lambda env=env: setpoints(env))
        warm = None if warmup is None or start == 0 else warmup(env)
        rollout = closed_loop(env, Handover(warm, ctrl, start, given), start + horizon)
        window = rollout[:, start:]
        err = (next_flatness(window) - env_target(env)).abs()
        entry = {
            "mean_abs": float(finite_mean(err)),
            "mean_abs_per_state": finite_mean(err, (0, 1)).tolist(),
        }
        if ("next", "model_disagreement") in window.keys(True):
            entry["disagreement"] = float(window["next", "model_disagreement"].mean())
        if ood is not None:
            entry["ood"] = ood(window)
        out[name] = entry
    return out


def spearman(a: dict[str, float], b: dict[str, float]) -> float:
    """Spearman's ρ between two scores over the names they share."""
    names = [n for n in a if n in b]
    return float(scipy_stats.spearmanr([a[n] for n in names], [b[n] for n in names]).statistic)


def pick_versus_best(model: dict[str, float], plant: dict[str, float]) -> dict[str, Any]:
    """The model's pick (its lowest score) and what the plant says of it against the plant's
    own best: ``regret_pct`` = how much worse the pick is on the plant, in %."""
    pick = min(model, key=model.get)
    best = min(plant, key=plant.get)
    return {
        "pick": pick,
        "pick_plant": plant[pick],
        "best": best,
        "best_plant": plant[best],
        "regret_pct": 100.0 * (plant[pick] - plant[best]) / plant[best],
    }
