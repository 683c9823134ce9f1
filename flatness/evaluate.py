"""Closed-loop evaluation: one code path for the true plant and the learned model.

:func:`closed_loop` rolls a policy (the factory PI, or a learned one in physical units) on
an environment — :class:`~flatness.plant.MillEnv` or :class:`~flatness.envs.PNNEnv`,
which it cannot tell apart — and :func:`flatness_stats` reduces the rollout to the
paper's figures: mean and std of |flatness| per state (Figs. 6–7) and the return.
:func:`compare_with_pi` runs a policy and the factory PI from the same initial states
with the same random numbers (the env is re-seeded for each) and gives the per-state
change of mean and STD of |flatness| in percent.

Example:
    >>> from flatness.envs import MillEnv
    >>> from flatness.plant import PIController
    >>> env = MillEnv(batch_size=4, coil_length=100, seed=0)
    >>> rollout = closed_loop(env, PIController(batch_size=4, seed=1), steps=20)
    >>> stats = flatness_stats(rollout)
    >>> len(stats["mean_abs"]), rollout["next", "reward"].shape
    (4, torch.Size([4, 20, 1]))
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.envs import CatFrames, Compose, EnvBase, InitTracker, TransformedEnv

from flatness import schema
from flatness.data.mdp import absolute_setpoints
from flatness.data.replay import split_view
from flatness.envs import MillEnv, PNNEnv, initial_states, steady_windows
from flatness.envs.offset_free_env import OffsetFreeEnv, context_windows
from flatness.envs.pnn_env import MODES, STARTS
from flatness.models.networks import ActionGuard
from flatness.models.offset_free import OffsetFreeEnsemble
from flatness.objectives.fqe import FQEParams, fqe_scores
from flatness.ood import ood_reference, ood_share, ood_verdict
from flatness.params import Params
from flatness.plant.pi import PIController, PIParams
from flatness.plant.reference import OneStepMPC
from flatness.schema import ConfigError

PROTOCOLS = ("steady", "paper")


@dataclass
class EvalParams(Params):
    """``eval.*`` (``conf/eval/default.yaml``): how policies are evaluated."""

    episodes: int = 32  # E PNNEnv episodes per evaluation during training
    horizon: int = 50  # H steps per episode (the paper's evaluation episodes)
    final_episodes: int = 128  # episodes of the final comparison with PI (each env)
    mode: str = "ts1"  # PNNEnv: "ts1" (sampled, a random elite per step) or "mean"
    split: str = "test"  # initial states from this split's coils
    start: str = "coil_start"  # ... at coil starts or at "any" step
    plant: bool = True  # also on MillEnv (ground truth) when the data is the simulated mill
    seed: int = 1000  # fixed: every evaluation sees the same initial states and noise
    # the headline protocol: "steady" (mid-coil starts after the head end, every controller
    # warm-started from the setpoints in force) or "paper" (``horizon`` steps from coil
    # starts, the paper's); both are reported, the headline first
    protocol: str = "steady"
    steady_start: int = 50  # [samples] where steady episodes start: after the head end
    steady_horizon: int = 250  # [samples] length of a steady episode
    # updates of the behaviour clone of the logged controller: a mill's own data's baseline
    # in the learned model (the data has no known factory PI); 0: none
    clone_steps: int = 3000
    fqe: bool = True  # a history MDP: FQE of the policy and the PI on the log beside the model
    fqe_steps: int = 1000  # Adam updates of each FQE critic (the policy's and the PI's)

    def check_values(self, key: str) -> None:
        for name in ("episodes", "horizon", "final_episodes", "steady_horizon"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise self.error(key, name, "must be an integer >= 1")
        steps = self.fqe_steps
        if isinstance(steps, bool) or not isinstance(steps, int) or steps < 1:
            raise self.error(key, "fqe_steps", "must be an integer >= 1 (eval.fqe=false: none)")
        steps = self.clone_steps
        if isinstance(steps, bool) or not isinstance(steps, int) or steps < 0:
            raise self.error(key, "clone_steps", "must be an integer >= 0 (0: no clone)")
        if self.protocol not in PROTOCOLS:
            raise self.error(key, "protocol", f"must be one of {PROTOCOLS}")
        start = self.steady_start
        if isinstance(start, bool) or not isinstance(start, int) or start < 0:
            raise self.error(key, "steady_start", "must be an integer >= 0")
        for name, allowed in (
            ("mode", MODES),
            ("start", STARTS),
            ("split", ("train", "val", "test")),
        ):
            if getattr(self, name) not in allowed:
                raise self.error(key, name, f"must be one of {allowed}")


@torch.no_grad()
def closed_loop(env: EnvBase, policy: Any, steps: int) -> TensorDictBase:
    """Roll ``policy`` on ``env`` for ``steps`` from a reset, without auto-reset.

    The env is wrapped in TorchRL's ``InitTracker`` (the PI sees coil starts in
    ``"is_init"``) and, for an env of the history MDP (``env.history``), in ``CatFrames``,
    which stacks its frames at ``"observation"`` (the policy's observation; the PI reads
    ``"flatness"``). To start a :class:`~flatness.envs.PNNEnv` where the true plant started,
    give it those states as its pool with ``draw="in_order"``.
    """
    tracked = TransformedEnv(env, history_transform(getattr(env, "history", None)))
    start = tracked.reset()
    return tracked.rollout(
        steps, policy, auto_reset=False, tensordict=start, break_when_any_done=False
    )


def history_transform(history: int | None) -> Compose:
    """What :func:`closed_loop` puts on an env: ``InitTracker`` and, for a history MDP
    (``history`` frames), ``CatFrames`` stacking ``"observation"`` in place, oldest first
    (the stacking :func:`flatness.data.mdp.history_index` reproduces for the dataset)."""
    parts = [InitTracker()]
    if history is not None:
        parts.append(CatFrames(history, -1, in_keys=["observation"], out_keys=["observation"]))
    return Compose(*parts)


def next_flatness(rollout: TensorDictBase) -> torch.Tensor:
    """The measured flatness after each step: ``("next", "flatness")`` where the env gives it
    (every flatness env), else the first four entries of the next observation."""
    if ("next", "flatness") in rollout.keys(True):
        return rollout["next", "flatness"]
    return rollout["next", "observation"][..., : schema.N_FLATNESS]


def flatness_stats(rollout: TensorDictBase, target: torch.Tensor | None = None) -> dict[str, Any]:
    """Mean and std of |flatness - target| per state over all rows and steps (``target``:
    ``mdp.target``, default :data:`flatness.schema.DEFAULT_TARGET`; what the reward
    measures), and the mean return."""
    flat = next_flatness(rollout)
    target = torch.tensor(schema.DEFAULT_TARGET) if target is None else target
    flat = (flat - target.to(flat)).abs()
    flat = flat.reshape(-1, schema.N_FLATNESS)
    ret = rollout["next", "reward"].sum(-2).mean()
    return {
        "mean_abs": flat.mean(0).tolist(),
        "std_abs": flat.std(0).tolist(),
        "mean_abs_all": float(flat.mean()),
        "return": float(ret),
    }


def percent_change(value: list[float], reference: list[float]) -> list[float]:
    """``100 (value − reference) / reference`` per entry (negative: a reduction)."""
    return [
        100.0 * (v - r) / r if r else float("nan") for v, r in zip(value, reference, strict=True)
    ]


def paired_bootstrap(
    policy_abs: torch.Tensor,
    pi_abs: torch.Tensor,
    n_boot: int = 2000,
    seed: int = 0,
    level: float = 0.95,
) -> dict[str, list[list[float]]]:
    """Paired bootstrap intervals of the % change of mean and STD of |flatness| per state.

    ``policy_abs`` and ``pi_abs`` are ``[episodes, steps, states]`` from the same initial
    states and random numbers; episodes are resampled with replacement, the *same* indices
    for both (the pairing), and the percentile interval at ``level`` is returned per state.
    """
    g = torch.Generator().manual_seed(seed)
    b, t = policy_abs.shape[:2]
    idx = torch.randint(0, b, (n_boot, b), generator=g)
    n = b * t  # samples in a resample, per state

    def mean_std(x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        # a resample's mean and (unbiased) STD from its episodes' sums and sums of squares,
        # in float64: [n_boot, S] without forming the [n_boot, b*T, S] resamples
        x = x.double()
        s1, s2 = x.sum(1)[idx].sum(1), x.square().sum(1)[idx].sum(1)
        var = ((s2 - s1.square() / n) / max(n - 1, 1)).clamp_min(0)
        return s1 / n, var.sqrt()

    (p_mean, p_std), (q_mean, q_std) = mean_std(policy_abs), mean_std(pi_abs)
    mean_change = 100 * (p_mean / q_mean - 1)
    std_change = 100 * (p_std / q_std - 1)
    lo, hi = (1 - level) / 2, 1 - (1 - level) / 2

    def interval(x: torch.Tensor) -> list[list[float]]:
        qs = torch.quantile(x.double(), torch.tensor([lo, hi], dtype=torch.float64), dim=0)
        return qs.T.tolist()

    return {
        "mean_abs_change_pct": interval(mean_change),
        "std_abs_change_pct": interval(std_change),
    }


def compare_with_pi(
    make_env: Any,
    policy: Any,
    steps: int,
    pi_seed: int,
    env_seed: int,
    pi_params: PIParams | None = None,
    sample_period_s: float = 0.2,
    bounds: dict[str, tuple[float, float]] | None = None,
    n_boot: int = 2000,
) -> tuple[dict[str, Any], dict[str, torch.Tensor]]:
    """``policy`` and the factory PI on two fresh envs from ``make_env(seed)``.

    Both envs get ``env_seed``: the same initial states and the same disturbance and noise
    draws where the env's randomness does not depend on the actions (common random
    numbers: PI against itself gives exactly 0 %). ``pi_params`` are the PI's (for the
    simulated mill: the controller that made the data). Returns the comparison — both
    stats, the % change of mean and STD of |flatness| per state with paired bootstrap 95 %
    intervals over episodes, the same split into the head end (the steps in which the PI
    holds its presets) and the rest — and the traces (signed flatness ``[B, T, 4]`` of
    policy and PI, their actions ``[B, T, 4]`` in physical units, the initial observations
    ``[B, obs_dim]`` and the model disagreement where the env reports it).
    """
    params = pi_params if pi_params is not None else PIParams()
    rollouts = {}
    for name in ("policy", "pi"):
        env = make_env(env_seed)
        target = env_target(env)
        actor = (
            policy
            if name == "policy"
            else factory_pi(env, pi_seed, params, sample_period_s, bounds)
        )
        rollouts[name] = closed_loop(env, actor, steps)
    stats = {k: flatness_stats(v, target) for k, v in rollouts.items()}
    flat = {k: next_flatness(v) for k, v in rollouts.items()}
    err = {k: v - target for k, v in flat.items()}  # what the reward measures
    head = min(steps, int(round(params.start_delay_s / sample_period_s)))
    phases = {}
    for phase, sl in (("head", slice(0, head)), ("rest", slice(head, steps))):
        if sl.start == sl.stop:
            continue
        mp = err["policy"][:, sl].abs().mean((0, 1)).tolist()
        mq = err["pi"][:, sl].abs().mean((0, 1)).tolist()
        phases[phase] = {
            "steps": [sl.start, sl.stop],
            "policy_mean_abs": mp,
            "pi_mean_abs": mq,
            "mean_abs_change_pct": percent_change(mp, mq),
        }
    result = {
        "policy": stats["policy"],
        "pi": stats["pi"],
        "mean_abs_change_pct": percent_change(stats["policy"]["mean_abs"], stats["pi"]["mean_abs"]),
        "std_abs_change_pct": percent_change(stats["policy"]["std_abs"], stats["pi"]["std_abs"]),
        "ci95": paired_bootstrap(err["policy"].abs(), err["pi"].abs(), n_boot, env_seed),
        "return_gain": stats["policy"]["return"] - stats["pi"]["return"],
        "phases": phases,
        "episodes": int(flat["policy"].shape[0]),
        "steps": steps,
    }
    traces = {f"{k}_flatness": v.clone() for k, v in flat.items()}
    # what the actuators did (the commanded setpoints, physical units, [B, T, 4]) and where
    # the episodes started (the same for both: common random numbers)
    traces.update({f"{k}_action": v["action"].clone() for k, v in rollouts.items()})
    traces["initial_observation"] = rollouts["policy"]["observation"][:, 0].clone()
    for k, v in rollouts.items():
        if ("next", "model_disagreement") in v.keys(True):
            d = v["next", "model_disagreement"].squeeze(-1)
            traces[f"{k}_disagreement"] = d
            result[k]["disagreement_mean"] = float(d.mean())
            result[k]["disagreement_p95"] = float(torch.quantile(d.flatten(), 0.95))
    return result, traces


def pi_return(
    env: EnvBase,
    steps: int,
    pi_seed: int,
    pi_params: PIParams | None = None,
    sample_period_s: float = 0.2,
    bounds: dict[str, tuple[float, float]] | None = None,
) -> float:
    """The factory PI's mean return on ``env``: the baseline of the learning curve when
    ``env`` is built like the curve's evaluation env (same episodes, same random numbers)."""
    pi = factory_pi(env, pi_seed, pi_params, sample_period_s, bounds)
    return flatness_stats(closed_loop(env, pi, steps), env_target(env))["return"]


