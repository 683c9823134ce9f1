"""How well a log determines each actuator's effect: the identifiability report of a fitted
offset-free model (:mod:`flatness.models.offset_free`), what the verdict of
:mod:`flatness.evaluation.verdict` rests on."""

from __future__ import annotations

from typing import Any

import torch

from flatness.models.offset_free import OffsetFreeEnsemble, fit_rows, series
from flatness.stand import Stand


def identifiability(model: OffsetFreeEnsemble, train, meta: dict[str, Any]) -> dict[str, Any]:
    """How well the log determines each actuator's effect (what the verdict of
    :mod:`flatness.evaluation.verdict` rests on), per actuator:

    * ``independent_share``: the share of the variance of its input changes that the recent
      flatness and input changes (what a feedback controller acts on) do not explain, by
      least squares: dither, operator moves and schedules, the excitation that tells an
      actuator's effect apart from the disturbance it answered;
    * ``independent_sd``: that excitation's standard deviation per sample, in the actuator's
      unit, and ``independent_frac``: the same as a share of the actuator's range
      (``range``: its bounds' span); ``move_sd``: all its moves' standard deviation;
    * ``gain``: the elites' mean steady-state gain on the sensor where it is largest
      (``gain_sensor``), and ``gain_rel_sd``: the elites' spread of it (members fitted on
      bootstrap resamples of the train coils) relative to its size; None (and the sensor
      ``"any sensor"``) where the actuator never moves in the log: nothing determines it;
    * ``excitation_snr``: the flatness the independent excitation moves on that sensor
      (``|gain| · independent_sd``) against the disturbance's one-step standard deviation
      there (``disturbance_sd``, per sensor: the model's innovation, the elites' mean).

    ``coils``: the train coils the spread was resampled from; ``spread_measured``: whether
    there is a spread at all (more than one elite, each on its own bootstrap resample).
    """
    p = model.params
    s = series(train, meta, model.actual)
    rows = fit_rows(s, p)
    ks = torch.arange(1, p.lags)
    past_u = s.du[(rows - p.delay).unsqueeze(-1) - ks].reshape(len(rows), -1)
    past_y = s.dy[(rows - p.delay).unsqueeze(-1) - torch.arange(1, p.ar_order + 1)]
    x = torch.cat((past_u, past_y.reshape(len(rows), -1), torch.ones(len(rows), 1)), -1)
    stand = Stand.from_meta(meta)
    target = s.du[rows - p.delay, : stand.n_actions]  # the actuators' (not a disturbance's)
    coef = torch.linalg.lstsq(x, target).solution
    resid = target - x @ coef
    span = torch.tensor([a.span for a in stand.actuators]).double()
    move_sd = target.std(0)
    moving = move_sd > 1e-9 * span  # an actuator that never moves determines nothing
    share = torch.where(moving, resid.var(0) / target.var(0).clamp_min(1e-30), 0.0)
    indep = torch.where(moving, resid.std(0), 0.0)
    gains = model.steady_gains(model.elites).double()[..., : stand.n_actions]  # [K, F, A]
    mean = gains.mean(0)
    main = mean.abs().argmax(0)
    cols = torch.arange(stand.n_actions)
    g = mean[main, cols]
    spread = gains[:, main, cols].std(0) if len(gains) > 1 else torch.zeros(stand.n_actions)
    rel = spread / g.abs().clamp_min(1e-30)
    noise = model.noise_sd[model.elites].double().mean(0)  # [sensors]
    snr = g.abs() * indep / noise[main].clamp_min(1e-30)
    return {
        "actuators": list(stand.action_names),
        "independent_share": share.tolist(),
        "independent_sd": indep.tolist(),
        "independent_frac": (indep / span).tolist(),
        "move_sd": move_sd.tolist(),
        "range": span.tolist(),
        "gain_sensor": [
            stand.flatness_names[int(i)] if m else "any sensor"
            for i, m in zip(main, moving, strict=True)
        ],
        "gain": g.tolist(),
        "gain_rel_sd": [float(r) if m else None for r, m in zip(rel, moving, strict=True)],
        "disturbance_sd": noise.tolist(),
        "excitation_snr": snr.tolist(),
        "coils": int(torch.unique(s.coil[rows]).numel()),
        "spread_measured": bool(len(gains) > 1 and p.bootstrap),
    }
