"""``flatness-export``: a trained policy as one self-contained TorchScript or ONNX file.

    flatness-export outputs/<run> --format onnx            # -> outputs/<run>/policy.onnx
    flatness-export outputs/<run>/policy.pt --format torchscript --output sql.pt
    flatness-export outputs/<run> --format onnx --max-rate 5 1 2 0.005

The exported graph takes and returns physical units and holds everything inside: the
observation normalisation, the actor, the map to the mill's bounds. It is stateless, so the
previous setpoints come in as an input, which is what makes the safe behaviour expressible
without Python::

    action, valid = policy(observation [B, n_obs], previous_action [B, 4])

* a row whose observation is not finite (a failed sensor), or whose action would not be,
  keeps ``previous_action`` and is flagged ``valid = false``;
* with ``--max-rate``, each actuator moves at most that far from ``previous_action``;
* every action is clamped to the bounds (``previous_action`` too: pass the setpoints
  actually applied, finite).

Beside the file, ``<output>.json`` records the signal names, units, bounds, rate limit,
the training data's content hash, the policy's provenance and the run's config.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

import torch
from omegaconf import OmegaConf
from torch import nn

from flatness import schema
from flatness.data.store import replace_atomically, write_json_atomic
from flatness.policy import load_policy, policy_info

FORMATS = {"torchscript": ".pt", "onnx": ".onnx"}
SIDE_CAR_FORMAT = "flatness-exported-policy-1"


class ExportablePolicy(nn.Module):
    """The policy as one plain module: ``(observation, previous_action) -> (action, valid)``.

    ``actor_net`` maps (physical) observations to ``[-1, 1]`` (normalisation inside);
    ``low``/``high`` are the action bounds; ``max_rate`` the per-actuator limit of the change
    from ``previous_action`` per call (``None``: none).
    """

    def __init__(self, actor_net: nn.Module, low, high, max_rate=None):
        super().__init__()
        self.actor_net = actor_net
        self.register_buffer("low", torch.as_tensor(low, dtype=torch.float32))
        self.register_buffer("high", torch.as_tensor(high, dtype=torch.float32))
        rate = torch.full_like(self.low, float("inf")) if max_rate is None else max_rate
        self.register_buffer("max_rate", torch.as_tensor(rate, dtype=torch.float32))

    def forward(
        self, observation: torch.Tensor, previous_action: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        finite = torch.isfinite(observation)
        valid = finite.all(-1)
        # invalid rows are computed on zeros so that nothing non-finite enters the net
        clean = torch.where(finite, observation, torch.zeros_like(observation))
        scaled = self.actor_net(clean).clamp(-1.0, 1.0)
        action = self.low + 0.5 * (scaled + 1.0) * (self.high - self.low)
        valid = valid & torch.isfinite(action).all(-1)
        previous = torch.minimum(torch.maximum(previous_action, self.low), self.high)
        action = torch.where(valid.unsqueeze(-1), action, previous)
        action = torch.minimum(torch.maximum(action, previous - self.max_rate),
                               previous + self.max_rate)  # fmt: skip
        action = torch.minimum(torch.maximum(action, self.low), self.high)
        return action, valid


def exportable(policy_path: str | Path, max_rate=None) -> ExportablePolicy:
    """The :class:`ExportablePolicy` of a ``policy.pt`` (deterministic actors only)."""
    policy = load_policy(policy_path)
    info = policy_info(policy_path)
    if info["kind"] != "deterministic":
        raise ValueError(
            f"{policy_path}: a {info['kind']} actor; export takes deterministic actors "
            "(sql, td3bc, bc)"
        )
    actor = policy[0]
    module = actor.module
    return (
        ExportablePolicy(module, info["low"], info["high"], max_rate).eval().requires_grad_(False)
    )


def _units(names) -> list[str]:
    return [schema.SIGNALS[n].unit if n in schema.SIGNALS else "" for n in names]


def sidecar(policy_path: Path, info: dict[str, Any], fmt: str, max_rate, output: Path
            ) -> dict[str, Any]:  # fmt: skip
    """The JSON beside an exported file; ``info`` is the policy file's :func:`policy_info`."""
    obs, act = info["observation_names"], info["action_names"]
    run_dir = Path(info.get("info", {}).get("run_dir", policy_path.parent))
    config = None
    if (run_dir / "config.yaml").is_file():
        config = OmegaConf.to_container(OmegaConf.load(run_dir / "config.yaml"))
    return {
        "format": SIDE_CAR_FORMAT,
        "file": output.name,
        "export_format": fmt,
        "inputs": {
            "observation": {"shape": ["batch", len(obs)], "signals": obs, "units": _units(obs)},
            "previous_action": {
                "shape": ["batch", len(act)],
                "signals": act,
                "units": _units(act),
            },  # fmt: skip
        },
        "outputs": {
            "action": {"shape": ["batch", len(act)], "signals": act, "units": _units(act)},
            "valid": {"shape": ["batch"], "dtype": "bool"},
        },
        "bounds": {n: [lo, hi] for n, lo, hi in zip(act, info["low"], info["high"], strict=True)},
        "max_rate": None if max_rate is None else dict(zip(act, map(float, max_rate), strict=True)),
        "behaviour": (
            "rows with a non-finite observation (or action) keep previous_action and get "
            "valid=false; actions change at most max_rate from previous_action; every action "
            "is clamped to bounds"
        ),
        "dataset_hash": info.get("info", {}).get("dataset_hash"),
        "policy": {k: v for k, v in info.items() if k not in ("low", "high")},
        "policy_file": str(policy_path),
        "config": config,
    }