def factory_pi(
    env: EnvBase,
    pi_seed: int,
    pi_params: PIParams | None = None,
    sample_period_s: float = 0.2,
    bounds: dict[str, tuple[float, float]] | None = None,
) -> PIController:
    """The factory PI (``pi_params``, default :class:`PIParams`) for every row of ``env``,
    regulating to the env's own target (``mdp.target``): one target for reward and PI."""
    return PIController(
        pi_params if pi_params is not None else PIParams(),
        batch_size=int(env.batch_size[0]),
        sample_period_s=sample_period_s,
        bounds=bounds,
        seed=pi_seed,
        observation_key="flatness",
        target=env_target(env).tolist(),
    )


def env_target(env: EnvBase) -> torch.Tensor:
    """The flatness target an environment's reward measures against (``mdp.target``)."""
    base = getattr(env, "base_env", env)
    target = getattr(base, "target", None)
    return torch.tensor(schema.DEFAULT_TARGET) if target is None else target.detach().cpu()


def trace_signals(meta: dict[str, Any]) -> list[dict[str, Any]]:
    """How the report labels the traced signals: for each flatness and actuator signal its
    schema name, its tag (the column of the mill's log it came from: ``data.columns`` of a
    historian export, the schema name for the simulator), unit, bounds and description."""
    columns = (meta.get("source", {}).get("config") or {}).get("columns") or {}
    out = []
    for kind, entries in (
        ("flatness", meta["schema"]["flatness"]),
        ("action", meta["schema"]["actions"]),
    ):
        for e in entries:
            sig = schema.SIGNALS[e["name"]]
            out.append(
                {
                    "name": e["name"],
                    "kind": kind,
                    "tag": columns.get(e["name"]) or e["name"],
                    "unit": e["unit"],
                    "low": e["low"],
                    "high": e["high"],
                    "description": sig.description,
                }
            )
    return out


