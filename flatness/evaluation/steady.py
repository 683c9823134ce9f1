"""The steady-rolling protocol, the headline: every controller takes over mid-coil, after
the head end, from the same state, and is scored over ``eval.steady_horizon`` samples
(:func:`steady_comparison`); in the learned model from logged mid-coil states beside the
logged behaviour (and a behaviour clone), on the true plant beside the yardsticks; and
FQE's second opinion on the log (:func:`fqe_opinion`)."""

from __future__ import annotations

from typing import Any

import torch
from tensordict import TensorDictBase

from flatness.controllers.handover import AsExported, Handover
from flatness.controllers.pi import PIParams
from flatness.evaluation.ood import ood_check, ood_share, ood_verdict
from flatness.evaluation.rollout import (
    closed_loop,
    env_target,
    error_stats,
    factory_pi,
    flatness_stats,
    next_flatness,
)
from flatness.evaluation.statistics import (
    N_BOOT,
    gap_closed,
    group_change,
    paired_bootstrap,
    percent_change,
)
from flatness.evaluation.testbed import Testbed
from flatness.evaluation.yardsticks import INTEGRAL_GAINS, integral, plant_baselines
from flatness.objectives.fqe import FQEParams, fqe_scores
from flatness.stand import Stand, paper


def steady_window(rollout: TensorDictBase, start: int) -> TensorDictBase:
    """The samples of a rollout from the handover on (``[B, T - start]``)."""
    return rollout[:, start:]


@torch.no_grad()
def steady_comparison(
    make_env: Any,
    policy: Any,
    start: int,
    horizon: int,
    pi_seed: int,
    env_seed: int,
    pi_params: PIParams | None = None,
    sample_period_s: float = 0.2,
    stand: Stand | None = None,
    baselines: dict[str, Any] | None = None,
    n_boot: int = N_BOOT,
    setpoints: Any = None,
    versus: tuple[str, ...] = (),
    ood: Any = None,
    groups: Any = None,
) -> tuple[dict[str, Any], dict[str, torch.Tensor]]:
    """Steady rolling on a simulated mill: every controller takes over at sample ``start``
    (after the head end) from the factory PI that rolled the head end, on the same coils
    with the same random numbers, and is scored over the next ``horizon`` samples.

    ``baselines``: name -> ``factory(env)`` of a controller (``None``: the factory PI as it
    ran); the result holds each one's statistics, the policy against the PI as in the paper's
    protocol (mean / STD change, paired bootstrap intervals) and, with an ``oracle``
    baseline, the fraction of the PI -> oracle gap the policy closes.

    ``start=0`` (a learned model's episodes, which start mid-coil from logged states): no
    head end is rolled; the PI warm-starts from ``setpoints(env)`` (the logged setpoints of
    the states the env drew).

    ``versus``: baselines the policy is also compared with as with the PI (``result["versus"]
    [name]``: the *policy's* % change of mean and STD against that baseline, paired bootstrap
    intervals), e.g. the behaviour clone that stands for a mill's own controller; a
    baseline's own ``mean_abs_change_pct`` is that baseline against the PI.

    ``ood``: ``window -> dict`` (:func:`~flatness.evaluation.ood.ood_share`), at ``"ood"``.

    ``groups``: ``env -> [episodes]``, the coil each episode starts on (a learned model's
    episodes, several from one logged coil): the intervals resample whole coils
    (:func:`~flatness.evaluation.statistics.paired_bootstrap`); None: each episode is its own
    coil (the plant's).
    """
    params = pi_params if pi_params is not None else PIParams()
    kinds: dict[str, Any] = {"pi": None, "policy": lambda env: policy, **(baselines or {})}
    windows, target, groups = _windows(
        make_env, kinds, start, horizon, (pi_seed, env_seed), params, sample_period_s,
        stand, setpoints, groups,
    )  # fmt: skip
    err = {k: next_flatness(v) - target for k, v in windows.items()}
    stats = {k: flatness_stats(v, target) for k, v in windows.items()}
    counts = zone_counts(err["pi"])
    for k, v in windows.items() if ood is not None else ():
        stats[k]["ood"] = ood(v)  # the share of its steps out of the data
    result = {
        "steps": [start, start + horizon],
        "horizon": horizon,
        "episodes": int(err["pi"].shape[0]),
        # what the intervals resample: the coils the episodes start on, or the episodes
        "interval_over": "episodes" if groups is None else f"{len(groups.unique())} coils",
        "policy": stats["policy"],
        "pi": stats["pi"],
        **_against(stats, err, "pi", n_boot, env_seed, groups),
        "zone_groups": _zone_groups(stand, stats, counts),
        # a measuring roll's: the samples per zone its strips covered (0: no figure)
        **({"zone_samples": counts} if counts else {}),
        "baselines": {k: dict(stats[k]) for k in kinds if k not in ("pi", "policy")},
    }
    for base in result["baselines"].values():
        base["mean_abs_change_pct"] = percent_change(base["mean_abs"], stats["pi"]["mean_abs"])
    if versus:
        result["versus"] = {k: _against(stats, err, k, n_boot, env_seed, groups) for k in versus}
    if "oracle" in stats:
        result["gap_closed"] = gap_closed(
            stats["policy"]["mean_abs"], stats["pi"]["mean_abs"], stats["oracle"]["mean_abs"]
        )
    traces = {f"{k}_flatness": next_flatness(windows[k]).clone() for k in ("policy", "pi")}
    traces.update({f"{k}_action": windows[k]["action"].clone() for k in ("policy", "pi")})
    # where the window starts, the same for every controller (at the handover)
    traces["initial_observation"] = windows["policy"]["observation"][:, 0].clone()
    return result, traces


