"""Runs of equal values in label and flag sequences: activity codes, contact flags, turn masks."""

from __future__ import annotations

from typing import Callable

import numpy as np


def runs(values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """[start, stop) of each run of equal values of a 1-D sequence, in order (none for an empty one)."""
    values = np.asarray(values)
    if len(values) == 0:
        return np.zeros(0, int), np.zeros(0, int)
    change = np.flatnonzero(values[1:] != values[:-1]) + 1
    return np.r_[0, change], np.r_[change, len(values)]


def true_runs(mask: np.ndarray) -> np.ndarray:
    """(R, 2) [start, stop) of the runs of True in a bool vector."""
    starts, stops = runs(mask)
    on = np.asarray(mask, bool)[starts]
    return np.stack([starts[on], stops[on]], axis=1)


def merge_short_runs(flags: np.ndarray, length: Callable[[np.ndarray, np.ndarray], np.ndarray],
                     minimum: float) -> np.ndarray:
    """Flags (bool) with each inner run whose length(starts, stops) is under `minimum` flipped into its
    neighbours, the shortest first (a flip joins three runs into one), until none is left. The two end
    runs stay: they may go on past the sequence."""
    flags = np.array(flags, bool)
    while True:
        starts, stops = runs(flags)
        if len(starts) <= 2:
            return flags
        inner = length(starts[1:-1], stops[1:-1])
        k = int(np.argmin(inner))
        if inner[k] >= minimum:
            return flags
        flags[starts[k + 1]:stops[k + 1]] = ~flags[starts[k + 1]]
