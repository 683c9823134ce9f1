"""How good is the learned model? Open-loop predictions on held-out coils against baselines.

For each horizon k (default 1, 10, 50) and each observation dimension, on the test coils:

* **PNN**: from a logged observation ``s_t``, the logged actions ``a_t … a_{t+k-1}`` are
  applied open loop and the prediction of ``s_{t+k}`` is compared with the logged one. For
  k = 1 the prediction is the elites' Gaussian mixture (its exact mean and variance); for
  k > 1, ``particles`` trajectories are propagated with TS1 sampling (a random elite per
  particle and step, its Gaussian sampled) and their mean and variance are used.
* **persistence**: ``s_{t+k} = s_t``.
* **linear**: least squares ``s' − s = W [s, a, 1]`` on the train transitions, iterated k
  steps with the logged actions.

The baselines are deterministic; their NLL uses a homoscedastic Gaussian whose variance per
dimension is their own mean squared k-step error on the train coils (the best constant
variance they could claim). Reported per dimension: RMSE and mean Gaussian NLL (physical
units), and for the PNN the share of logged values within ±1σ and ±2σ (calibration:
0.683 and 0.954 for a perfect Gaussian).

A k-step window never crosses a coil end or a gap: the k transitions must be of one coil
at consecutive steps.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Any

import torch
from tensordict import TensorDictBase

from flatness.data.mdp import PREVIOUS_PREFIX
from flatness.models.pnn import LOG_2PI, PNNEnsemble
from flatness.schema import ACTUAL_SUFFIX

Windows = tuple[torch.Tensor, torch.Tensor, torch.Tensor]  # s_t [n, D], a [n, k, A], s_t+k [n, D]


def window_starts(part: TensorDictBase, k: int, max_windows: int = 2000) -> torch.Tensor:
    """The first rows of all k-step windows of consecutive transitions of one coil, evenly
    thinned out to at most ``max_windows``."""
    coil, step = part["coil_id"].reshape(-1), part["step"].reshape(-1)
    n = len(coil)
    if n < k:
        return torch.zeros(0, dtype=torch.long)
    link = (coil[1:] == coil[:-1]) & (step[1:] == step[:-1] + 1)  # i -> i+1 continues
    breaks = torch.cat((torch.zeros(1, dtype=torch.long), torch.cumsum(~link, 0)))
    starts = torch.arange(n - k + 1)
    valid = breaks[starts + k - 1] == breaks[starts]  # no break between i and i + k - 1
    starts = starts[valid]
    if len(starts) > max_windows:
        starts = starts[torch.linspace(0, len(starts) - 1, max_windows).long()]
    return starts


def windows(part: TensorDictBase, k: int, max_windows: int = 2000) -> Windows:
    """All k-step windows of consecutive transitions of one coil, evenly thinned out."""
    starts = window_starts(part, k, max_windows)
    offsets = starts.unsqueeze(1) + torch.arange(k)
    obs = part["observation"].float()
    return (
        obs[starts],
        part["action"].float()[offsets],
        part["next", "observation"].float()[starts + k - 1],
    )


def fit_linear(obs: torch.Tensor, action: torch.Tensor, nxt: torch.Tensor) -> torch.Tensor:
    """Least-squares ``W`` of ``s' − s = [s, a, 1] W`` (float64)."""
    x = torch.cat((obs, action, torch.ones(len(obs), 1)), 1).double()
    return torch.linalg.lstsq(x, (nxt - obs).double()).solution