def trace_start(view: TensorDictBase, meta: dict[str, Any], observation: torch.Tensor):
    """The logged coil an evaluation episode started from: ``{"coil_id", "step"}`` of the
    first transition of ``view`` (a split) whose observation is ``observation``, or None."""
    obs = view["observation"].float()
    observation = observation.float().reshape(-1)[-obs.shape[-1] :]  # a history's newest frame
    hit = (obs == observation.reshape(1, -1)).all(-1).nonzero()
    if not len(hit):
        return None
    row = int(hit[0, 0])
    return {"coil_id": meta["coil_ids"][int(view["coil_id"][row])], "step": int(view["step"][row])}


@torch.no_grad()
def logged_disagreement(env_factory: Any, observation: torch.Tensor, action: torch.Tensor):
    """The PNN's disagreement at logged (observation, action) pairs: the reference that
    tells whether a policy drives the model beyond the data (mean and 95th percentile)."""
    env = env_factory(observation)
    start = env.reset()
    start["action"] = action
    d = env.step(start)["next", "model_disagreement"].flatten()
    return {
        "mean": float(d.mean()),
        "p95": float(torch.quantile(d, 0.95)),
        "p99": float(torch.quantile(d, 0.99)),
        "values": d,
    }


class Handover(TensorDictModuleBase):
    """``warmup`` for the first ``start`` samples of an episode, then ``controller``, taking
    over bumplessly: a controller with a ``warm_start(setpoints)`` method (the PI) gets the
    setpoints in force at the handover; one without (a learned policy, the oracle, holding)
    just acts. The steady-rolling protocol runs every controller through the same head end
    with the factory PI, so that all of them take over from the same state.

    ``controller=None`` keeps ``warmup`` (the factory PI as it ran). ``start=0`` hands over
    at once (``warmup`` may be None), from ``setpoints`` (a tensor, or a callable giving
    one at the handover: e.g. the logged setpoints where a PNNEnv episode started).
    """

    def __init__(self, warmup: Any, controller: Any, start: int, setpoints=None) -> None:
        super().__init__()
        self.in_keys, self.out_keys = ["observation", "is_init"], ["action"]
        self.warmup, self.controller, self.start = warmup, controller, int(start)
        self.setpoints = setpoints
        self.t = 0

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        t, self.t = self.t, self.t + 1
        if self.controller is None or t < self.start:
            return self.warmup(tensordict)
        if t == self.start and hasattr(self.controller, "warm_start"):
            setpoints = self.setpoints
            if setpoints is None:
                setpoints = self.warmup.setpoint
            elif callable(setpoints):
                setpoints = setpoints()
            self.controller.warm_start(setpoints)
        if "is_init" in tensordict.keys():  # the controller takes over mid-coil
            tensordict.set("is_init", torch.zeros_like(tensordict.get("is_init")))
        return self.controller(tensordict)


