"""The offset-free model's fit where a strip leaves zones uncovered (a measuring roll's).

A dataset of such a stand holds the target at a zone off the strip and says which zones
each row covers (``coverage``, :func:`flatness.data.mdp.transition_arrays`). The strip's
width is a coil's, so a coil covers a zone on every row or on none: sensor ``i``'s part of
the fit (:func:`flatness.models.offset_free.gls`, one sensor at a time) sums the Gram
matrices of the coils that cover it only, ``G_i = sum_c w_c m_ci G_c``, and so does its
validation likelihood. The disturbance is then fitted per sensor (the ``diagonal`` model:
a vector autoregression across the sensors would couple zones that different coils cover,
and its likelihood would be a different marginal on every coil), which the fit's log says.
"""

from __future__ import annotations

import torch

LOG_2PI = 1.8378770664093453


def coil_cover(covered: torch.Tensor, coil: torch.Tensor, rows: torch.Tensor) -> torch.Tensor:
    """Per coil (in ``torch.unique`` order of ``coil[rows]``, as
    :func:`flatness.models.offset_free.coil_grams`), which zones all its fit ``rows`` cover,
    ``[C, zones]`` bool: a coil's strip covers a zone everywhere or nowhere."""
    coils = coil[rows]
    return torch.stack([covered[rows[coils == c]].all(0) for c in torch.unique(coils)])


def sensor_grams(
    grams: torch.Tensor, counts: torch.Tensor, cover: torch.Tensor, weights: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Per sensor, the Gram matrix of the coils (weighed by ``weights`` ``[C]``, a bootstrap
    resample's) that cover it, ``[zones, n, n]``, and their rows ``[zones]``; the sensors of
    one coverage (a measuring roll's are few: the coils' widths) share one."""
    patterns, index = torch.unique(cover.T, dim=0, return_inverse=True)  # [P, C], [zones]
    w = weights.double().unsqueeze(0) * patterns.double()  # [P, C]
    g = torch.einsum("pc,cij->pij", w, grams)
    return g[index], (w @ counts.double())[index]


class SensorCoverage:
    """Which zones each train and validation coil covers, for a fit of one sensor at a
    time on its own coils: ``cover`` / ``val_cover`` ``[C, zones]`` beside the coils' Gram
    matrices ``grams`` ``[C, n, n]`` and row ``counts`` (and the validation coils')."""

    def __init__(self, train: tuple[torch.Tensor, ...], val: tuple[torch.Tensor, ...]) -> None:
        self.cover, self.grams, self.counts = train
        val_cover, val_grams, val_counts = val
        ones = torch.ones(len(val_cover), dtype=torch.float64)
        self.val_grams, self.val_counts = sensor_grams(val_grams, val_counts, val_cover, ones)

    def member(self, weights: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """A member's per-sensor Gram matrices and rows for its coils' ``weights`` ``[C]``;
        a sensor that none of the member's coils cover (a resample without the wide coils)
        on every train coil instead, so that no member's response of it is a blank."""
        gram, count = sensor_grams(self.grams, self.counts, self.cover, weights)
        empty = count == 0
        if empty.any():
            ones = torch.ones_like(weights, dtype=torch.float64)
            every, rows = sensor_grams(self.grams, self.counts, self.cover, ones)
            gram[empty], count[empty] = every[empty], rows[empty]
        return gram, count

    def nll(self, residual_vector, layout, b, phi, var: torch.Tensor) -> float:
        """The mean one-step Gaussian NLL per value of a member (input response ``b``) with
        a per-sensor disturbance model (``phi`` ``[P, zones, zones]`` diagonal, innovations'
        variance ``var`` ``[zones]``), each sensor on the validation rows of the coils that
        cover it (one that no validation coil covers left out);
        ``residual_vector(layout, b_i, phi_i, i, n)``: the coefficients of sensor ``i``'s
        one-step residual over ``Z`` (:func:`flatness.models.offset_free._residual_vector`)."""
        total, n = 0.0, self.val_grams.shape[-1]
        judged = [i for i in range(len(var)) if self.val_counts[i] > 0]  # a zone on val coils
        for i in judged:
            v = residual_vector(layout, b[:, i], phi[:, i, i], i, n)
            moment = (v @ self.val_grams[i] @ v) / self.val_counts[i]
            total += float(0.5 * (moment / var[i] + var[i].log() + LOG_2PI))
        return total / max(len(judged), 1)
