"""An exported file run as the mill would run it: :class:`ExportedController` (onnxruntime
or TorchScript), its inputs checked against the sidecar first."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch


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