class HoldSetpoints(TensorDictModuleBase):
    """The lower bound: hold the setpoints in force at the handover (``warm_start``)."""

    def __init__(self) -> None:
        super().__init__()
        self.in_keys, self.out_keys = ["observation"], ["action"]
        self.held = None

    def warm_start(self, setpoints: torch.Tensor) -> None:
        self.held = torch.as_tensor(setpoints, dtype=torch.float32).clone()

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        tensordict.set("action", self.held.to(tensordict.get("observation")).clone())
        return tensordict


class AsExported(TensorDictModuleBase):
    """A physical-units policy whose :class:`~flatness.models.networks.ActionGuard` takes
    over from the setpoints in force (``warm_start``), as an exported controller does from
    its ``previous_action``: with a rate limit, its first move after a handover is limited
    too."""

    def __init__(self, policy: Any) -> None:
        super().__init__()
        self.policy = policy
        self.in_keys, self.out_keys = list(policy.in_keys), ["action"]
        guards = [m for m in policy.modules() if isinstance(m, ActionGuard)]
        if len(guards) != 1:
            raise ValueError(f"expected one ActionGuard in the policy, found {len(guards)}")
        self.guard = guards[0]

    def warm_start(self, setpoints: torch.Tensor) -> None:
        self.guard.last = torch.as_tensor(setpoints, dtype=torch.float32).clone()

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        return self.policy(tensordict)


def retuned_pi_params(pi: PIParams, mill: Any) -> PIParams:
    """What a control engineer does with the factory PI in an afternoon, knowing the plant:
    the nominal efficiencies replaced by the true ones at the reference point (``mill``'s
    ``eff_*``: the setup model's mismatch gone, couplings still ignored), every shift tuned
    alike (no slow shift, no jitter), the closed-loop time constants at 1 s, the deadbands
    halved, no operator interventions and no dither."""
    return dataclasses.replace(
        pi,
        nominal_eff_force=list(mill.eff_force),
        nominal_eff_wr=list(mill.eff_wr),
        nominal_eff_ir=list(mill.eff_ir),
        nominal_eff_tilt=list(mill.eff_tilt),
        nominal_time_constant_s=list(mill.actuator_time_constant_s),
        shift_lambda_factors=[1.0, 1.0, 1.0],
        tuning_jitter_sd=0.0,
        closed_loop_time_s=[1.0, 1.0, 1.0, 1.0],
        deadband=[d / 2 for d in pi.deadband],
        operator_rate_per_s=0.0,
        dither_frac=0.0,
    )


def quiet_pi_params(pi: PIParams) -> PIParams:
    """The factory PI without operator interventions and dither."""
    return dataclasses.replace(pi, operator_rate_per_s=0.0, dither_frac=0.0)


def steady_window(rollout: TensorDictBase, start: int) -> TensorDictBase:
    """The samples of a rollout from the handover on (``[B, T - start]``)."""
    return rollout[:, start:]


