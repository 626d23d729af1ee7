"""The initial guess: one constant-velocity EKF per joint, then inverse kinematics (DESIGN.md stage 2).

State per joint: world position and velocity x = [p, v] (6,). Transition f(x) = F(dt) x with white-noise
acceleration of spectral density q: Q = q [[dt^3/3 I, dt^2/2 I], [dt^2/2 I, dt I]]. Measurement: the
pinhole (u, v) and the depth z along the optical axis of the world point p (fusion.kinematics), with a
sigma per pixel coordinate and a sigma(z) per depth sample. Gating: a measurement whose squared
Mahalanobis distance exceeds the chi-square quantile (3 dof) is retried without its depth (2 dof) and
otherwise skipped; missing measurements are skipped (predict only). After `reinit_after_rejects`
consecutive rejected depths the joint restarts at the measurement, and so it does at its first
measurement after more than `max_gap_s` without one (out of view, occluded): by then the prediction
has drifted, often behind the camera, where the linearised pinhole update is meaningless. Where the depth camera sees
nothing (past ~10 m), a keypoint's missing depth is replaced by the person's depth from apparent size
(`scale_depth`) with a wide sigma, or the depth along the ray would drift without bound. An optional
Rauch-Tung-Striebel pass smooths backwards; across a gap longer than `max_gap_s` a joint's track is
the straight line between its estimates either side (held after its last measurement). Joint
trajectories then give root, link rotations and lengths through skeleton.inverse_kinematics.

Two backends run the same equations. `filterpy` steps one filterpy ExtendedKalmanFilter per joint,
each built completely by `build_filter` from plain f, F, Q, h, H. filterpy spends ~0.15 ms per
predict+update (argument handling, `linalg.inv`, a deepcopy per update), so 7 joints cost ~1.2 ms a
frame (~800 frames/s measured), below the 2000 frames/s target; `vectorised` (the default) runs the
7 joints' filters as one batch of 6x6 numpy arrays per frame (~5000 frames/s forward, ~4000 with the
smoothing pass). The test suite checks that both agree to 1e-9 m.
"""

from __future__ import annotations

import logging
import time
import warnings
from dataclasses import dataclass
from functools import lru_cache
from typing import Callable

import numpy as np
from fusion.inputs import FusionInputs
from fusion.kinematics import camera_measurement, chi2_ppf
from pipeline.core.config import EkfConfig
from pipeline.core.errors import InputError
from pipeline.core.records import CameraIntrinsics, CameraPose, _Frozen
from pipeline.core.skeleton import JOINTS, LINKS, N_JOINTS, inverse_kinematics

log = logging.getLogger(__name__)

FULL, PIXELS, NONE = 3, 2, 0
"""Codes in EkfResult.update: (u, v, depth) used, (u, v) only, nothing."""


@dataclass(frozen=True)
class EkfResult(_Frozen):
    """Joint tracks and the skeleton state they imply, for K keyframes."""

    t_s: np.ndarray
    """(K,)"""
    joints_m: np.ndarray
    """(K, 7, 3) world positions (smoothed, or filtered when smoothing is off)."""
    velocity_m_s: np.ndarray
    """(K, 7, 3)"""
    joint_sigma_m: np.ndarray
    """(K, 7, 3) standard deviation of each position coordinate."""
    root_m: np.ndarray
    """(K, 3) from inverse kinematics."""
    R_world_link: np.ndarray
    """(K, 6, 3, 3) from inverse kinematics (twist from the pelvis' lateral axis)."""
    lengths_m: np.ndarray
    """(6,) median link lengths over the keyframes that measured both ends (seen_lengths)."""
    update: np.ndarray
    """(K, 7) int8: FULL, PIXELS or NONE (what the filter used of each measurement)."""
    n_rejected: int
    """Measurements gated out entirely (both the 3- and the 2-dof gate failed)."""
    n_depth_rejected: int
    """Depth samples gated out (the pixels may still have been used)."""
    wall_s: float
    backend: str