def _zone_groups(stand: Stand | None, stats: dict[str, Any], counts: list[int] | None):
    """The change of mean |flatness - target| per zone group across the width, each zone
    weighed by its samples ``counts`` (fewer where a strip left it uncovered)."""
    groups = (stand or paper()).zone_groups()
    return group_change(groups, stats["policy"]["mean_abs"], stats["pi"]["mean_abs"], counts)


def zone_counts(err: torch.Tensor) -> list[int] | None:
    """The samples per zone of ``err`` ``[episodes, steps, zones]`` where a strip left some
    uncovered (NaN); None where every zone has every sample."""
    ok = torch.isfinite(err)
    return None if ok.all() else ok.sum((0, 1)).tolist()


def _windows(
    make_env: Any,
    kinds: dict[str, Any],
    start: int,
    horizon: int,
    seeds: tuple[int, int],
    params: PIParams,
    sample_period_s: float,
    stand: Stand | None,
    setpoints: Any,
    groups: Any,
) -> tuple[dict[str, TensorDictBase], torch.Tensor, torch.Tensor | None]:
    """Each controller of ``kinds`` (name -> factory, None: the factory PI) rolled on a fresh
    env of seed ``seeds[1]`` with the PI of seed ``seeds[0]`` on the head end: the steady
    windows, the target, and the coils the episodes start on (``groups(env)``, or None)."""
    pi_seed, env_seed = seeds
    windows, target = {}, None
    for name, factory in kinds.items():
        env = make_env(env_seed)
        target = env_target(env)
        warm = factory_pi(env, pi_seed, params, sample_period_s, stand)
        ctrl = None if factory is None else factory(env)
        given = None if setpoints is None else (lambda env=env: setpoints(env))
        if start == 0:  # no head end: the PI itself takes over from the given setpoints
            warm, ctrl = None, warm if ctrl is None else ctrl
        rollout = closed_loop(env, Handover(warm, ctrl, start, given), start + horizon)
        if groups is not None and name == "pi":  # every controller's env draws the same
            groups = torch.as_tensor(groups(env))
        windows[name] = steady_window(rollout, start)
    return windows, target, groups


def _against(
    stats: dict[str, Any],
    err: dict[str, torch.Tensor],
    name: str,
    n_boot: int,
    seed: int,
    groups: torch.Tensor | None = None,
) -> dict[str, Any]:
    """The policy against controller ``name``: % change of mean and STD of |flatness -
    target| per state, with paired bootstrap 95 % intervals over episodes or, given
    ``groups``, over the coils they start on."""
    p, q = stats["policy"], stats[name]
    return {
        "mean_abs_change_pct": percent_change(p["mean_abs"], q["mean_abs"]),
        "std_abs_change_pct": percent_change(p["std_abs"], q["std_abs"]),
        "ci95": paired_bootstrap(err["policy"].abs(), err[name].abs(), n_boot, seed, groups=groups),
    }