def gap_closed(policy: list[float], pi: list[float], oracle: list[float]) -> list[float]:
    """Per state, the fraction of the PI -> oracle gap of mean |flatness - target| that a
    policy closes: 1 at the oracle, 0 at the PI, < 0 worse than the PI."""
    return [
        (q - p) / (q - o) if q != o else float("nan")
        for p, q, o in zip(policy, pi, oracle, strict=True)
    ]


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
    bounds: dict[str, tuple[float, float]] | None = None,
    baselines: dict[str, Any] | None = None,
    n_boot: int = 2000,
    setpoints: Any = None,
    versus: tuple[str, ...] = (),
    ood: Any = None,
) -> tuple[dict[str, Any], dict[str, torch.Tensor]]:
    """Steady rolling on a simulated mill: every controller takes over at sample ``start``
    (after the head end) from the factory PI that rolled the head end, on the same coils
    with the same random numbers, and is scored over the next ``horizon`` samples.

    ``baselines``: name -> ``factory(env)`` of a controller (``None``: the factory PI as it
    ran); the result holds each one's statistics, the policy against the PI as in
    :func:`compare_with_pi` (mean / STD change with paired bootstrap intervals) and, when
    there is an ``oracle`` baseline, the fraction of the PI -> oracle gap the policy closes.

    ``start=0`` (a learned model's episodes, which start mid-coil from logged states): no
    head end is rolled; the PI warm-starts from ``setpoints(env)`` (the logged setpoints of
    the states the env drew).

    ``versus``: baselines the policy is also compared with as with the PI (``result["versus"]
    [name]``: the *policy's* % change of mean and STD against that baseline, paired bootstrap
    intervals), e.g. the behaviour clone that stands for a mill's own controller; a
    baseline's own ``mean_abs_change_pct`` is that baseline against the PI.

    ``ood``: ``window -> dict`` (:func:`flatness.ood.ood_share`), per controller at ``"ood"``.
    """
    params = pi_params if pi_params is not None else PIParams()
    kinds: dict[str, Any] = {"pi": None, "policy": lambda env: policy, **(baselines or {})}
    windows, actions, target = {}, {}, None
    for name, factory in kinds.items():
        env = make_env(env_seed)
        target = env_target(env)
        warm = factory_pi(env, pi_seed, params, sample_period_s, bounds)
        ctrl = None if factory is None else factory(env)
        given = None if setpoints is None else (lambda env=env: setpoints(env))
        if start == 0:  # no head end: the PI itself takes over from the given setpoints
            warm, ctrl = None, warm if ctrl is None else ctrl
        rollout = closed_loop(env, Handover(warm, ctrl, start, given), start + horizon)
        windows[name] = steady_window(rollout, start)
        actions[name] = windows[name]["action"]
    err = {k: next_flatness(v) - target for k, v in windows.items()}
    stats = {k: flatness_stats(v, target) for k, v in windows.items()}
    for k, v in windows.items() if ood is not None else ():
        stats[k]["ood"] = ood(v)  # the share of its steps out of the data
    result = {
        "steps": [start, start + horizon],
        "horizon": horizon,
        "episodes": int(err["pi"].shape[0]),
        "policy": stats["policy"],
        "pi": stats["pi"],
        **_against(stats, err, "pi", n_boot, env_seed),
        "baselines": {k: dict(stats[k]) for k in kinds if k not in ("pi", "policy")},
    }
    for base in result["baselines"].values():
        base["mean_abs_change_pct"] = percent_change(base["mean_abs"], stats["pi"]["mean_abs"])
    if versus:
        result["versus"] = {k: _against(stats, err, k, n_boot, env_seed) for k in versus}
    if "oracle" in stats:
        result["gap_closed"] = gap_closed(
            stats["policy"]["mean_abs"], stats["pi"]["mean_abs"], stats["oracle"]["mean_abs"]
        )
    traces = {
        f"{k}_flatness": next_flatness(v).clone()
        for k, v in windows.items()
        if k in ("policy", "pi")
    }
    traces.update({f"{k}_action": actions[k].clone() for k in ("policy", "pi")})
    # where the window starts, the same for every controller (at the handover)
    traces["initial_observation"] = windows["policy"]["observation"][:, 0].clone()
    return result, traces


def _against(
    stats: dict[str, Any], err: dict[str, torch.Tensor], name: str, n_boot: int, seed: int
) -> dict[str, Any]:
    """The policy against controller ``name``: % change of mean and STD of |flatness -
    target| per state, with paired bootstrap 95 % intervals over episodes."""
    p, q = stats["policy"], stats[name]
    return {
        "mean_abs_change_pct": percent_change(p["mean_abs"], q["mean_abs"]),
        "std_abs_change_pct": percent_change(p["std_abs"], q["std_abs"]),
        "ci95": paired_bootstrap(err["policy"].abs(), err[name].abs(), n_boot, seed),
    }


def plant_baselines(
    pi_params: PIParams,
    mill: Any,
    seed: int,
    sample_period_s: float,
    bounds: dict[str, tuple[float, float]] | None,
) -> dict[str, Any]:
    """The yardsticks of the steady protocol on the true plant, as controller factories:
    the PI without operators and dither, the re-tuned PI, the oracle one-step MPC (the upper
    bound; it reads the plant's true state) and holding the setpoints (the lower bound)."""

    def pi(params):
        return lambda env: factory_pi(env, seed, params, sample_period_s, bounds)

    return {
        "pi_quiet": pi(quiet_pi_params(pi_params)),
        "pi_retuned": pi(retuned_pi_params(pi_params, mill)),
        "oracle": lambda env: OneStepMPC(env, target=env_target(env).tolist()),
        "hold": lambda env: HoldSetpoints(),
    }