def constant_velocity(dt_s: float, accel_psd_m2_s3: float) -> tuple[np.ndarray, np.ndarray]:
    """F (6, 6) and Q (6, 6) of the constant-velocity model over dt (white-noise acceleration)."""
    I3 = np.eye(3)
    F = np.block([[I3, dt_s * I3], [np.zeros((3, 3)), I3]])
    q = accel_psd_m2_s3
    Q = q * np.block([[dt_s**3 / 3.0 * I3, dt_s**2 / 2.0 * I3], [dt_s**2 / 2.0 * I3, dt_s * I3]])
    return F, Q


def measurement_model(intrinsics: CameraIntrinsics, pose: CameraPose
                      ) -> tuple[Callable[[np.ndarray], np.ndarray], Callable[[np.ndarray], np.ndarray]]:
    """Plain h(x) (3,) = (u, v, z) and H(x) (3, 6) of a joint state x (6,) for this camera."""

    def h(x: np.ndarray) -> np.ndarray:
        return camera_measurement(np.ravel(x)[:3], intrinsics, pose)[0]

    def H(x: np.ndarray) -> np.ndarray:
        out = np.zeros((3, 6))
        out[:, :3] = camera_measurement(np.ravel(x)[:3], intrinsics, pose)[1]
        return out

    return h, H


def _back_project(uv: np.ndarray, z: np.ndarray, sigma: np.ndarray, intrinsics: CameraIntrinsics,
                  pose: CameraPose) -> tuple[np.ndarray, np.ndarray]:
    """World points (n, 3) and their covariance (n, 3, 3) from pixels (n, 2), depths (n,), sigmas (n, 3)."""
    p_w = pose.to_world(intrinsics.back_project(uv, z))
    G = np.zeros((len(z), 3, 3))  # d p_c / d (u, v, z)
    G[:, 0, 0] = z / intrinsics.fx_px
    G[:, 1, 1] = z / intrinsics.fy_px
    G[:, 0, 2] = (uv[:, 0] - intrinsics.cx_px) / intrinsics.fx_px
    G[:, 1, 2] = (uv[:, 1] - intrinsics.cy_px) / intrinsics.fy_px
    G[:, 2, 2] = 1.0
    G = pose.R_world_camera @ G
    return p_w, G @ (sigma[:, :, None] ** 2 * np.swapaxes(G, -1, -2))


@lru_cache(maxsize=1)
def _joint_filter_class() -> type:
    """filterpy's EKF with a plain transition f; only `build_filter` makes one, fully configured. Defined
    on first use: filterpy imports scipy.stats (~0.35 s), which the vectorised backend does not need."""
    from filterpy.kalman import ExtendedKalmanFilter

    class JointFilter(ExtendedKalmanFilter):
        def predict_x(self, u=0):
            self.x = self._f(self.x, self._dt)

        def step(self, dt_s: float) -> None:
            """Predict over dt: x <- f(x), P <- F P F^T + Q."""
            self._dt = dt_s
            self.F, self.Q = self._F(dt_s), self._Q(dt_s)
            self.predict()

        def gated_update(self, z: np.ndarray, sigma: np.ndarray) -> int:
            """Update with (u, v, z), else (u, v), each only inside its gate; returns FULL, PIXELS or NONE."""
            rows_options = ((FULL, [0, 1, 2]), (PIXELS, [0, 1])) if np.isfinite(z[2]) else ((PIXELS, [0, 1]),)
            for code, rows in rows_options:
                x, P = self.x.copy(), self.P.copy()
                self.update(z[rows].reshape(-1, 1), self._H_rows, self._h_rows, R=np.diag(sigma[rows] ** 2),
                            args=(rows,), hx_args=(rows,))
                if self.mahalanobis**2 <= self._gate[code]:
                    return code
                self.x, self.P = x, P
            return NONE

        def _h_rows(self, x, rows):
            return self._h(x)[rows].reshape(-1, 1)

        def _H_rows(self, x, rows):
            return self._H(x)[rows]

    return JointFilter


