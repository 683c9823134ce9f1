"""``flatness-export``: a trained policy as one self-contained TorchScript or ONNX file.

    flatness-export outputs/<run> --format onnx            # -> outputs/<run>/policy.onnx
    flatness-export outputs/<run> --format torchscript     # -> policy.torchscript.pt
    flatness-export outputs/<run>/policy.pt --format torchscript --output sql.pt
    flatness-export outputs/<run> --format onnx --max-rate 5 1 2 0.005
    flatness-export outputs/<run> --max-rate none          # no rate limit, explicitly

The exported graph takes and returns physical units and holds everything inside: the
observation normalisation, the actor, the map to the mill's bounds, the plausibility checks
and the rate limit. It is stateless, so the setpoints applied last come in as an input,
which is what makes the safe behaviour expressible without Python::

    action, valid = policy(observation [B, n_obs], previous_action [B, 4])   # float32

``valid`` is true only where the observation is finite and plausible (each signal inside
its range: ±``data.validation.flatness_limit`` I for flatness), ``previous_action`` is
finite and inside the bounds, and the actor's output is finite. Elsewhere the action is the
*safe action*: ``previous_action`` held, per actuator, where that one is finite and inside
the bounds, else the *preset* (the median setpoint at the coil starts of the training log).
A valid action moves each actuator at most ``max_rate`` from ``previous_action``; every
action is finite and inside the bounds, whatever the inputs.

``max_rate`` defaults to the policy file's stored limit: a high percentile (99.9) of the
logged setpoint change per sample (:mod:`flatness.data.limits`); ``--max-rate R R R R``
sets it, ``--max-rate none`` turns it off. The TorchScript file checks its inputs' dtype and
shape itself; for ONNX, :class:`ExportedController` (which runs either file with
onnxruntime or torch) does, with a message naming the expected signals.

Beside the file, ``<output>.json`` records the signal names, units, dtypes, plausible
ranges, bounds, preset, rate limit and its source, the training data's content hash, the
policy's provenance and the run's config.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import torch
import yaml
from torch import nn

from flatness import schema
from flatness.cache import replace_atomically, write_json_atomic
from flatness.data.limits import observation_limits
from flatness.data.validate import ValidationParams
from flatness.models.residual import ActionOf
from flatness.policy import load_policy, policy_info

FORMATS = {"torchscript": ".torchscript.pt", "onnx": ".onnx"}  # never policy.pt itself
SIDE_CAR_FORMAT = "flatness-exported-policy-2"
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

    __constants__ = ["obs_names", "action_names", "n_obs", "n_act", "increments"]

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
        action_names=schema.ACTION_NAMES,
        increment=None,
    ):
        super().__init__()
        self.actor_net = actor_net
        f32 = torch.float32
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
        self.action_names = ", ".join(action_names)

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

    def forward(
        self, observation: torch.Tensor, previous_action: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        if not torch.jit.is_tracing():  # the traced ONNX graph has fixed types and widths
            self.check(observation, previous_action)
        observation = observation.to(torch.float32)
        previous_action = previous_action.to(torch.float32)
        # the observation: finite and plausible, else the row is invalid
        plausible = (observation >= self.obs_low) & (observation <= self.obs_high)
        obs_ok = plausible.all(-1)  # False for NaN too (comparisons with NaN are false)
        # invalid rows are computed on zeros so that nothing non-finite enters the net
        clean = torch.where(obs_ok.unsqueeze(-1), observation, torch.zeros_like(observation))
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
            names,
            ValidationParams.flatness_limit,
            dict(zip(info["action_names"], zip(low, high, strict=True), strict=True)),
        )
    preset = limits.get("preset") if preset is None else preset
    if preset is None:
        raise ValueError(f"{policy_path}: no preset stored with the policy; give --preset")
    actor = policy[0].module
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
        )
        .eval()
        .requires_grad_(False)
    )


def _observation_note(info: dict[str, Any]) -> str:
    mdp = info.get("info", {}).get("mdp", {})
    if mdp.get("name") != "history":
        return "the current measurements"
    return (
        f"the last {mdp['history']} samples' frames side by side, oldest first (<signal>[t-k]: "
        "k samples ago); a frame holds the flatness measured at that sample, the setpoints "
        "in force when it was measured (previous_*: the setpoints applied the sample before) "
        "and the actual positions where the training data had them; at a coil start, repeat "
        "the first frame"
    )


def _previous_note(info: dict[str, Any]) -> str:
    if info.get("increment"):
        return (
            "the setpoints applied last (in force): the policy's output is these plus its "
            "increment (at most increment_spread per actuator), clamped to the bounds"
        )
    return "the setpoints applied last"


def _units(names) -> list[str]:
    return [schema.SIGNALS[n].unit if n in schema.SIGNALS else "" for n in names]


def sidecar(
    policy_path: Path,
    info: dict[str, Any],
    fmt: str,
    module: ExportablePolicy,
    rate_source: str,
    output: Path,
) -> dict[str, Any]:
    """The JSON beside an exported file; ``info`` is the policy file's :func:`policy_info`."""
    obs, act = info["observation_names"], info["action_names"]
    run_dir = Path(info.get("info", {}).get("run_dir", policy_path.parent))
    config = None
    if (run_dir / "config.yaml").is_file():
        config = yaml.safe_load((run_dir / "config.yaml").read_text())
    rate = module.max_rate.tolist()
    limited = all(np.isfinite(rate))

    def signals(names, **extra):
        return {
            "shape": ["batch", len(names)],
            "dtype": "float32",
            "signals": list(names),
            "units": _units(names),
            **extra,
        }

    plausible = {
        n: [lo, hi]
        for n, lo, hi in zip(obs, module.obs_low.tolist(), module.obs_high.tolist(), strict=True)
    }
    return {
        "format": SIDE_CAR_FORMAT,
        "file": output.name,
        "export_format": fmt,
        "inputs": {
            "observation": signals(obs, plausible=plausible, note=_observation_note(info)),
            "previous_action": signals(act, note=_previous_note(info)),
        },
        "outputs": {
            "action": signals(act),
            "valid": {"shape": ["batch"], "dtype": "bool"},
        },
        "bounds": {n: [lo, hi] for n, lo, hi in zip(act, *setpoint_bounds(info), strict=True)},
        "increment_spread": (
            dict(zip(act, info["high"], strict=True)) if info.get("increment") else None
        ),
        "preset": dict(zip(act, module.preset.tolist(), strict=True)),
        "max_rate": dict(zip(act, map(float, rate), strict=True)) if limited else None,
        "max_rate_source": rate_source,
        "behaviour": (
            "valid=false where the observation is not finite or outside its plausible range, "
            "where previous_action is not finite or outside the bounds, or where the actor's "
            "output is not finite; there the action is previous_action held (per actuator, "
            "where it is finite and inside the bounds) or else the preset. Valid actions "
            "change at most max_rate from previous_action. Every action is finite and inside "
            "the bounds."
        ),
        "dataset_hash": info.get("info", {}).get("dataset_hash"),
        "policy": {k: v for k, v in info.items() if k not in ("low", "high")},
        "policy_file": str(policy_path),
        "config": config,
    }


