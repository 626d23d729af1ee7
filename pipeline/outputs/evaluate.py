"""The paper's evaluation protocol (DESIGN.md "Evaluation") for one skeleton estimate against truth.

- Form error: estimate and truth centred on their own centroid per keyframe, Euclidean error per joint.
- Trajectory: centroid depth (along the camera's optical axis) against truth per distance bin, its
  frame-to-frame jitter (p95 of |change|), sudden jumps (centroid faster than 3 m/s), and mean jerk.

`samples` holds one estimate's per-keyframe quantities and `scores` pools them (a benchmark suite scores
all its recordings at once). Without truth, `evaluate_motion` gives what needs none: jumps, jerk, and
the jitter per bin of the estimate's own depth.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

from pipeline.core.records import CameraPose, JointTrack

DISTANCE_BINS_M = ((0.0, 3.0), (3.0, 7.0), (7.0, 10.0), (10.0, np.inf))
JUMP_SPEED_M_S = 3.0


def truth_at(truth: JointTrack, t_s: np.ndarray) -> np.ndarray:
    """Truth joints (K, 7, 3) linearly interpolated at times t_s (K,)."""
    flat = truth.joints_world_m.reshape(len(truth.t_s), -1)
    out = np.stack([np.interp(t_s, truth.t_s, flat[:, c], left=np.nan, right=np.nan) for c in range(flat.shape[1])], -1)
    return out.reshape(len(t_s), 7, 3)


def _bin_name(lo: float, hi: float) -> str:
    return f"{lo:g}-{hi:g} m" if np.isfinite(hi) else f"{lo:g}+ m"


def _stats(values: np.ndarray) -> dict:
    values = values[np.isfinite(values)]
    if not len(values):
        return {"n": 0}
    return {"n": int(len(values)), "median": float(np.median(values)), "p95": float(np.percentile(values, 95)),
            "max": float(values.max())}


def _complete(joints_m: np.ndarray) -> np.ndarray:
    """joints_m (K, 7, 3) with every keyframe that misses a joint set to NaN (vision misses joints; the
    protocol scores complete keyframes)."""
    seen = np.all(np.isfinite(joints_m), axis=(1, 2))
    return np.where(seen[:, None, None], joints_m, np.nan)


def form_errors(t_s: np.ndarray, joints_m: np.ndarray, truth: JointTrack) -> np.ndarray:
    """(K, 7) form error (m): estimate and truth each centred on its own centroid per keyframe, Euclidean
    error per joint; NaN on keyframes where the estimate misses a joint or truth does not reach."""
    true = truth_at(truth, t_s)
    joints_m = _complete(joints_m)
    return np.linalg.norm((joints_m - joints_m.mean(axis=1, keepdims=True))
                          - (true - true.mean(axis=1, keepdims=True)), axis=-1)


@dataclass(frozen=True)
class Samples:
    """The per-keyframe quantities the protocol aggregates, for one estimate against truth; `scores` pools
    any number of them (the keyframes of several recordings)."""

    form_m: np.ndarray
    """(K, 7) form error (form_errors)."""
    depth_error_m: np.ndarray
    """(K,) centroid depth minus the truth's, along the camera axis; NaN where either is missing."""
    true_depth_m: np.ndarray
    """(K,) the truth's centroid depth: the distance bins."""
    step_m: np.ndarray
    """(K-1,) |change| of the centroid depth between consecutive keyframes."""
    speed_m_s: np.ndarray
    """(K-1,) centroid speed between consecutive keyframes."""
    jerk_m_s3: np.ndarray
    """(K-3,) |third difference| of the centroid over the median keyframe period cubed."""


def samples(t_s: np.ndarray, joints_m: np.ndarray, truth: JointTrack, pose: CameraPose) -> Samples:
    """The protocol's per-keyframe quantities of the estimate joints_m (K, 7, 3) at t_s (K,)."""
    centroid = _complete(joints_m).mean(axis=1)
    depth = pose.to_camera(centroid)[:, 2]
    true_depth = pose.to_camera(truth_at(truth, t_s).mean(axis=1))[:, 2]
    return Samples(form_errors(t_s, joints_m, truth), depth - true_depth, true_depth, np.abs(np.diff(depth)),
                   *_speed_and_jerk(t_s, centroid))