def linear_rollout(w: torch.Tensor, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
    s = obs.double()
    for j in range(actions.shape[1]):
        x = torch.cat((s, actions[:, j].double(), torch.ones(len(s), 1, dtype=s.dtype)), 1)
        s = s + x @ w
    return s.float()


@torch.no_grad()
def pnn_rollout(
    model: PNNEnsemble, obs: torch.Tensor, actions: torch.Tensor, particles: int, seed: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """Mean and variance of the k-step open-loop prediction, ``[n, D]`` each."""
    k = actions.shape[1]
    if k == 1:  # the elites' Gaussian mixture, exactly
        mean, var = model.predict(obs, actions[:, 0])
        mix = mean.mean(0)
        return mix, (var + mean**2).mean(0) - mix**2
    g = torch.Generator().manual_seed(seed)
    n, d = obs.shape
    elites = model.elites
    s = obs.repeat_interleave(particles, 0)
    rows = torch.arange(len(s))
    for j in range(k):
        a = actions[:, j].repeat_interleave(particles, 0)
        mean, var = model.predict(s, a)
        pick = torch.randint(len(elites), (len(s),), generator=g)
        m, v = mean[pick, rows], var[pick, rows]
        s, _ = model.clip(m + v.sqrt() * torch.randn(m.shape, generator=g))
    s = s.reshape(n, particles, d)
    return s.mean(1), s.var(1, correction=1).clamp_min(1e-12)


def _nll(mean: torch.Tensor, var: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    return (0.5 * ((target - mean) ** 2 / var + var.log() + LOG_2PI)).mean(0)


def _rmse(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    return ((pred - target) ** 2).mean(0).sqrt()


def model_quality(
    model: PNNEnsemble,
    train: TensorDictBase,
    test: TensorDictBase,
    names: Sequence[str],
    horizons: Sequence[int] = (1, 10, 50),
    particles: int = 32,
    max_windows: int = 2000,
    seed: int = 0,
    rollout: Callable[..., tuple[torch.Tensor, torch.Tensor]] | None = None,
    key: str = "pnn",
) -> dict[str, Any]:
    """The quality report (JSON-ready) of ``model`` on ``test`` with baselines from ``train``.

    ``train`` / ``test`` are dataset slices (``observation``, ``action``, ``next``,
    ``coil_id``, ``step``); ``names`` label the observation dimensions. ``rollout``:
    ``(starts, k, particles, seed) -> (mean, var)`` of another model's k-step prediction
    from the test rows ``starts`` (default :func:`pnn_rollout` of ``model``), reported under
    ``key``.
    """
    w = fit_linear(
        *(t.float() for t in (train["observation"], train["action"], train["next", "observation"]))
    )
    out: dict[str, Any] = {"names": list(names), "model": key, "horizons": {}}
    for k in horizons:
        obs_tr, act_tr, y_tr = windows(train, k, max_windows)
        obs, act, y = windows(test, k, max_windows)
        if not len(obs) or not len(obs_tr):
            out["horizons"][str(k)] = {"windows": 0}
            continue
        entry: dict[str, Any] = {"windows": len(obs)}
        baselines = {
            "persistence": (obs, obs_tr),
            "linear": (linear_rollout(w, obs, act), linear_rollout(w, obs_tr, act_tr)),
        }
        for name, (pred, pred_tr) in baselines.items():
            var = ((pred_tr - y_tr) ** 2).mean(0).clamp_min(1e-12).expand_as(pred)
            entry[name] = {"rmse": _rmse(pred, y).tolist(), "nll": _nll(pred, var, y).tolist()}
        if rollout is None:
            mean, var = pnn_rollout(model, obs, act, particles, seed + k)
        else:
            mean, var = rollout(window_starts(test, k, max_windows), k, particles, seed + k)
        z = (y - mean).abs() / var.sqrt()
        entry[key] = {
            "rmse": _rmse(mean, y).tolist(),
            "nll": _nll(mean, var, y).tolist(),
            "coverage_1sigma": (z <= 1).float().mean(0).tolist(),
            "coverage_2sigma": (z <= 2).float().mean(0).tolist(),
        }
        out["horizons"][str(k)] = entry
    return out


def quality_lines(report: dict[str, Any]) -> list[str]:
    """The report as a printable table, one block per horizon, each ending with whether the
    PNN beats both baselines there (:func:`beats_baselines`)."""
    names, key = report["names"], report.get("model", "pnn")
    lines = []
    for k, entry in report["horizons"].items():
        if not entry.get("windows"):
            lines.append(f"  {k}-step: no window of {k} consecutive test transitions")
            continue
        header = f"  {k}-step open loop ({entry['windows']} windows)     "
        lines.append(header + "".join(f"{n[:12]:>13s}" for n in names))
        for model in (key, "linear", "persistence"):
            for metric in ("rmse", "nll"):
                values = "".join(f"{v:13.3f}" for v in entry[model][metric])
                lines.append(f"    {model:12s} {metric:5s}                  {values}")
        for c in ("coverage_1sigma", "coverage_2sigma"):
            values = "".join(f"{v:13.3f}" for v in entry[key][c])
            label = "within ±1σ" if c.endswith("1sigma") else "within ±2σ"
            lines.append(f"    {key:12s} {label}             {values}")
        verdict = "yes" if beats_baselines(report, int(k)) else "no"
        lines.append(
            f"    {key} beats both baselines (lower RMSE in every flatness value, finite NLL): "
            f"{verdict}"
        )
    return lines


def beats_baselines(report: dict[str, Any], k: int = 1) -> bool:
    """True if the model's k-step RMSE is below both baselines' in every flatness
    dimension (every dimension where the names are not flatness signals), with finite NLL
    there. The setpoints of a history frame are the action itself, exact for every model."""
    e = report["horizons"][str(k)]
    own = e[report.get("model", "pnn")]
    names = report.get("names", [])
    flatness = [
        i
        for i, n in enumerate(names)
        if not n.startswith(PREVIOUS_PREFIX) and not n.endswith(ACTUAL_SUFFIX)
    ]
    dims = flatness or range(len(own["rmse"]))
    return all(
        own["rmse"][i] < min(e["linear"]["rmse"][i], e["persistence"]["rmse"][i]) for i in dims
    ) and all(math.isfinite(own["nll"][i]) for i in dims)