def _per_actuator(values, name: str, info: dict[str, Any], positive: bool) -> list[float]:
    given = " ".join(map(str, values))
    try:
        values = [float(v) for v in values]
    except (TypeError, ValueError):
        values = []
    n = len(info["low"])
    ok = len(values) == n and all(np.isfinite(values))
    if ok and positive:
        ok = all(v > 0 for v in values)
    if not ok:
        what = "finite values > 0" if positive else "finite values"
        raise ValueError(
            f"{name} needs {n} {what} (one per actuator: {', '.join(info['action_names'])}), "
            f"got {given}"
        )
    return values


def resolve_rate(max_rate, info: dict[str, Any]) -> tuple[list[float] | None, str]:
    """The rate limit to export and where it comes from.

    ``max_rate``: ``None`` (the stored logged limit), ``"none"`` / ``["none"]`` (no limit), or
    one value per actuator.
    """
    if isinstance(max_rate, str):
        max_rate = [max_rate]
    if max_rate is not None and [str(v).lower() for v in max_rate] == ["none"]:
        return None, "none (--max-rate none)"
    if max_rate is not None:
        return _per_actuator(max_rate, "--max-rate", info, positive=True), "--max-rate"
    limits = stored_limits(info)
    if not limits or "max_rate" not in limits:
        raise ValueError(
            "the policy file has no stored rate limit (it was trained before the tool stored "
            "one): give --max-rate R R R R (physical units per sample, one per actuator) or "
            "--max-rate none"
        )
    return list(limits["max_rate"]), (
        f"p{limits['rate_percentile']:g} of the logged setpoint change per sample "
        f"({limits['source']}, {limits['rate_samples']} changes)"
    )