def build_filter(f: Callable, F: Callable, Q: Callable, h: Callable, H: Callable, x0: np.ndarray,
                 P0: np.ndarray, gate_chi2: dict[int, float]):
    """A filterpy ExtendedKalmanFilter for one joint, complete: f(x, dt), F(dt), Q(dt), h(x), H(x).

    x0 (6,), P0 (6, 6); gate_chi2 maps FULL and PIXELS to the squared-Mahalanobis gates.
    """
    ekf = _joint_filter_class()(dim_x=6, dim_z=3)
    ekf._f, ekf._F, ekf._Q, ekf._h, ekf._H = f, F, Q, h, H
    ekf._gate = dict(gate_chi2)
    ekf._dt = 0.0
    ekf.x = np.asarray(x0, dtype=float).reshape(6, 1).copy()
    ekf.P = np.asarray(P0, dtype=float).copy()
    return ekf


@dataclass
class _Tracks:
    """Per-frame arrays both backends fill (forward pass), then smoothed and packed."""

    x: np.ndarray  # (K, 7, 6) filtered
    P: np.ndarray  # (K, 7, 6, 6)
    x_pred: np.ndarray  # (K, 7, 6) predicted before the update at k
    P_pred: np.ndarray
    started: np.ndarray  # (K, 7) bool
    update: np.ndarray  # (K, 7) int8
    restarted: np.ndarray  # (K, 7) bool: the filter restarted at the measurement (not smoothed across)
    n_rejected: int = 0
    n_depth_rejected: int = 0


