"""The twin's shapemeter: where its zones read the profile, and which the strip covers.

A stand's zones at normalised positions (the paper's reference points, a shapemeter that
follows the strip's edges) read the profile at those places on every coil: one sensor
matrix ``S[k, j] = P_j(x_k)`` (:func:`flatness.plant.twin.legendre_basis`). A measuring
roll's zones (``position_mm``, ``span_mm``) sit at fixed places on the roll: on a coil of
width ``w`` zone ``k`` reads the profile at ``x_k = position_mm / (w / 2)``, and a zone
whose span reaches beyond the strip's edge (:meth:`flatness.stand.Stand.coverage`) reads
nothing: the twin reports no value (NaN) there, as a mill's shapemeter does, so a log of
narrow and wide coils holds NaN in the outer zones of the narrow ones.
"""

from __future__ import annotations

import torch

from flatness.plant.twin import legendre_basis, strip_sensors
from flatness.stand import Stand


class Shapemeter:
    """The sensor matrix and the covered zones of ``batch`` coils of ``stand`` (``order``
    shape components): fixed where the zones are normalised, per coil on a measuring roll
    (set by :meth:`reset` from each coil's width)."""

    def __init__(self, stand: Stand, order: int, batch: int, dtype: torch.dtype) -> None:
        self.partial = stand.partial
        self.stand, self.order = stand, order
        self.covered = torch.ones(batch, stand.n_flatness, dtype=torch.bool)
        if self.partial:  # per coil, from its width
            self.matrix = torch.zeros(batch, stand.n_flatness, order, dtype=dtype)
        else:  # [zones, K]
            self.matrix = legendre_basis(torch.tensor(stand.positions, dtype=dtype), order)

    def reset(self, idx: torch.Tensor, width_mm: torch.Tensor) -> None:
        """New coils in the rows ``idx``, of widths ``width_mm`` ``[len(idx)]``."""
        if self.partial:
            self.matrix[idx], self.covered[idx] = strip_sensors(self.stand, width_mm, self.order)

    def read(self, profile: torch.Tensor, rows: torch.Tensor | None = None) -> torch.Tensor:
        """The zones' reading ``[B, zones]`` of a profile ``[B, components]`` (of the coils
        ``rows``, all if None), noise-free; 0 at a zone the strip does not cover."""
        if self.partial:
            s = self.matrix if rows is None else self.matrix[rows]
            return torch.einsum("bk,bzk->bz", profile, s)
        return profile @ self.matrix.T

    def report(self, measured: torch.Tensor, rows: torch.Tensor | None = None) -> torch.Tensor:
        """What the shapemeter reports of ``measured``: NaN where the strip leaves a zone."""
        if not self.partial:
            return measured
        covered = self.covered if rows is None else self.covered[rows]
        return torch.where(covered, measured, torch.nan)
