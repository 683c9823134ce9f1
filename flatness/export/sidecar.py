"""The JSON sidecar beside an exported file (:func:`sidecar`: signals, units, ranges,
bounds, preset, the rate limit and its source, provenance) and the rate limit an export runs
with (:func:`resolve_rate`)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import yaml

from flatness.data.mdp import signal_of
from flatness.export.graph import ExportablePolicy, setpoint_bounds, stored_limits
from flatness.stand import Stand

SIDE_CAR_FORMAT = "flatness-exported-policy-2"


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


def _units(names, stand: Stand | None) -> list[str]:
    """The stand's unit of each entry (a history's ``<signal>[t-<lag>]``, a setpoint in
    force ``previous_<actuator>``, an actual position ``<actuator>_actual``); "" where the
    policy file names no stand."""
    signals = stand.signals if stand is not None else {}
    return [signals[signal_of(n)].unit if signal_of(n) in signals else "" for n in names]


def sidecar(
    policy_path: Path,
    info: dict[str, Any],
    fmt: str,
    module: ExportablePolicy,
    rate_source: str,
    output: Path,
) -> dict[str, Any]:
    """The JSON beside an exported file; ``info`` is the policy file's
    :func:`~flatness.training.policy.policy_info`."""
    obs, act = info["observation_names"], info["action_names"]
    stand = Stand.from_dict(info["stand"], "policy stand") if info.get("stand") else None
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
            "units": _units(names, stand),
            **extra,
        }

    # in what the mill feeds: a zone in tension stress has its range converted from I
    scale = module.input_scale.tolist()
    plausible = {
        n: sorted([lo / k, hi / k])
        for n, lo, hi, k in zip(
            obs, module.obs_low.tolist(), module.obs_high.tolist(), scale, strict=True
        )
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