class Evaluator:
    """The evaluations of one training run, with the same episodes and noise every time.

    * :meth:`curve_row`: the learning curve — ``params.episodes`` PNNEnv episodes from the
      evaluation split's states (``params.seed``: the same starts and noise at every call).
    * :meth:`final`: the comparison with the factory PI in PNNEnv (``final_episodes``) and,
      when ``mill`` is given (the data is the simulated mill), on the true plant (MillEnv).

    Args:
        model: the PNN evaluation model.
        td, meta: the stored dataset.
        params: ``eval.*``.
        pi_params: the factory PI's parameters (the controller that made the simulated
            data), or None for the tool's generic PI (a mill's own data).
        mill: the simulated mill's parameters, or None when there is no true plant.
        coil_length: the simulated coils' length (MillEnv episodes are at least this long).
    """

    def __init__(
        self,
        model,
        td: TensorDictBase,
        meta: dict[str, Any],
        params: EvalParams,
        pi_params: PIParams | None = None,
        mill=None,
        coil_length: int = 0,
    ) -> None:
        self.model, self.meta, self.params = model, meta, params
        self.pi_params, self.mill, self.coil_length = pi_params, mill, coil_length
        self.td = td
        self.pool = initial_states(td, meta, params.split, params.start)
        self.test = split_view(td, meta, params.split)
        mdp = meta["mdp"]
        self.history = int(mdp["history"]) if mdp["name"] == "history" else None
        self.increments = mdp["action_kind"] == "increment"
        # the offset-free model starts from logged windows (its disturbance observer's past)
        self.context = model.context if isinstance(model, OffsetFreeEnsemble) else None
        self.env_class = OffsetFreeEnv if self.context else PNNEnv
        self.steady_pool = None  # mid-coil states and the setpoints logged there
        try:
            self.steady_rows = steady_windows(
                td, meta, params.split, params.steady_start, params.steady_horizon
            )
            self.steady_pool = self.test["observation"][self.steady_rows].float()
            self.steady_start_pool = self.window_pool(self.steady_rows)
            self.steady_setpoints = absolute_setpoints(
                self.steady_pool, self.test["action"][self.steady_rows].float(), meta
            )
        except ConfigError:
            if params.protocol == "steady":
                raise
            # eval.protocol=paper: the steady protocol is left out where the data is short
        bounds = {e["name"]: (e["low"], e["high"]) for e in meta["schema"]["actions"]}
        # what every env takes: absolute setpoints (an increment policy integrates its own)
        self.low, self.high = schema.action_bounds(bounds)
        self.target = meta["mdp"].get("target")  # mdp.target; None: a dataset from before it
        self.pi_kwargs = {
            "pi_params": pi_params,
            "sample_period_s": meta["sample_period_s"],
            "bounds": bounds,
        }

    def window_pool(self, rows: torch.Tensor) -> torch.Tensor:
        """What the model env starts from at the evaluation split's ``rows``: the states, or
        for the offset-free model the logged windows ending there."""
        if self.context is None:
            return self.test["observation"][rows].float()
        return context_windows(self.test, rows, self.context)

    def pnn_env(self, batch_size: int, seed: int, steady: bool = False):
        """The learned model's env (PNNEnv, or OffsetFreeEnv for the offset-free model):
        episodes of ``horizon`` steps from the evaluation pool (coil starts), or, ``steady``,
        of ``steady_horizon`` steps from logged mid-coil states."""
        p = self.params
        return self.env_class(
            self.model,
            self.steady_start_pool if steady else self.pool,
            (self.low, self.high),
            batch_size=batch_size,
            horizon=p.steady_horizon if steady else p.horizon,
            mode=p.mode,
            seed=seed,
            target=self.target,
            history=self.history,
            increments=self.increments,
        )

    def logged_setpoints(self, env) -> torch.Tensor:
        """The setpoints logged at the states a steady PNNEnv drew at its last reset."""
        return self.steady_setpoints[env.drawn.cpu()]

    def curve_row(self, policy: Any, step: int) -> dict[str, Any]:
        """One point of the learning curve, as a ``metrics.csv`` row (``kind="eval"``)."""
        env = self.pnn_env(self.params.episodes, self.params.seed)
        rollout = closed_loop(env, policy, self.params.horizon)
        stats = flatness_stats(rollout, env_target(env))
        row = {
            "step": step,
            "kind": "eval",
            "eval_return": stats["return"],
            "eval_mean_abs": stats["mean_abs_all"],
            "eval_disagreement": float(rollout["next", "model_disagreement"].mean()),
        }
        row.update({f"eval_mean_abs_{i + 1}": v for i, v in enumerate(stats["mean_abs"])})
        return row

    def curve_pi_return(self) -> float:
        """The factory PI on the learning curve's episodes: the curve's baseline."""
        env = self.pnn_env(self.params.episodes, self.params.seed)
        return pi_return(env, self.params.horizon, pi_seed=self.params.seed, **self.pi_kwargs)

    def final(
        self, policy: Any, clone: Any = None, limited: Any = None
    ) -> tuple[dict[str, Any], dict[str, torch.Tensor], float | None]:
        """The final comparison: ``(results, traces, the PI's return on the curve's
        episodes)``. Results per env (``pnn``, ``plant``) and protocol (``steady``: the
        headline, :func:`steady_comparison`, with the yardsticks on the plant; ``paper``:
        :func:`compare_with_pi`); ``results["protocol"]`` names the headline.

        ``clone``: a behaviour clone of the logged controller (physical units), scored in
        steady rolling in the PNN beside the logged behaviour, and the policy against it
        (``final.pnn.steady.versus.clone``): a mill's own data's baseline, where the PI
        here is the tool's generic one (``results["pi"]`` says so). ``limited``: the policy
        with the rate limit its export runs with, scored in steady rolling on the plant
        beside it (``final.plant.steady.baselines.policy_rate_limited``)."""
        p = self.params
        final: dict[str, Any] = {"protocol": p.protocol}
        paper, tr = compare_with_pi(
            lambda s: self.pnn_env(p.final_episodes, s),
            policy,
            p.horizon,
            pi_seed=p.seed,
            env_seed=p.seed,
            **self.pi_kwargs,
        )
        traces = {f"pnn_{k}": v for k, v in tr.items()}
        curve_pi = self.curve_pi_return()
        logged = self.logged_disagreement()
        self.ood_ref = ood_reference(self.td, self.meta, logged.pop("values"))
        final["pnn"] = {
            "paper": paper,
            "disagreement_logged": logged,
            "ood_reference": self.ood_ref,
        }
        if self.steady_pool is None:
            final["note"] = (
                "no steady-rolling comparison: the test coils are shorter than "
                "eval.steady_start + eval.steady_horizon"
            )
        else:
            final["pnn"]["steady"], tr = self.pnn_steady(policy, clone)
            traces.update({f"pnn_steady_{k}": v for k, v in tr.items()})
        if self.mill is not None and p.plant:
            final["plant"], tr = self.plant_comparison(policy, limited)
            traces.update(tr)
        if p.fqe and self.history is not None and self.steady_pool is not None:
            final["fqe"] = self.fqe_opinion(policy)
        final["pi"] = FACTORY_PI if self.pi_params is not None else GENERIC_PI
        if self.pi_params is None and "steady" in final["pnn"]:
            final["reference"] = "clone" if clone is not None else "logged"
        add_flat_views(final)
        return final, traces, curve_pi

    def pnn_steady(
        self, policy: Any, clone: Any = None
    ) -> tuple[dict[str, Any], dict[str, torch.Tensor]]:
        """Steady rolling in the PNN: episodes from logged mid-coil states, the PI
        warm-started from the setpoints logged there; the logged behaviour over the same
        windows and, given, the behaviour clone beside it."""
        p = self.params
        if getattr(self, "ood_ref", None) is None:
            self.ood_ref = ood_reference(self.td, self.meta, self.logged_disagreement()["values"])
        extra = {} if clone is None else {"baselines": {"clone": lambda env: clone}}
        steady, tr = steady_comparison(
            lambda s: self.pnn_env(p.final_episodes, s, steady=True),
            policy,
            0,
            p.steady_horizon,
            pi_seed=p.seed,
            env_seed=p.seed,
            setpoints=self.logged_setpoints,
            versus=("clone",) if clone is not None else (),
            ood=lambda window: ood_share(window, self.ood_ref),
            **extra,
            **self.pi_kwargs,
        )
        warning = ood_verdict(steady["policy"]["ood"], self.ood_ref)
        if warning:  # what the same model says of the PI: is it the policy or the model?
            warning += f" (the PI's rollouts: {100 * steady['pi']['ood']['share']:.0f} %)"
        steady["ood_warning"] = warning
        steady["steps"] = [p.steady_start, p.steady_start + p.steady_horizon]
        steady["origin"] = "logged states"  # from logged states at sample >= steady_start
        logged = self.logged_behaviour(p.final_episodes, p.seed)
        logged["mean_abs_change_pct"] = percent_change(logged["mean_abs"], steady["pi"]["mean_abs"])
        steady["baselines"] = {"logged": logged, **steady.get("baselines", {})}
        return steady, tr

    def fqe_opinion(self, policy: Any) -> dict[str, Any]:
        """A second opinion from the log alone: FQE (:mod:`flatness.objectives.fqe`) of the
        policy and of the factory PI on the train transitions, valued at the steady
        protocol's logged starts, as ``-(1 - γ) V`` (comparable with a mean |flatness -
        target|, lower is better). Blind to the closed loop: it sees a controller only
        through its actions at logged states (README, "An evaluation model that ranks like
        the plant")."""
        p, kw = self.params, self.pi_kwargs
        zoo = {
            "policy": lambda env: policy,
            "pi": lambda env: factory_pi(
                env, p.seed, kw["pi_params"], kw["sample_period_s"], kw["bounds"]
            ),
        }
        params = FQEParams(seed=p.seed, steps=p.fqe_steps)
        rows = self.steady_rows[: p.final_episodes]
        values = fqe_scores(zoo, self.td, self.meta, rows, params, eval_split=p.split)
        return {
            "policy": values["policy"],
            "pi": values["pi"],
            "change_pct": 100.0 * (values["policy"] - values["pi"]) / abs(values["pi"]),
            "gamma": params.gamma,
            "starts": len(rows),
        }

    def logged_behaviour(self, episodes: int, seed: int) -> dict[str, Any]:
        """Mean and STD of the logged |flatness - target| over the same windows as the
        steady PNNEnv episodes of ``seed`` (the log's own controller, as it ran)."""
        env = self.pnn_env(episodes, seed, steady=True)
        env.reset()
        rows = self.steady_rows[env.drawn.cpu()][:, None] + torch.arange(self.params.steady_horizon)
        flat = self.test["next", "observation"][rows][..., : schema.N_FLATNESS].float()
        err = (flat - env_target(env)).abs().reshape(-1, schema.N_FLATNESS)
        return {
            "mean_abs": err.mean(0).tolist(),
            "std_abs": err.std(0).tolist(),
            "mean_abs_all": float(err.mean()),
        }

    def plant_comparison(
        self, policy: Any, limited: Any = None
    ) -> tuple[dict[str, Any], dict[str, torch.Tensor]]:
        """Both protocols on the true plant (MillEnv, the same coils and random numbers
        for every controller), the steady one with the yardsticks."""
        p = self.params

        def mill_env(seed: int, length: int) -> MillEnv:
            return MillEnv(
                p.final_episodes,
                self.mill,
                coil_length=max(length, self.coil_length),
                mdp=self.meta["mdp"]["name"],
                seed=seed,
                target=self.target,
                history=self.history or 1,
                actual=schema.ACTUAL_NAMES[0] in self.meta["mdp"]["observation"],
            )

        paper, tr = compare_with_pi(
            lambda s: mill_env(s, p.horizon),
            policy,
            p.horizon,
            pi_seed=p.seed,
            env_seed=p.seed,
            **self.pi_kwargs,
        )
        traces = {f"plant_{k}": v for k, v in tr.items()}
        params = self.pi_params if self.pi_params is not None else PIParams()
        baselines = plant_baselines(
            params, self.mill, p.seed, self.pi_kwargs["sample_period_s"], self.pi_kwargs["bounds"]
        )
        if limited is not None:  # the policy as its export runs it, from the handover on
            baselines["policy_rate_limited"] = lambda env: AsExported(limited)
        steady, tr = steady_comparison(
            lambda s: mill_env(s, p.steady_start + p.steady_horizon),
            policy,
            p.steady_start,
            p.steady_horizon,
            pi_seed=p.seed,
            env_seed=p.seed,
            baselines=baselines,
            **self.pi_kwargs,
        )
        traces.update({f"plant_steady_{k}": v for k, v in tr.items()})
        return {"steady": steady, "paper": paper}, traces

    def logged_disagreement(self) -> dict[str, float]:
        """The PNN's disagreement at (at most ~2000) logged pairs of the evaluation split."""
        rows = torch.arange(0, self.test.batch_size[0], max(1, self.test.batch_size[0] // 2000))
        test = self.test[rows]
        obs = test["observation"].float()
        return logged_disagreement(
            lambda obs: self.env_class(
                self.model,
                self.window_pool(rows),
                (self.low, self.high),
                batch_size=len(obs),
                draw="in_order",
                history=self.history,
                increments=self.increments,
            ),
            obs,
            absolute_setpoints(obs, test["action"].float(), self.meta),
        )

    def trace_info(self, traces: dict[str, Any]) -> dict[str, Any]:
        """What the report needs to label the traced episode (index 0) in the mill's terms:
        the logged coil it starts from, the sample period and the signals' tags, units and
        bounds."""
        meta = self.meta
        start = trace_start(self.test, meta, traces["pnn_initial_observation"][0])
        info = {
            "file": "eval_traces.npz",
            "episode": 0,
            "pnn": {"start": start},
            "sample_period_s": meta["sample_period_s"],
            "signals": trace_signals(meta),
        }
        if "plant_policy_flatness" in traces:
            info["plant"] = {
                "start": {"coil_id": None, "simulated": True, "env_seed": self.params.seed}
            }
        if "pnn_steady_initial_observation" in traces:  # the steady protocol's episode 0
            p = self.params
            info["steady"] = {
                "steps": [p.steady_start, p.steady_start + p.steady_horizon],
                "pnn": {
                    "start": trace_start(
                        self.test, meta, traces["pnn_steady_initial_observation"][0]
                    )
                },
            }
        return info


def add_flat_views(final: dict[str, Any]) -> None:
    """The documented flat paths of ``summary.json`` beside the nested results (the same
    numbers): ``final.<env>.<protocol>.policy_mean_abs`` / ``pi_mean_abs`` and
    ``final.plant.baselines.<name>.steady.mean_abs``."""
    for where in ("pnn", "plant"):
        for protocol in PROTOCOLS:
            res = (final.get(where) or {}).get(protocol)
            if res:
                res["policy_mean_abs"] = list(res["policy"]["mean_abs"])
                res["pi_mean_abs"] = list(res["pi"]["mean_abs"])
    steady = (final.get("plant") or {}).get("steady")
    if steady:
        final["plant"]["baselines"] = {
            name: {"steady": {"mean_abs": list(b["mean_abs"])}}
            for name, b in steady.get("baselines", {}).items()
        }


# What results["pi"] names in the final comparison: the controller that made the simulated
# data, or, for a mill's own data, the tool's generic PI, which is not the mill's controller.
FACTORY_PI = "factory PI (the controller that made the simulated data)"
GENERIC_PI = (
    "generic PI (flatness.plant.pi defaults), not the mill's controller: the mill's own "
    "baselines are the logged behaviour (and the behaviour clone, where final.reference says "
    "so)"
)


def generic_pi(final: dict[str, Any]) -> bool:
    """Whether a run's final comparison is against the tool's generic PI (a mill's own data,
    no known controller), also for runs from before the label read "generic PI"."""
    return "generic" in str(final.get("pi", ""))


def disagreement_reference(pnn: dict[str, Any]) -> float:
    """The disagreement the data itself shows: the larger 95th percentile of the PNN's
    disagreement at logged (observation, action) pairs and along the PI's rollouts (of the
    paper protocol, ``pnn["paper"]``, where the PNN results are split by protocol)."""
    pi = pnn.get("paper", pnn)["pi"]
    return max(pnn["disagreement_logged"]["p95"], pi.get("disagreement_p95", 0.0))
