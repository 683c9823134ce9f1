"""The exported graph: :class:`ExportablePolicy` (the observation normalisation, the
actor, the map to the mill's bounds, the plausibility checks, the safe action and the rate
limit in one stateless module) and :func:`exportable`, which builds it from a
``policy.pt``."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch
from torch import nn

from flatness.controllers.residual import ActionOf
from flatness.data.limits import observation_limits
from flatness.data.mdp import signal_of
from flatness.data.validate import ValidationParams
from flatness.stand import Stand
from flatness.training.policy import load_policy, policy_info

FORMATS = {"torchscript": ".torchscript.pt", "onnx": ".onnx"}  # never policy.pt itself


# a previous action this far (of each actuator's range) outside its bounds still counts as
# inside (float rounding of a setpoint read back from the mill); it is clamped to the bounds
BOUND_TOLERANCE = 1e-5


class ExportablePolicy(nn.Module):
    """The policy as one plain module: ``(observation, previous_action) -> (action, valid)``.

    ``actor_net`` maps (physical) observations to ``[-1, 1]`` (normalisation inside);
    ``low``/``high`` are the action bounds; ``obs_low``/``obs_high`` the plausible range of
    each observation signal; ``preset`` the safe action when no valid previous setpoint is
    known; ``max_rate`` the per-actuator limit of the change from ``previous_action`` per
    call (``None``: none). See the module docstring for the behaviour.
    """

    __constants__ = [
        "obs_names",
        "action_names",
        "n_obs",
        "n_act",
        "increments",
        "partial",
        "coverage_input",
    ]

    def __init__(
        self,
        actor_net: nn.Module,
        low,
        high,
        obs_low,
        obs_high,
        preset,
        max_rate=None,
        obs_names=(),
        action_names=(),
        increment=None,
        input_scale=None,
        strip=None,
    ):
        super().__init__()
        self.actor_net = actor_net
        # a measuring roll's stand (strip: StripInput's buffers): a zone given as NaN is off
        # the strip, filled with its target; the actor given which zones are covered
        self.partial = strip is not None
        self.coverage_input = bool(strip is not None and strip["coverage_input"])
        for name in STRIP_BUFFERS if strip is not None else ():
            self.register_buffer(name, torch.as_tensor(strip[name]))
        f32 = torch.float32
        # what each observation entry is multiplied by on entry: a zone that reports tension
        # stress to I (Zone.to_i), 1 for the rest; everything after in the policy's units
        scale = torch.ones(len(obs_low)) if input_scale is None else input_scale
        self.register_buffer("input_scale", torch.as_tensor(scale, dtype=f32))
        # a policy of increments: the actor's [-1, 1] maps to [-spread, spread], added to
        # previous_action (the setpoints in force)
        self.increments = increment is not None
        spread = (low, high) if increment is None else increment
        self.register_buffer("step_low", torch.as_tensor(spread[0], dtype=f32))
        self.register_buffer("step_high", torch.as_tensor(spread[1], dtype=f32))
        self.register_buffer("low", torch.as_tensor(low, dtype=f32))
        self.register_buffer("high", torch.as_tensor(high, dtype=f32))
        self.register_buffer("obs_low", torch.as_tensor(obs_low, dtype=f32))
        self.register_buffer("obs_high", torch.as_tensor(obs_high, dtype=f32))
        preset = torch.as_tensor(preset, dtype=f32)
        if not (
            torch.isfinite(preset).all()
            and (preset >= self.low).all()
            and (preset <= self.high).all()
        ):
            raise ValueError(f"the preset {preset.tolist()} is not finite inside the bounds")
        self.register_buffer("preset", preset)
        rate = torch.full_like(self.low, float("inf")) if max_rate is None else max_rate
        self.register_buffer("max_rate", torch.as_tensor(rate, dtype=f32))
        self.register_buffer("tolerance", BOUND_TOLERANCE * (self.high - self.low))
        self.n_obs, self.n_act = len(self.obs_low), len(self.low)
        self.obs_names = ", ".join(obs_names) or f"{self.n_obs} signals"
        self.action_names = ", ".join(action_names) or f"{self.n_act} setpoints"

    def check(self, observation: torch.Tensor, previous_action: torch.Tensor) -> None:
        """Refuse inputs of the wrong shape or kind, naming the expected signals."""
        if observation.dim() != 2 or observation.size(1) != self.n_obs:
            raise ValueError(
                "observation must have shape [batch, "
                + str(self.n_obs)
                + "] ("
                + self.obs_names
                + "), got "
                + str(observation.shape)
            )
        if previous_action.dim() != 2 or previous_action.size(1) != self.n_act:
            raise ValueError(
                "previous_action must have shape [batch, "
                + str(self.n_act)
                + "] ("
                + self.action_names
                + "), got "
                + str(previous_action.shape)
            )
        if observation.size(0) != previous_action.size(0):
            raise ValueError("observation and previous_action must have the same batch size")
        if (
            observation.dtype == torch.bool
            or observation.is_complex()
            or (previous_action.dtype == torch.bool or previous_action.is_complex())
        ):
            raise ValueError("observation and previous_action must be real numbers (float32)")

    def _off_strip(self, observation: torch.Tensor):
        """A measuring roll's observation ``[B, n_obs]`` with its zones given as NaN (off the
        strip) filled with their target, whether each row's coverage can be a strip's (covered
        from the centre line out, the same in every frame, some zone covered), and the newest
        frame's coverage ``[B, zones]``."""
        present = ~torch.isnan(observation)
        covered = present[:, self.newest]
        count = covered.sum(-1, keepdim=True)
        nested = (covered == (self.rank < count)).all(-1)
        agree = ((present == covered[:, self.entry_zone]) | ~self.zone_mask).all(-1)
        ok = nested & agree & (count.squeeze(-1) > 0)
        return torch.where(self.zone_mask & ~present, self.fill, observation), ok, covered

    def forward(
        self, observation: torch.Tensor, previous_action: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        if not torch.jit.is_tracing():  # the traced ONNX graph has fixed types and widths
            self.check(observation, previous_action)
        observation = observation.to(torch.float32) * self.input_scale
        previous_action = previous_action.to(torch.float32)
        covered: torch.Tensor | None = None
        strip_ok: torch.Tensor | None = None
        if self.partial:  # NaN at a zone: off the strip, if the strip's coverage can be that
            observation, strip_ok, covered = self._off_strip(observation)
        # the observation: finite and plausible, else the row is invalid
        plausible = (observation >= self.obs_low) & (observation <= self.obs_high)
        obs_ok = plausible.all(-1)  # False for NaN too (comparisons with NaN are false)
        if strip_ok is not None:
            obs_ok = obs_ok & strip_ok
        # invalid rows are computed on zeros so that nothing non-finite enters the net
        clean = torch.where(obs_ok.unsqueeze(-1), observation, torch.zeros_like(observation))
        if self.coverage_input:
            assert covered is not None
            scaled = self.actor_net(clean, covered).clamp(-1.0, 1.0)
        else:
            scaled = self.actor_net(clean).clamp(-1.0, 1.0)
        action = self.step_low + 0.5 * (scaled + 1.0) * (self.step_high - self.step_low)
        # the previous setpoints: finite and inside the bounds (within rounding), per actuator
        prev_in = (previous_action >= self.low - self.tolerance) & (
            previous_action <= self.high + self.tolerance
        )  # False for NaN
        prev_ok = prev_in.all(-1)
        held = torch.minimum(torch.maximum(previous_action, self.low), self.high)
        safe = torch.where(prev_in, held, self.preset.expand_as(held))
        if self.increments:  # the setpoints in force plus the increment
            action = safe + action
        act_ok = torch.isfinite(action).all(-1)
        valid = obs_ok & prev_ok & act_ok
        action = torch.where(valid.unsqueeze(-1), action, safe)
        action = torch.minimum(torch.maximum(action, safe - self.max_rate), safe + self.max_rate)
        action = torch.minimum(torch.maximum(action, self.low), self.high)
        return action, valid


# the buffers of a measuring roll's input (strip_input; on no other stand's export)
STRIP_BUFFERS = {
    "zone_mask": "[n_obs]: a zone's entry",
    "entry_zone": "[n_obs]: its zone (0 elsewhere)",
    "newest": "[zones]: the newest frame's entries",
    "fill": "[n_obs]: the zone's target where it is off the strip",
    "rank": "[zones]: its place in the reach order",
}


def strip_input(names: list[str], stand: Stand, target, coverage_input: bool) -> dict | None:
    """What the exported controller of a measuring roll's stand needs to read a zone given
    as NaN as off the strip (:data:`STRIP_BUFFERS`; ``coverage_input``: the actor reads
    which zones are covered, the learned MPC); None on any other stand."""
    if not stand.partial:
        return None
    zone_of = {z.name: i for i, z in enumerate(stand.zones)}
    entry = [zone_of.get(signal_of(n), -1) for n in names]
    newest = [max(j for j, e in enumerate(entry) if e == i) for i in range(stand.n_flatness)]
    reach = torch.tensor([z.reach_mm for z in stand.zones], dtype=torch.float64)
    order = torch.argsort(reach, stable=True)
    rank = torch.empty_like(order)
    rank[order] = torch.arange(len(order))
    fill = [float(target[e]) if e >= 0 else 0.0 for e in entry]
    return {
        "zone_mask": torch.tensor([e >= 0 for e in entry]),
        "entry_zone": torch.tensor([max(e, 0) for e in entry]),
        "newest": torch.tensor(newest),
        "fill": torch.tensor(fill, dtype=torch.float32),
        "rank": rank,
        "coverage_input": coverage_input,
    }


def input_scale(names: list[str], info: dict[str, Any]) -> list[float]:
    """Per observation entry, the factor from what the mill feeds to what the policy reads:
    a zone's conversion from tension stress to I (:attr:`flatness.stand.Zone.to_i`), 1 for
    the rest and where the policy file names no stand."""
    zones = {z.name: z for z in Stand.from_dict(info["stand"]).zones} if info.get("stand") else {}
    return [zones[signal_of(n)].to_i if signal_of(n) in zones else 1.0 for n in names]


def stored_limits(info: dict[str, Any]) -> dict[str, Any] | None:
    """The operating limits a policy file carries (``None`` for files written before them)."""
    return info.get("info", {}).get("limits")


def check_exportable(policy_path, info: dict[str, Any]) -> None:
    """Refuse what export cannot take: stochastic actors."""
    if info["kind"] not in ("deterministic", "mpc", "residual"):
        raise ValueError(
            f"{policy_path}: a {info['kind']} actor; export takes deterministic actors "
            "(sql, td3bc, bc), the learned MPC (mpc) and residuals on it (algo.residual)"
        )


def setpoint_bounds(info: dict[str, Any]) -> tuple[list[float], list[float]]:
    """The bounds of the setpoints a policy file's policy writes (for a policy of
    increments its ``low``/``high`` are the increments' spread)."""
    inc = info.get("increment")
    return (inc["low"], inc["high"]) if inc else (info["low"], info["high"])


def policy_stand(policy_path: str | Path, info: dict[str, Any]) -> Stand:
    """The stand a policy file was trained for (its ``stand``, the dataset's description)."""
    if not info.get("stand"):
        raise ValueError(
            f"{policy_path}: the policy file names no stand (written without its dataset's "
            "description); export it with the limits stored or retrain it"
        )
    return Stand.from_dict(info["stand"], key=f"{policy_path} stand")


def exportable(
    policy_path: str | Path,
    max_rate=None,
    preset=None,
    limits: dict[str, Any] | None = None,
) -> ExportablePolicy:
    """The :class:`ExportablePolicy` of a ``policy.pt`` (deterministic actors only).

    ``limits`` default to the file's stored ones (:func:`stored_limits`); ``preset`` to the
    stored preset; ``max_rate`` is taken as given (``None``: no rate limit).
    """
    policy = load_policy(policy_path)
    info = policy_info(policy_path)
    check_exportable(policy_path, info)
    limits = limits or stored_limits(info) or {}
    names = list(info["observation_names"])
    low, high = setpoint_bounds(info)
    if "observation" in limits:
        obs_low, obs_high = limits["observation"]["low"], limits["observation"]["high"]
    else:
        obs_low, obs_high = observation_limits(
            names, ValidationParams.flatness_limit, policy_stand(policy_path, info)
        )
    preset = limits.get("preset") if preset is None else preset
    if preset is None:
        raise ValueError(f"{policy_path}: no preset stored with the policy; give --preset")
    actor = policy[0].module
    stand = Stand.from_dict(info["stand"]) if info.get("stand") else None
    strip = None
    if stand is not None and stand.partial:
        if info["kind"] == "residual":
            raise ValueError(
                f"{policy_path}: a residual on a measuring roll's stand (zones a strip may "
                "leave uncovered) is not exported; export its base MPC or a trained actor"
            )
        coverage = bool(getattr(actor, "coverage", False))  # the learned MPC's cost
        target = (info.get("info") or {}).get("mdp", {}).get("target") or stand.target
        strip = strip_input(names, stand, target, coverage)
    if info["kind"] == "residual":  # the action alone, the base's computed inside
        actor = ActionOf(actor)
    return (
        ExportablePolicy(
            actor,
            low,
            high,
            obs_low,
            obs_high,
            preset,
            max_rate,
            names,
            info["action_names"],
            None if not info.get("increment") else (info["low"], info["high"]),
            input_scale(names, info),
            strip,
        )
        .eval()
        .requires_grad_(False)
    )
