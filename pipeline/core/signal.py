"""Signal helpers shared by the simulator's replay and the outcomes: gap filling and a zero-phase low-pass."""

from __future__ import annotations

import numpy as np


def fill_nan(x: np.ndarray) -> np.ndarray:
    """Columns of x (K, ...) with NaN gaps linearly interpolated over the sample index (ends held)."""
    x = np.array(x, dtype=float)
    flat = x.reshape(len(x), -1)
    k = np.arange(len(x))
    ok = np.isfinite(flat)
    for c in np.flatnonzero(ok.any(axis=0) & ~ok.all(axis=0)):
        flat[:, c] = np.interp(k, k[ok[:, c]], flat[ok[:, c], c])
    return flat.reshape(x.shape)


def lowpass(x: np.ndarray, rate_hz: float, cutoff_hz: float) -> np.ndarray:
    """Zero-phase Butterworth low-pass (order 2, forwards and backwards) of uniform samples along axis 0.

    Off when cutoff_hz <= 0. Each end is padded by its point reflection about a straight line fitted over
    half a cut-off period, so the filtered ends keep the motion's velocity and are not pinned to one noisy
    end sample.
    """
    from scipy.signal import butter, sosfiltfilt

    if cutoff_hz <= 0:
        return x
    n_pad = min(len(x) - 1, int(np.ceil(3.0 * rate_hz / cutoff_hz)))
    n_fit = max(2, min(len(x), int(np.ceil(0.5 * rate_hz / cutoff_hz))))

    def reflection(side: np.ndarray) -> np.ndarray:  # side[0] is the end sample, side[1:] inwards
        k = np.arange(n_fit, dtype=float)
        flat = side[:n_fit].reshape(n_fit, -1)
        _, anchor = np.polyfit(k, flat, 1)
        return (2.0 * anchor - side[n_pad:0:-1].reshape(n_pad, -1)).reshape(n_pad, *x.shape[1:])

    padded = np.concatenate([reflection(x), x, reflection(x[::-1])[::-1]])
    sos = butter(2, cutoff_hz / (0.5 * rate_hz), output="sos")
    return sosfiltfilt(sos, padded, axis=0, padlen=0)[n_pad:n_pad + len(x)]
