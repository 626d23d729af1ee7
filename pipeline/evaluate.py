"""The paper's evaluation protocol (DESIGN.md "Evaluation") for one skeleton estimate against truth.

- Form error: estimate and truth centred on their own centroid per keyframe, Euclidean error per joint.
- Trajectory: centroid depth (along the camera's optical axis) against truth per distance bin, its
  frame-to-frame jitter (p95 of |change|), sudden jumps (centroid faster than 3 m/s), and mean jerk.
"""

from __future__ import annotations

import numpy as np

from pipeline.records import CameraPose, JointTrack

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


def evaluate_estimate(t_s: np.ndarray, joints_m: np.ndarray, truth: JointTrack, pose: CameraPose) -> dict:
    """Form error stats (m), and per distance bin: centroid depth RMSE, jitter p95 (m), jump count."""
    true = truth_at(truth, t_s)
    seen = np.all(np.isfinite(joints_m), axis=(1, 2))  # vision misses joints; score complete keyframes
    joints_m = np.where(seen[:, None, None], joints_m, np.nan)
    with np.errstate(invalid="ignore"):
        centroid = joints_m.mean(axis=1)
    centred = joints_m - centroid[:, None, :]
    true_centred = true - true.mean(axis=1, keepdims=True)
    form = np.linalg.norm(centred - true_centred, axis=-1)
    depth = pose.to_camera(centroid)[:, 2]
    true_depth = pose.to_camera(true.mean(axis=1))[:, 2]
    dt = np.diff(t_s)
    step = np.abs(np.diff(depth))
    speed = np.linalg.norm(np.diff(centroid, axis=0), axis=-1) / dt
    bins = {}
    for lo, hi in DISTANCE_BINS_M:
        inside = (true_depth >= lo) & (true_depth < hi)
        err = (depth - true_depth)[inside]
        err = err[np.isfinite(err)]
        steps = step[inside[1:] & inside[:-1]]
        steps = steps[np.isfinite(steps)]
        bins[_bin_name(lo, hi)] = {
            "keyframes": int(inside.sum()),
            "depth_rmse_m": float(np.sqrt(np.mean(err**2))) if len(err) else None,
            "jitter_p95_m": float(np.percentile(steps, 95)) if len(steps) else None,
            "coverage": float(len(err) / inside.sum()) if inside.sum() else None,
        }
    jerk = np.diff(centroid, n=3, axis=0) / np.median(dt) ** 3
    return {
        "form_error_m": _stats(form.ravel()),
        "jumps": int(np.sum(speed > JUMP_SPEED_M_S)),
        "mean_jerk_m_s3": float(np.nanmean(np.linalg.norm(jerk, axis=-1))),
        "bins": bins,
    }