def _speed_and_jerk(t_s: np.ndarray, centroid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Centroid speed (K-1,) and |jerk| (K-3,) of a centroid track (K, 3)."""
    dt = np.diff(t_s)
    return (np.linalg.norm(np.diff(centroid, axis=0), axis=-1) / dt,
            np.linalg.norm(np.diff(centroid, n=3, axis=0) / np.median(dt) ** 3, axis=-1))


def _finite(values: np.ndarray) -> np.ndarray:
    return values[np.isfinite(values)]


def _p95(values: np.ndarray) -> float | None:
    values = _finite(values)
    return float(np.percentile(values, 95)) if len(values) else None


def _motion(speed_m_s: np.ndarray, jerk_m_s3: np.ndarray) -> dict:
    jerk = _finite(jerk_m_s3)
    return {"jumps": int(np.sum(speed_m_s > JUMP_SPEED_M_S)), "mean_jerk_m_s3": float(jerk.mean()) if len(jerk) else None}


def _inside(depth_m: np.ndarray, lo: float, hi: float) -> np.ndarray:
    with np.errstate(invalid="ignore"):
        return (depth_m >= lo) & (depth_m < hi)


def _steps_inside(step_m: np.ndarray, inside: np.ndarray) -> np.ndarray:
    """The depth changes (K-1,) between consecutive keyframes that are both `inside` (K,)."""
    return step_m[inside[1:] & inside[:-1]]


def scores(pooled: Sequence[Samples]) -> dict:
    """Form error stats (m) over every joint of every keyframe, sudden jumps, mean jerk, and per distance bin
    of the truth's depth: keyframes, centroid depth RMSE, jitter p95 (m) and coverage, over all of `pooled`."""
    bins = {}
    for lo, hi in DISTANCE_BINS_M:
        inside = [_inside(s.true_depth_m, lo, hi) for s in pooled]
        err = _finite(np.concatenate([s.depth_error_m[i] for s, i in zip(pooled, inside)]))
        count = int(sum(i.sum() for i in inside))
        bins[_bin_name(lo, hi)] = {
            "keyframes": count,
            "depth_rmse_m": float(np.sqrt(np.mean(err**2))) if len(err) else None,
            "jitter_p95_m": _p95(np.concatenate([_steps_inside(s.step_m, i) for s, i in zip(pooled, inside)])),
            "coverage": float(len(err) / count) if count else None,
        }
    return {"form_error_m": _stats(np.concatenate([s.form_m.ravel() for s in pooled])),
            **_motion(np.concatenate([s.speed_m_s for s in pooled]), np.concatenate([s.jerk_m_s3 for s in pooled])),
            "bins": bins}


def depth_bias(pooled: Sequence[Samples], edges_m: Sequence[float]) -> dict:
    """Per distance bin [edges_m[i], edges_m[i + 1]) of the truth's depth (the last bin open-ended): its
    keyframes, the mean signed centroid depth error (m; estimate minus truth, negative: too near) and its
    RMSE (m)."""
    out = {}
    for lo, hi in zip(edges_m, [*edges_m[1:], np.inf]):
        err = _finite(np.concatenate([s.depth_error_m[_inside(s.true_depth_m, lo, hi)] for s in pooled]))
        out[_bin_name(lo, hi)] = {"keyframes": int(len(err)), "bias_m": float(err.mean()) if len(err) else None,
                                  "rmse_m": float(np.sqrt(np.mean(err**2))) if len(err) else None}
    return out


def centroid_lag_s(t_s: np.ndarray, joints_m: np.ndarray, truth: JointTrack, pose: CameraPose, from_m: float,
                   max_lag_s: float = 0.5, step_s: float = 0.005) -> float | None:
    """The delay d (s) for which the estimate's centroid depth at t best matches (least squares) the truth's at
    t - d, over the keyframes whose true centroid depth is from_m or more (positive: the estimate runs late);
    None where there are no such keyframes."""
    depth = pose.to_camera(_complete(joints_m).mean(axis=1))[:, 2]
    far = _inside(pose.to_camera(truth_at(truth, t_s).mean(axis=1))[:, 2], from_m, np.inf) & np.isfinite(depth)
    if not far.any():
        return None
    lags = np.arange(-max_lag_s, max_lag_s + step_s / 2, step_s)
    cost = [np.nanmean((depth[far] - pose.to_camera(truth_at(truth, t_s[far] - d).mean(axis=1))[:, 2]) ** 2)
            for d in lags]
    return float(lags[int(np.nanargmin(cost))])


def evaluate_estimate(t_s: np.ndarray, joints_m: np.ndarray, truth: JointTrack, pose: CameraPose) -> dict:
    """Form error stats (m), and per distance bin: centroid depth RMSE, jitter p95 (m), jump count."""
    return scores([samples(t_s, joints_m, truth, pose)])


def evaluate_motion(t_s: np.ndarray, joints_m: np.ndarray, pose: CameraPose) -> dict:
    """What needs no truth: jumps, mean jerk, and per distance bin of the estimate's own centroid depth its
    keyframes and jitter p95 (m)."""
    centroid = _complete(joints_m).mean(axis=1)
    depth = pose.to_camera(centroid)[:, 2]
    step = np.abs(np.diff(depth))
    bins = {_bin_name(lo, hi): {"keyframes": int(_inside(depth, lo, hi).sum()),
                                "jitter_p95_m": _p95(_steps_inside(step, _inside(depth, lo, hi)))}
            for lo, hi in DISTANCE_BINS_M}
    return {**_motion(*_speed_and_jerk(t_s, centroid)), "bins": bins}
