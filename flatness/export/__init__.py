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

The package, one module per part:

==============  ==========================================================================
``graph``       :class:`ExportablePolicy` and :func:`exportable`: the graph from a ``policy.pt``
``sidecar``     the JSON sidecar and the rate limit an export runs with
``writer``      :func:`export`: the file and its sidecar, written atomically
``controller``  :class:`ExportedController`: an exported file run with its inputs checked
==============  ==========================================================================

May import: the ground floor, ``data``, ``models`` and :mod:`flatness.training.policy` (the
policy file); never ``report`` or ``cli``.
"""

from flatness.export.controller import ExportedController
from flatness.export.graph import (
    BOUND_TOLERANCE,
    FORMATS,
    ExportablePolicy,
    check_exportable,
    exportable,
    setpoint_bounds,
    stored_limits,
)
from flatness.export.sidecar import SIDE_CAR_FORMAT, resolve_rate, sidecar
from flatness.export.writer import export

__all__ = [
    "BOUND_TOLERANCE",
    "FORMATS",
    "SIDE_CAR_FORMAT",
    "ExportablePolicy",
    "ExportedController",
    "check_exportable",
    "export",
    "exportable",
    "resolve_rate",
    "setpoint_bounds",
    "sidecar",
    "stored_limits",
]