def _initial_states(inputs: FusionInputs, config: EkfConfig, k: int, joints: np.ndarray
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Start states (n, 6), covariances (n, 6, 6) for `joints` at keyframe k; a mask of those startable."""
    uv = inputs.uv_px[k, joints]
    z = inputs.depth_m[k, joints].copy()
    sz = inputs.depth_sigma_m[k, joints].copy()
    all_z = inputs.depth_m[k]
    valid_z = np.isfinite(all_z) & (all_z > config.min_depth_m)
    own = np.isfinite(z) & (z > config.min_depth_m)
    if valid_z.any():
        z = np.where(own, z, np.median(all_z[valid_z]))
        sz = np.where(own, sz, config.borrowed_depth_sigma_m)
    ok = np.all(np.isfinite(uv), axis=-1) & np.isfinite(z) & (own | valid_z.any())
    sigma = np.stack([inputs.pixel_sigma_px[k, joints]] * 2 + [sz], axis=-1)
    p, cov = _back_project(np.where(ok[:, None], uv, 0.0), np.where(ok, z, 1.0),
                           np.where(ok[:, None], sigma, 1.0), inputs.intrinsics, inputs.camera_pose)
    x0 = np.concatenate([p, np.zeros_like(p)], axis=-1)
    P0 = np.zeros((len(joints), 6, 6))
    P0[:, :3, :3] = cov
    P0[:, 3:, 3:] = np.eye(3) * config.initial_velocity_sigma_m_s**2
    return x0, P0, ok


def scale_depth(inputs: FusionInputs, min_depth_m: float = 0.1) -> np.ndarray:
    """Person depth (K,) from apparent size: fx sum(l) / sum(pixel lengths) over the links seen; NaN if none.

    The link lengths l are the medians over keyframes where both ends have a depth sample. Links
    foreshortened towards the camera make this an overestimate (by 1 / cos of their tilt), so it only
    stands in, with a wide sigma, where the depth camera sees nothing (past ~10 m).
    """
    uv = inputs.uv_px
    depth = np.where(inputs.depth_m > min_depth_m, inputs.depth_m, np.nan)
    p = inputs.camera_pose.to_world(inputs.intrinsics.back_project(uv, depth))  # (K, 7, 3), NaN if either
    parents, children = np.array(LINKS).T
    lengths_3d = np.linalg.norm(p[:, children] - p[:, parents], axis=-1)  # (K, 6)
    K = len(uv)
    if not np.any(np.isfinite(lengths_3d)):
        return np.full(K, np.nan)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # a link never seen whole: NaN, left out below
        lengths = np.nanmedian(lengths_3d, axis=0)  # (6,)
    f = 0.5 * (inputs.intrinsics.fx_px + inputs.intrinsics.fy_px)
    pixel = np.linalg.norm(uv[:, children] - uv[:, parents], axis=-1)  # (K, 6)
    seen = np.isfinite(pixel) & np.isfinite(lengths) & (pixel > 1.0)
    total_px = np.where(seen, pixel, 0.0).sum(axis=1)
    total_m = np.where(seen, lengths, 0.0).sum(axis=1)
    return np.where(total_px > 0, f * total_m / np.where(total_px > 0, total_px, 1.0), np.nan)


def _measurements(inputs: FusionInputs, config: EkfConfig) -> tuple[np.ndarray, np.ndarray]:
    """z (K, 7, 3) = (u, v, depth) with NaN depth where invalid, and sigmas (K, 7, 3).

    Keypoints without a depth sample get the person's scale depth (a pseudo-measurement with sigma
    scale_depth_sigma_fraction z), so depth stays bounded where the depth camera sees nothing.
    """
    depth = np.where(inputs.depth_m > config.min_depth_m, inputs.depth_m, np.nan)
    depth_sigma = inputs.depth_sigma_m
    if config.scale_depth_sigma_fraction > 0:
        z_scale = scale_depth(inputs, config.min_depth_m)[:, None]
        fill = np.isnan(depth) & np.all(np.isfinite(inputs.uv_px), axis=-1) & np.isfinite(z_scale)
        depth = np.where(fill, z_scale, depth)
        depth_sigma = np.where(fill, config.scale_depth_sigma_fraction * z_scale, depth_sigma)
    z = np.concatenate([inputs.uv_px, depth[..., None]], axis=-1)
    sigma = np.stack([inputs.pixel_sigma_px, inputs.pixel_sigma_px, depth_sigma], axis=-1)
    return z, sigma


def _gates(config: EkfConfig) -> dict[int, float]:
    return {FULL: chi2_ppf(config.gate_probability, 3), PIXELS: chi2_ppf(config.gate_probability, 2)}


def _empty_tracks(K: int) -> _Tracks:
    nan = np.full((K, N_JOINTS, 6), np.nan)
    nanP = np.full((K, N_JOINTS, 6, 6), np.nan)
    return _Tracks(nan, nanP, nan.copy(), nanP.copy(), np.zeros((K, N_JOINTS), bool),
                   np.zeros((K, N_JOINTS), np.int8), np.zeros((K, N_JOINTS), bool))


def _forward_filterpy(inputs: FusionInputs, config: EkfConfig) -> _Tracks:
    """The forward pass with one filterpy filter per joint (the reference backend)."""
    K = inputs.n_keyframes
    z, sigma = _measurements(inputs, config)
    h, H = measurement_model(inputs.intrinsics, inputs.camera_pose)
    q = config.accel_psd_m2_s3

    def f(x, dt):
        return constant_velocity(dt, q)[0] @ x

    def F(dt):
        return constant_velocity(dt, q)[0]

    def Q(dt):
        return constant_velocity(dt, q)[1]

    gates = _gates(config)
    tracks = _empty_tracks(K)
    filters: list = [None] * N_JOINTS
    rejects = np.zeros(N_JOINTS, int)
    last_t = np.full(N_JOINTS, -np.inf)
    for k in range(K):
        dt = inputs.t_s[k] - inputs.t_s[k - 1] if k else 0.0
        for j in range(N_JOINTS):
            ekf = filters[j]
            if ekf is not None:
                ekf.step(dt)
                tracks.x_pred[k, j], tracks.P_pred[k, j] = ekf.x.ravel(), ekf.P
                stale = inputs.t_s[k] - last_t[j] > config.max_gap_s
                if stale and np.all(np.isfinite(z[k, j, :2])):
                    x0, P0, ok = _initial_states(inputs, config, k, np.array([j]))
                    if ok[0]:
                        ekf.x, ekf.P = x0[0].reshape(6, 1), P0[0]
                        tracks.update[k, j], rejects[j] = FULL, 0
                        tracks.restarted[k, j] = True
                elif np.all(np.isfinite(z[k, j, :2])):
                    code = ekf.gated_update(z[k, j], sigma[k, j])
                    tracks.update[k, j] = code
                    depth_given = np.isfinite(z[k, j, 2])
                    tracks.n_rejected += int(code == NONE)
                    tracks.n_depth_rejected += int(depth_given and code != FULL)
                    rejects[j] = rejects[j] + 1 if depth_given and code != FULL else 0
                    if rejects[j] >= config.reinit_after_rejects:
                        x0, P0, ok = _initial_states(inputs, config, k, np.array([j]))
                        ekf.x, ekf.P = x0[0].reshape(6, 1), P0[0]
                        tracks.update[k, j], rejects[j] = FULL, 0
                        tracks.restarted[k, j] = True
            else:
                x0, P0, ok = _initial_states(inputs, config, k, np.array([j]))
                if ok[0]:
                    filters[j] = build_filter(f, F, Q, h, H, x0[0], P0[0], gates)
                    tracks.update[k, j] = FULL
            if tracks.update[k, j] != NONE:
                last_t[j] = inputs.t_s[k]
            if filters[j] is not None:
                tracks.x[k, j], tracks.P[k, j] = filters[j].x.ravel(), filters[j].P
                tracks.started[k, j] = True
    return tracks


def _forward_vectorised(inputs: FusionInputs, config: EkfConfig) -> _Tracks:
    """The forward pass for all 7 joints at once: the same equations as the filterpy backend."""
    K = inputs.n_keyframes
    z_all, sigma_all = _measurements(inputs, config)
    gates = _gates(config)
    intr, pose = inputs.intrinsics, inputs.camera_pose
    tracks = _empty_tracks(K)
    x = np.zeros((N_JOINTS, 6))  # joints not started yet hold a finite dummy state, masked on output
    P = np.broadcast_to(np.eye(6), (N_JOINTS, 6, 6)).copy()
    started = np.zeros(N_JOINTS, bool)
    rejects = np.zeros(N_JOINTS, int)
    last_t = np.full(N_JOINTS, -np.inf)
    I6 = np.eye(6)
    rows3 = np.arange(3)
    for k in range(K):
        z, sigma = z_all[k], sigma_all[k]
        code = np.zeros(N_JOINTS, np.int8)
        stale = started & (inputs.t_s[k] - last_t > config.max_gap_s)
        if started.any():
            dt = inputs.t_s[k] - inputs.t_s[k - 1]
            F, Q = constant_velocity(dt, config.accel_psd_m2_s3)
            x = x @ F.T
            P = F @ P @ F.T + Q
            tracks.x_pred[k], tracks.P_pred[k] = np.where(started[:, None], x, np.nan), P
            has_uv = started & ~stale & np.all(np.isfinite(z[:, :2]), axis=1)
            if has_uv.any():
                hx, Hp = camera_measurement(x[:, :3], intr, pose)
                H = np.concatenate([Hp, np.zeros((N_JOINTS, 3, 3))], axis=-1)  # (7, 3, 6)
                R = sigma[:, :, None] ** 2 * np.eye(3)
                S = H @ P @ np.swapaxes(H, -1, -2) + R
                y = z - hx
                has_z = has_uv & np.isfinite(z[:, 2])
                y_full = np.where(has_z[:, None], y, 0.0)
                S_full = np.where(has_z[:, None, None], S, np.eye(3))
                d_full = np.einsum("ja,ja->j", y_full, np.linalg.solve(S_full, y_full[..., None])[..., 0])
                full = has_z & (d_full <= gates[FULL])
                y_uv = np.where(has_uv[:, None], y[:, :2], 0.0)
                S_uv = np.where(has_uv[:, None, None], S[:, :2, :2], np.eye(2))
                d_uv = np.einsum("ja,ja->j", y_uv, np.linalg.solve(S_uv, y_uv[..., None])[..., 0])
                pixels = has_uv & ~full & (d_uv <= gates[PIXELS])
                code = np.where(full, FULL, np.where(pixels, PIXELS, NONE)).astype(np.int8)
                use = (full[:, None] & (rows3 < 3)) | (pixels[:, None] & (rows3 < 2))  # (7, 3)
                Hm = np.where(use[:, :, None], H, 0.0)
                Rm = np.where(use[:, :, None] & use[:, None, :], R, np.eye(3))
                Sm = Hm @ P @ np.swapaxes(Hm, -1, -2) + Rm
                PHt = P @ np.swapaxes(Hm, -1, -2)
                Kg = np.swapaxes(np.linalg.solve(Sm, np.swapaxes(PHt, -1, -2)), -1, -2)  # (7, 6, 3)
                x = x + (Kg @ np.where(use, y, 0.0)[..., None])[..., 0]
                IKH = I6 - Kg @ Hm
                P = IKH @ P @ np.swapaxes(IKH, -1, -2) + Kg @ Rm @ np.swapaxes(Kg, -1, -2)
                code = np.where(has_uv, code, NONE).astype(np.int8)
                tracks.n_rejected += int(np.sum(has_uv & (code == NONE)))
                depth_bad = has_z & ~full
                tracks.n_depth_rejected += int(depth_bad.sum())
                rejects = np.where(depth_bad, rejects + 1, np.where(has_uv, 0, rejects))
        restart = started & ((rejects >= config.reinit_after_rejects)
                             | (stale & np.all(np.isfinite(z[:, :2]), axis=1)))
        fresh = ~started | restart
        if fresh.any():
            joints = np.flatnonzero(fresh)
            x0, P0, ok = _initial_states(inputs, config, k, joints)
            joints, x0, P0 = joints[ok], x0[ok], P0[ok]
            x[joints], P[joints] = x0, P0
            tracks.restarted[k, joints] = started[joints]
            started[joints] = True
            code[joints] = FULL
            rejects[joints] = 0
        tracks.update[k] = code
        last_t = np.where(code != NONE, inputs.t_s[k], last_t)
        tracks.x[k] = np.where(started[:, None], x, np.nan)
        tracks.P[k] = P
        tracks.started[k] = started
    return tracks


def _smooth(tracks: _Tracks, t_s: np.ndarray, config: EkfConfig) -> tuple[np.ndarray, np.ndarray]:
    """Rauch-Tung-Striebel pass over the filtered tracks: smoothed x (K, 7, 6), P (K, 7, 6, 6)."""
    xs, Ps = tracks.x.copy(), tracks.P.copy()
    for k in range(len(t_s) - 2, -1, -1):
        both = tracks.started[k] & tracks.started[k + 1] & ~tracks.restarted[k + 1]
        if not both.any():
            continue
        F, _ = constant_velocity(t_s[k + 1] - t_s[k], config.accel_psd_m2_s3)
        j = np.flatnonzero(both)
        Pk, Pp = tracks.P[k, j], tracks.P_pred[k + 1, j]
        G = np.swapaxes(np.linalg.solve(Pp, F @ Pk), -1, -2)  # P_k F^T P_pred^-1
        xs[k, j] = tracks.x[k, j] + (G @ (xs[k + 1, j] - tracks.x_pred[k + 1, j])[..., None])[..., 0]
        Ps[k, j] = Pk + G @ (Ps[k + 1, j] - Pp) @ np.swapaxes(G, -1, -2)
    return xs, Ps


def bridge_gaps(x: np.ndarray, update: np.ndarray, t_s: np.ndarray, max_gap_s: float) -> np.ndarray:
    """x (K, 7, 6) with each joint's unmeasured stretches (update NONE) longer than max_gap_s replaced by
    the straight line between the estimates either side (velocity its slope), or after the last
    measurement by that estimate held still."""
    x = x.copy()
    for j in range(x.shape[1]):
        measured = np.flatnonzero(update[:, j] != NONE)
        if not len(measured):
            continue
        for a, b in zip(measured[:-1], measured[1:]):
            if b - a > 1 and t_s[b] - t_s[a] > max_gap_s:
                w = ((t_s[a + 1:b] - t_s[a]) / (t_s[b] - t_s[a]))[:, None]
                x[a + 1:b, j, :3] = (1.0 - w) * x[a, j, :3] + w * x[b, j, :3]
                x[a + 1:b, j, 3:] = (x[b, j, :3] - x[a, j, :3]) / (t_s[b] - t_s[a])
        last = measured[-1]
        if t_s[-1] - t_s[last] > max_gap_s:
            x[last + 1:, j, :3], x[last + 1:, j, 3:] = x[last, j, :3], 0.0
    return x


def seen_lengths(joints_m: np.ndarray, update: np.ndarray, fallback_m: np.ndarray) -> np.ndarray:
    """(6,) each link's median length over the keyframes where both its joints were measured (update not
    NONE): out of view the estimate is a bridge or a hold, whose lengths say nothing. A link never seen
    whole keeps fallback_m's."""
    out = np.array(fallback_m, dtype=float)
    for i, (parent, child) in enumerate(LINKS):
        both = (update[:, parent] != NONE) & (update[:, child] != NONE)
        if both.any():
            out[i] = float(np.median(np.linalg.norm(joints_m[both, child] - joints_m[both, parent], axis=-1)))
    return out