@torch.no_grad()
def log_tuned_integral(
    bench: Testbed, grid: tuple[float, ...] = INTEGRAL_GAINS
) -> tuple[float, dict[str, Any]]:
    """The simple yardstick tuned from the log alone: the :class:`IntegralController` (integral
    action on the Testbed's ``integral_law``: the factory PI's loops with the setup model's
    efficiencies, or on a mill's own data the steady gains identified from the log) whose
    gain of ``grid`` gives the lowest mean |flatness - target| in steady rolling in the
    learned model, on a quarter of the final episodes (at least 8) drawn with other random
    numbers than the final comparison's (``eval.seed + 1``). Its gain and the grid's scores."""
    p, kw = bench.params, bench.pi_kwargs
    episodes, seed = max(8, p.final_episodes // 4), p.seed + 1
    scores = []
    for gain in grid:
        env = bench.pnn_env(episodes, seed, steady=True)
        ctrl = integral(gain, bench.integral_law, kw["stand"])(env)
        handover = Handover(None, ctrl, 0, lambda env=env: bench.logged_setpoints(env))
        rollout = closed_loop(env, handover, p.steady_horizon)
        scores.append(flatness_stats(rollout, env_target(env))["mean_abs_all"])
    best = min(range(len(grid)), key=scores.__getitem__)
    tuning = {"gain": grid[best], "grid": list(grid), "mean_abs": scores, "episodes": episodes}
    return grid[best], tuning


CLONE_TOLERANCE_PCT = 5.0  # [%] a clone worse than the logged behaviour by more: no stand-in


def clone_fidelity(clone: dict[str, Any], logged: dict[str, Any]) -> dict[str, Any]:
    """How well the behaviour clone stands for the mill's controller: its mean |flatness -
    target| per state in the learned model against the logged behaviour's over the same
    windows of the same test coils, as a % change (positive: the clone worse), and whether it
    is within :data:`CLONE_TOLERANCE_PCT` in every state (``faithful``; ``worse_states``,
    counted from 1, where it is not)."""
    change = percent_change(clone["mean_abs"], logged["mean_abs"])
    worse = [i + 1 for i, c in enumerate(change) if not c <= CLONE_TOLERANCE_PCT]
    return {
        "mean_abs_change_pct": change,
        "tolerance_pct": CLONE_TOLERANCE_PCT,
        "worse_states": worse,
        "faithful": not worse,
    }


def fidelity_note(fidelity: dict[str, Any] | None) -> str | None:
    """Why a mill's own data is judged against its logged behaviour though it has a clone:
    the states where the clone plays worse than the log beyond the tolerance; None where the
    clone is faithful (or there is none)."""
    if not fidelity or fidelity["faithful"]:
        return None
    worse = fidelity["worse_states"]
    shown = ", ".join(f"{fidelity['mean_abs_change_pct'][i - 1]:+.0f} %" for i in worse)
    return (
        f"the behaviour clone plays the mill's controller worse than the log in state "
        f"{', '.join(map(str, worse))} ({shown} mean |flatness - target| against the logged "
        f"behaviour on the same windows, more than {fidelity['tolerance_pct']:g} %): judged "
        "against the logged behaviour instead"
    )


def own_reference(steady: dict[str, Any]) -> str:
    """What a mill's own data's policy is judged against (``final["reference"]``):
    ``"clone"``, the behaviour clone of its controller, where it is faithful to the logged
    behaviour (:func:`clone_fidelity`), else ``"logged"``, the logged behaviour itself."""
    fidelity = steady.get("clone_fidelity")
    return "clone" if fidelity is not None and fidelity["faithful"] else "logged"


# the baseline of the out-of-data check, as its text names it
OOD_BASELINES = {
    "pi": "the factory PI",
    "clone": "the behaviour clone",
    "logged": "the logged behaviour",
}


def out_of_data(
    steady: dict[str, Any], known_pi: bool, ref: dict[str, Any]
) -> tuple[dict[str, Any], str | None]:
    """The out-of-data check of the policy's steady rollouts against its baseline's on the
    same windows (:func:`flatness.evaluation.ood.ood_check`): the factory PI where it is
    known (``known_pi``), else the behaviour clone (the mill's controller as the model plays
    it, also where the verdict compares with the logged behaviour instead) and, without a
    clone, the logged behaviour's one-step share. ``(the check, the warning or None)``."""
    name = "pi" if known_pi else "clone" if "clone" in steady["baselines"] else "logged"
    base = steady["pi"] if name == "pi" else steady["baselines"][name]
    label = OOD_BASELINES[name]
    policy = steady["policy"]["ood"]
    check = {"baseline": name, **ood_check(policy, base["ood"], label)}
    return check, ood_verdict(policy, base["ood"], label, ref)


def in_model(
    bench: Testbed, policy: Any, clone: Any = None, log_tuned: float | None = None
) -> tuple[dict[str, Any], dict[str, torch.Tensor]]:
    """Steady rolling in the learned model: episodes from logged mid-coil states, the PI
    warm-started from the setpoints logged there; the logged behaviour over the same
    windows, and the policy against it (``versus.logged``: for the offset-free model the
    policy on the log's own disturbance, :func:`replayed_errors`, so that the log is
    compared with the log's disturbance, not with the model's; ``policy_on`` says which)
    and, given, the behaviour clone (with its fidelity to the logged behaviour,
    :func:`clone_fidelity`) and the integral controller of gain ``log_tuned``
    (:func:`log_tuned_integral`) beside it; the out-of-data check against the policy's
    baseline (:func:`out_of_data`)."""
    p, kw = bench.params, bench.pi_kwargs
    ref = bench.out_of_data_reference()
    baselines = {} if clone is None else {"clone": lambda env: clone}
    if log_tuned is not None:
        baselines["integral_log_tuned"] = integral(log_tuned, bench.integral_law, kw["stand"])
    extra = {"baselines": baselines} if baselines else {}
    steady, tr = steady_comparison(
        lambda s: bench.pnn_env(p.final_episodes, s, steady=True),
        policy,
        0,
        p.steady_horizon,
        pi_seed=p.seed,
        env_seed=p.seed,
        setpoints=bench.logged_setpoints,
        versus=("clone",) if clone is not None else (),
        ood=lambda window: ood_share(window, ref),
        groups=bench.episode_coils,
        **extra,
        **bench.pi_kwargs,
    )
    steady["steps"] = [p.steady_start, p.steady_start + p.steady_horizon]
    steady["origin"] = "logged states"  # from logged states at sample >= steady_start
    rows, target = bench.logged_rows(p.final_episodes, p.seed)  # the windows' own log
    logged_err, coils = bench.logged_errors(rows, target)
    logged = error_stats(logged_err)
    logged["mean_abs_change_pct"] = percent_change(logged["mean_abs"], steady["pi"]["mean_abs"])
    policy_err, on = (tr["policy_flatness"] - target).abs(), "the learned model's disturbance"
    replayed = replayed_errors(bench, policy, target)
    if replayed is not None:
        policy_err, on = replayed, REPLAYED
    steady.setdefault("versus", {})["logged"] = {
        **versus_logged(policy_err, logged_err, coils, p.seed),
        "policy_on": on,
        "policy_mean_abs": error_stats(policy_err)["mean_abs"],
    }
    logged["ood"] = bench.logged_ood(rows)
    steady["baselines"] = {"logged": logged, **steady.get("baselines", {})}
    if clone is not None:
        steady["clone_fidelity"] = clone_fidelity(steady["baselines"]["clone"], logged)
    steady["ood_check"], steady["ood_warning"] = out_of_data(
        steady, bench.pi_params is not None, ref
    )
    return steady, tr


REPLAYED = "the log's own disturbance"  # versus.logged.policy_on of a replayed comparison


def replayed_errors(bench: Testbed, policy: Any, target: torch.Tensor) -> torch.Tensor | None:
    """The policy's |flatness - target| ``[episodes, steps, 4]`` over the steady episodes of
    the learned model, each on the log's own disturbance after its start
    (:meth:`Testbed.replay_env`): what the verdict compares with the logged behaviour on the
    same windows, the model's error left in its response to the policy's moves alone. None
    where the model cannot replay the log (the PNN)."""
    p = bench.params
    env = bench.replay_env(p.final_episodes, p.seed)
    if env is None:
        return None
    handover = Handover(None, policy, 0, lambda: bench.logged_setpoints(env))  # as in_model's
    rollout = closed_loop(env, handover, p.steady_horizon)
    return (next_flatness(rollout) - target).abs()


def versus_logged(
    policy: torch.Tensor, logged: torch.Tensor, coils: torch.Tensor, seed: int
) -> dict[str, Any]:
    """The policy in the model against the logged behaviour over the same windows (``policy``,
    ``logged``: their |flatness - target| ``[episodes, steps, 4]``, each episode paired with
    the log's own window from its start): % change of mean and STD per state, with paired
    bootstrap 95 % intervals over the ``coils`` the windows lie on (a mill's own data's
    baseline where its behaviour clone is not faithful)."""
    stats = {"policy": error_stats(policy), "logged": error_stats(logged)}
    return _against(stats, {"policy": policy, "logged": logged}, "logged", N_BOOT, seed, coils)


def on_plant(
    bench: Testbed,
    policy: Any,
    limited: Any = None,
    teacher: Any = None,
    log_tuned: float | None = None,
    detuned: Any = None,
) -> tuple[dict[str, Any], dict[str, torch.Tensor]]:
    """Steady rolling on the true plant: every controller takes over from the factory PI's
    head end on the same coils with the same random numbers, beside the yardsticks
    (:func:`flatness.evaluation.yardsticks.plant_baselines`) and, given ``limited``, the
    policy as its export runs it (with its rate limit, from the handover on); given
    ``teacher`` (the controller a distilled policy learned from, physical units), the
    teacher beside them and the policy against it (``versus.teacher``); given ``log_tuned``,
    the integral controller of that gain (:func:`log_tuned_integral`); given ``detuned``, the
    policy as a detuned start exports it (half the rate limit), from the handover on."""
    p = bench.params
    params = bench.pi_params if bench.pi_params is not None else PIParams()
    kw = bench.pi_kwargs
    baselines = plant_baselines(
        params, bench.mill, p.seed, kw["sample_period_s"], kw["stand"], log_tuned
    )
    if limited is not None:  # the policy as its export runs it, from the handover on
        baselines["policy_rate_limited"] = lambda env: AsExported(limited)
    if detuned is not None:
        baselines["policy_detuned"] = lambda env: AsExported(detuned)
    if teacher is not None:
        baselines["teacher"] = lambda env: teacher
    return steady_comparison(
        lambda s: bench.mill_env(s, p.steady_start + p.steady_horizon),
        policy,
        p.steady_start,
        p.steady_horizon,
        pi_seed=p.seed,
        env_seed=p.seed,
        baselines=baselines,
        versus=("teacher",) if teacher is not None else (),
        **kw,
    )


def fqe_opinion(bench: Testbed, policy: Any) -> dict[str, Any]:
    """A second opinion from the log alone: FQE (:mod:`flatness.objectives.fqe`) of the
    policy and of the factory PI on the train transitions, valued at the steady
    protocol's logged starts, as ``-(1 - γ) V`` (comparable with a mean |flatness -
    target|, lower is better). Blind to the closed loop: it sees a controller only
    through its actions at logged states (docs/evaluation.md, "FQE: why it is not a second
    opinion")."""
    p, kw = bench.params, bench.pi_kwargs
    zoo = {
        "policy": lambda env: policy,
        "pi": lambda env: factory_pi(
            env, p.seed, kw["pi_params"], kw["sample_period_s"], kw["stand"]
        ),
    }
    params = FQEParams(seed=p.seed, steps=p.fqe_steps)
    rows = bench.steady_rows[: p.final_episodes]
    values = fqe_scores(zoo, bench.td, bench.meta, rows, params, eval_split=p.split)
    return {
        "policy": values["policy"],
        "pi": values["pi"],
        "change_pct": 100.0 * (values["policy"] - values["pi"]) / abs(values["pi"]),
        "gamma": params.gamma,
        "starts": len(rows),
    }