def export(policy_path: str | Path, fmt: str = "onnx", output: str | Path | None = None,
           max_rate=None) -> Path:  # fmt: skip
    """Write the exported policy and its JSON sidecar; return the file's path."""
    policy_path = Path(policy_path)
    if policy_path.is_dir():
        policy_path = policy_path / "policy.pt"
    if not policy_path.is_file():
        raise FileNotFoundError(f"{policy_path}: no policy file (give a run dir or policy.pt)")
    if fmt not in FORMATS:
        raise ValueError(f"--format must be one of {sorted(FORMATS)}, got {fmt!r}")
    info = policy_info(policy_path)
    if max_rate is not None:
        max_rate = [float(r) for r in max_rate]
        if len(max_rate) != len(info["low"]) or not all(0 < r < float("inf") for r in max_rate):
            raise ValueError(
                f"--max-rate needs {len(info['low'])} finite values > 0 (one per actuator: "
                f"{', '.join(info['action_names'])}), got {max_rate}"
            )
    output = Path(output) if output else policy_path.with_name(f"policy{FORMATS[fmt]}")
    module = exportable(policy_path, max_rate)
    example = (torch.zeros(1, len(info["observation_names"])),
               torch.tensor([info["low"]]))  # fmt: skip
    if fmt == "torchscript":
        scripted = torch.jit.trace(module, example)
        replace_atomically(output, lambda tmp: scripted.save(str(tmp)))
    else:

        def write(tmp: Path) -> None:
            torch.onnx.export(
                module, example, str(tmp), dynamo=False,  # the TorchScript-based exporter
                input_names=["observation", "previous_action"],
                output_names=["action", "valid"],
                dynamic_axes={name: {0: "batch"} for name in
                              ("observation", "previous_action", "action", "valid")},
            )  # fmt: skip

        replace_atomically(output, write)
    write_json_atomic(output.with_name(output.name + ".json"),
                      sidecar(policy_path, info, fmt, max_rate, output))  # fmt: skip
    return output


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(prog="flatness-export", description=__doc__.splitlines()[0])
    ap.add_argument("policy", help="a run directory (outputs/...) or its policy.pt")
    ap.add_argument("--format", choices=sorted(FORMATS), default="onnx")
    ap.add_argument("--output", help="the file to write (default: beside policy.pt)")
    ap.add_argument("--max-rate", type=float, nargs="+", metavar="R",
                    help="per-actuator limit of the change per step, physical units")  # fmt: skip
    args = ap.parse_args(argv)
    try:
        out = export(args.policy, args.format, args.output, args.max_rate)
    except (FileNotFoundError, ValueError) as err:
        print(f"flatness-export: {err}", file=sys.stderr)
        sys.exit(2)
    print(f"flatness-export: wrote {out} and {out.name}.json")


if __name__ == "__main__":
    main()