def run_ekf(inputs: FusionInputs, config: EkfConfig) -> EkfResult:
    """Per-joint constant-velocity EKFs over all keyframes, then inverse kinematics (see module docs).

    Raises InputError when a joint is never measured (no keypoint with a usable depth anywhere).
    """
    start = time.perf_counter()
    if config.backend == "filterpy":
        tracks = _forward_filterpy(inputs, config)
    else:
        tracks = _forward_vectorised(inputs, config)
    never = ~tracks.started.any(axis=0)
    if never.any():
        names = ", ".join(JOINTS[j] for j in np.flatnonzero(never))
        raise InputError(None, f"fusion EKF: no usable keypoint and depth for joint(s) {names} in any keyframe")
    x, P = _smooth(tracks, inputs.t_s, config) if config.smooth else (tracks.x, tracks.P)
    # Keyframes before a joint's first measurement hold its first estimate (constant position).
    first = np.argmax(tracks.started, axis=0)
    for j in range(N_JOINTS):
        x[: first[j], j] = x[first[j], j]
        P[: first[j], j] = P[first[j], j]
    x = bridge_gaps(x, tracks.update, inputs.t_s, config.max_gap_s)
    joints = x[..., :3]
    root, R, lengths = inverse_kinematics(joints)
    lengths = seen_lengths(joints, tracks.update, lengths)
    sigma = np.sqrt(np.clip(np.diagonal(P[..., :3, :3], axis1=-2, axis2=-1), 0.0, None))
    wall = time.perf_counter() - start
    log.debug("EKF (%s) over %d keyframes in %.3f s: %d measurements rejected, %d depths rejected",
              config.backend, inputs.n_keyframes, wall, tracks.n_rejected, tracks.n_depth_rejected)
    return EkfResult(
        t_s=inputs.t_s.copy(), joints_m=joints.copy(), velocity_m_s=x[..., 3:].copy(), joint_sigma_m=sigma,
        root_m=root, R_world_link=R, lengths_m=lengths, update=tracks.update, n_rejected=tracks.n_rejected,
        n_depth_rejected=tracks.n_depth_rejected, wall_s=wall, backend=config.backend,
    )