def export(
    policy_path: str | Path,
    fmt: str = "onnx",
    output: str | Path | None = None,
    max_rate=None,
    preset=None,
) -> Path:
    """Write the exported policy and its JSON sidecar; return the file's path.

    ``max_rate``: ``None`` for the limit stored with the policy, ``"none"`` for no limit, or
    one value per actuator; ``preset``: one value per actuator, default the stored one.
    """
    policy_path = Path(policy_path)
    if policy_path.is_dir():
        policy_path = policy_path / "policy.pt"
    if not policy_path.is_file():
        raise FileNotFoundError(f"{policy_path}: no policy file (give a run dir or policy.pt)")
    if fmt not in FORMATS:
        raise ValueError(f"--format must be one of {sorted(FORMATS)}, got {fmt!r}")
    info = policy_info(policy_path)
    check_exportable(policy_path, info)
    rate, rate_source = resolve_rate(max_rate, info)
    if preset is not None:
        preset = _per_actuator(preset, "--preset", info, positive=False)
        low, high = setpoint_bounds(info)
        if not all(lo <= p <= hi for p, lo, hi in zip(preset, low, high, strict=True)):
            raise ValueError(f"--preset {preset} is outside the bounds {low} .. {high}")
    output = Path(output) if output else policy_path.with_name(f"policy{FORMATS[fmt]}")
    if output.resolve() == policy_path.resolve():
        raise ValueError(f"--output {output} is the policy file itself; give another path")
    if not output.parent.is_dir():
        raise ValueError(
            f"--output {output}: the directory {output.parent} does not exist; create it or "
            "give a path in an existing one"
        )
    module = exportable(policy_path, rate, preset)
    example = (torch.zeros(1, module.n_obs), torch.tensor([setpoint_bounds(info)[0]]))
    if fmt == "torchscript":
        # the actor traced, the guard around it scripted: its input checks stay in the file
        module.actor_net = torch.jit.trace(module.actor_net, example[:1])
        scripted = torch.jit.script(module)
        replace_atomically(output, lambda tmp: scripted.save(str(tmp)))
    else:

        def write(tmp: Path) -> None:
            torch.onnx.export(
                module,
                example,
                str(tmp),
                dynamo=False,  # the TorchScript-based exporter
                input_names=["observation", "previous_action"],
                output_names=["action", "valid"],
                dynamic_axes={
                    name: {0: "batch"}
                    for name in ("observation", "previous_action", "action", "valid")
                },
            )

        replace_atomically(output, write)
    write_json_atomic(
        output.with_name(output.name + ".json"),
        sidecar(policy_path, info, fmt, module, rate_source, output),
    )
    return output


class ExportedController:
    """An exported file run as the mill would: inputs checked, then the graph.

    ``ExportedController("policy.onnx")`` (onnxruntime) or ``("policy.pt")`` (TorchScript);
    the sidecar ``<file>.json`` must lie beside it. Calling it with ``observation``
    (``[B, n_obs]`` or one row ``[n_obs]``) and ``previous_action`` (``[B, 4]`` or ``[4]``),
    any real dtype (cast to float32), returns ``(action, valid)`` as NumPy arrays of the same
    leading shape. A wrong shape or a non-numeric input raises ``ValueError`` naming the
    expected signals.
    """

    def __init__(self, path: str | Path):
        self.path = Path(path)
        side = self.path.with_name(self.path.name + ".json")
        if not side.is_file():
            raise FileNotFoundError(f"{side}: the sidecar of {self.path} is missing")
        self.sidecar = json.loads(side.read_text())
        self.obs_names = self.sidecar["inputs"]["observation"]["signals"]
        self.action_names = self.sidecar["inputs"]["previous_action"]["signals"]
        if self.sidecar["export_format"] == "onnx":
            import onnxruntime

            session = onnxruntime.InferenceSession(
                str(self.path), providers=["CPUExecutionProvider"]
            )
            self._run = lambda o, p: tuple(
                session.run(None, {"observation": o, "previous_action": p})
            )
        else:
            module = torch.jit.load(str(self.path))

            def run(o, p):
                a, v = module(torch.from_numpy(o), torch.from_numpy(p))
                return a.numpy(), v.numpy()

            self._run = run

    def _check(self, x, name: str, names: list[str]) -> np.ndarray:
        arr = np.asarray(x)
        if arr.dtype == bool or not (
            np.issubdtype(arr.dtype, np.floating) or np.issubdtype(arr.dtype, np.integer)
        ):
            raise ValueError(
                f"{name} must hold real numbers ({', '.join(names)}), got dtype {arr.dtype}"
            )
        if arr.ndim == 1:
            arr = arr[None]
        if arr.ndim != 2 or arr.shape[1] != len(names):
            raise ValueError(
                f"{name} must have shape [batch, {len(names)}] or [{len(names)}] "
                f"({', '.join(names)}), got {list(np.shape(x))}"
            )
        with np.errstate(over="ignore"):  # beyond float32: inf, which is refused as invalid
            return np.ascontiguousarray(arr, dtype=np.float32)

    def __call__(self, observation, previous_action) -> tuple[np.ndarray, np.ndarray]:
        one_row = np.ndim(observation) == 1
        obs = self._check(observation, "observation", self.obs_names)
        prev = self._check(previous_action, "previous_action", self.action_names)
        if len(obs) != len(prev):
            raise ValueError(f"observation has {len(obs)} rows, previous_action {len(prev)}")
        action, valid = self._run(obs, prev)
        return (action[0], valid[0]) if one_row else (action, valid)
