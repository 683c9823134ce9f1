"""What the :class:`~flatness.data.validate.cleaner.Cleaner` emits: whole coils as a
:class:`CleanBatch`."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class CleanBatch:
    """Whole coils after validation: the kept rows, in file order, with coil pieces."""

    coil: np.ndarray  # original coil ids
    piece: np.ndarray  # global index of the coil piece (episode) of each row
    step: np.ndarray  # sample index within the coil
    time: np.ndarray  # [s]
    values: dict[str, np.ndarray]  # schema name -> float64 values, schema units

    def __len__(self) -> int:
        return len(self.piece)
