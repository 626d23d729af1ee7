"""The far-range scores of pipeline.outputs.evaluate: signed depth bias per distance bin and the centroid's lag."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.core.records import CameraPose, JointTrack
from pipeline.outputs.evaluate import centroid_lag_s, depth_bias, samples

# camera at the origin looking along world x (optical z = world x, optical x = -world y, optical y = -world z)
POSE = CameraPose(np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]]), np.zeros(3))


def _walk(t_s: np.ndarray, delay_s: float = 0.0, offset_m: float = 0.0) -> np.ndarray:
    """(K, 7, 3) a skeleton walking away from the camera at 1 m/s from 6 m, delayed and shifted along x."""
    x = 6.0 + np.clip(t_s - delay_s, 0.0, None) + offset_m
    body = np.linspace(0.0, 1.2, 7)
    return np.stack([np.broadcast_to(x[:, None], (len(t_s), 7)), np.zeros((len(t_s), 7)),
                     np.broadcast_to(body, (len(t_s), 7))], -1)


def test_a_late_estimate_has_its_delay_and_a_negative_bias():
    t = np.arange(0.0, 8.0, 1 / 30)
    truth = JointTrack(t, _walk(t), np.full(len(t), -1, np.int8))
    late = _walk(t, delay_s=0.2)
    assert centroid_lag_s(t, late, truth, POSE, from_m=10.0) == pytest.approx(0.2, abs=0.006)
    assert centroid_lag_s(t, _walk(t), truth, POSE, from_m=10.0) == pytest.approx(0.0, abs=0.006)
    assert centroid_lag_s(t, late, truth, POSE, from_m=20.0) is None
    bias = depth_bias([samples(t, _walk(t, offset_m=-0.05), truth, POSE)], [8.0, 10.0, 15.0])
    assert list(bias) == ["8-10 m", "10-15 m", "15+ m"]
    assert bias["8-10 m"]["keyframes"] == 60 and bias["8-10 m"]["bias_m"] == pytest.approx(-0.05)
    assert bias["10-15 m"]["rmse_m"] == pytest.approx(0.05)
    assert bias["15+ m"] == {"keyframes": 0, "bias_m": None, "rmse_m": None}
