"""Writing an exported policy: :func:`export`, the TorchScript or ONNX file and its sidecar,
each written atomically."""

from __future__ import annotations

from pathlib import Path

import torch

from flatness.cache import replace_atomically, write_json_atomic
from flatness.export.graph import FORMATS, check_exportable, exportable, setpoint_bounds
from flatness.export.sidecar import _per_actuator, resolve_rate, sidecar
from flatness.training.policy import policy_info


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
        inputs = example[:1]
        if module.coverage_input:  # a measuring roll's MPC: which zones the strip covers
            inputs += (torch.ones(1, len(module.newest), dtype=torch.bool),)
        module.actor_net = torch.jit.trace(module.actor_net, inputs)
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
