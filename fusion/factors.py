"""The factors of the graph (DESIGN.md "Factor graph"; paper sections II-C and IV-D), and IMU calibration.

Variables, keyed with gtsam.symbol: per keyframe k the root n0_k (Point3, `root_key`) and six link
rotations R_k^i (Rot3, `rot_key`); one shared lengths vector L (6,) (`LENGTHS_KEY`); with the Koopman
factor, one shared progression scale s (1-vector, `PROGRESSION_KEY`, see `progression_steps`); with the
heel rolls' velocity estimated, one shared roll velocity v (2-vector, `ROLL_KEY`, see `contact_residuals`).

Each custom factor is a small error function, measurement first, bound with functools.partial; it
fills its Jacobians only when gtsam asks, each of the shape (rows, dim of its key), because a
missing or misshapen Jacobian crashes the process. Factors that group several measurements keep a
fixed number of rows: a missing measurement gives zero rows, never a change in shape. Their robust
loss is applied per measurement inside the error function (fusion.kinematics.huber_residual) and
their noise model is the unit one; built-in factors use gtsam's Robust(Huber) noise model.

Factors: `camera_factor` (image reprojection + joint depth of one keyframe), `imu_factor` (native
BetweenFactorRot3 from integrated gyro), `contact_factor` (a foot stays put), `koopman_factor`
(r_k = xhat_{k+1}(S_k) - x_{k+1}; for a prior of order 2, on keyframes k - 1, k, k + 1), `trunk_factors` (the trunk turns slowly while walking or
standing), and weak priors (`length_prior`, `keyframe_prior`, `rotation_anchor`).
"""

from __future__ import annotations

import logging
from contextlib import contextmanager
from dataclasses import dataclass
from functools import partial
from typing import NamedTuple

import gtsam
import numpy as np

from fusion.inputs import FusionInputs, ImuInput
from fusion.kinematics import (
    LENGTH_COLS, ROOT_COLS, TANGENT_DIM, block_threshold, huber_residual, rotation_cols, so3_exp, so3_log,
    state_jacobian,
)
from fusion.prior import X_DIM, MotionPrior, checked_predictions, prior_order
from pipeline.core.config import GraphConfig
from pipeline.core.records import ACTIVITIES, CameraIntrinsics, CameraPose, ImuStream, _Frozen
from pipeline.core.skeleton import CHAIN_MASK, CHAINS, LEG_PAIRS, LINK_NAMES, N_JOINTS, N_LINKS

log = logging.getLogger(__name__)

LENGTHS_KEY = gtsam.symbol("l", 0)
PROGRESSION_KEY = gtsam.symbol("s", 0)
"""The Koopman factors' shared progression scale s (1-vector): see progression_steps."""
ROLL_KEY = gtsam.symbol("v", 0)
"""The heel rolls' shared ankle velocity v (2-vector, m/s: forward, up): see contact_residuals."""
GRAVITY_M_S2 = 9.81
"""What an accelerometer at rest reads (upwards)."""
TIME_TOLERANCE_S = 1e-6
"""Keyframe times this close count as equal where a duration is compared with a limit: 6 frames of 30 Hz are
contact_roll_s = 0.2 s exactly, and the last bits of their times (milliseconds in a camera file, seconds
in a recording folder) must not decide."""
FEET = (3, 6)
"""Joint index of the right and left foot (contact_probability columns)."""


def root_key(k: int) -> int:
    """Key of keyframe k's root n0_k (Point3)."""
    return gtsam.symbol("n", k)


def rot_key(k: int, link: int) -> int:
    """Key of keyframe k's rotation of link `link` (Rot3)."""
    return gtsam.symbol("r", N_LINKS * k + link)


def keyframe_keys(k: int) -> list[int]:
    """[root, rotation 0 .. 5] of keyframe k."""
    return [root_key(k)] + [rot_key(k, i) for i in range(N_LINKS)]


def read_keyframe(values: gtsam.Values, keys) -> tuple[np.ndarray, np.ndarray]:
    """Root (3,) and rotations (6, 3, 3) from values at keys [root, r0 .. r5]."""
    return values.atPoint3(keys[0]), np.array([values.atRot3(keys[1 + i]).matrix() for i in range(N_LINKS)])


def robust_k(config: GraphConfig) -> float:
    """The Huber threshold of the robust residuals (0: plain least squares)."""
    return config.huber_k if config.robust_loss == "huber" else 0.0


def _noise(sigma: float | np.ndarray, dim: int, huber_k: float) -> gtsam.noiseModel.Base:
    """Isotropic noise (or diagonal, for `dim` sigmas), wrapped in gtsam's Robust(Huber) at the block
    threshold when huber_k > 0."""
    if np.ndim(sigma):
        base = gtsam.noiseModel.Diagonal.Sigmas(np.asarray(sigma, dtype=float))
    else:
        base = gtsam.noiseModel.Isotropic.Sigma(dim, float(sigma))
    if huber_k <= 0:
        return base
    return gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Huber.Create(block_threshold(huber_k, dim)), base)


def _fill(H: list, blocks: list[np.ndarray], rows: int) -> None:
    """Hand Jacobian blocks to gtsam after checking their row count (a wrong shape would crash it)."""
    for i, block in enumerate(blocks):
        if block.ndim != 2 or block.shape[0] != rows:
            raise ValueError(f"factor Jacobian {i} has shape {block.shape}; {rows} rows expected")
        H[i] = block


_STATE_COLS = (ROOT_COLS,) + tuple(rotation_cols(i) for i in range(N_LINKS))


def _split_state(J: np.ndarray, links=None) -> list[np.ndarray]:
    """Columns of a (rows, 27) keyframe Jacobian as [root, r_i for i in links (all)] blocks (no lengths)."""
    if links is None:
        return [J[:, cols] for cols in _STATE_COLS]
    return [J[:, ROOT_COLS]] + [J[:, _STATE_COLS[1 + i]] for i in links]


# --- batched kernels ----------------------------------------------------------------------------------
#
# Every residual is computed by a kernel over a batch of keyframes: a factor's error function runs it
# on a batch of one, and the batch solver runs it once over all keyframes (`BatchEvaluation`), because
# numpy's per-call overhead, not arithmetic, dominates a single keyframe.


def keyframe_state(root_m: np.ndarray, R_world_link: np.ndarray, lengths_m: np.ndarray, jacobian: bool
                   ) -> tuple[np.ndarray, np.ndarray | None]:
    """Joints x (B, 7, 3) of roots (B, 3), rotations (B, 6, 3, 3), lengths (6,); d vec(x) / d tangent (B, 21, 27)."""
    x = root_m[:, None, :] + CHAIN_MASK @ (lengths_m[:, None] * R_world_link[..., :, 2])
    return x, (state_jacobian(R_world_link, lengths_m) if jacobian else None)


class Camera(NamedTuple):
    """The camera every keyframe shares."""

    intrinsics: CameraIntrinsics
    pose: CameraPose
    min_depth_m: float = 0.1


class CameraMeasurement(NamedTuple):
    """Keypoints and joint depths of B keyframes, pre-whitened: 0 weights where missing or switched off."""

    uv_px: np.ndarray
    """(B, 7, 2), 0 where missing."""
    depth_m: np.ndarray
    """(B, 7), 0 where missing."""
    w_uv: np.ndarray
    """(B, 7) sqrt(weight) / sigma_px, 0 where missing."""
    w_depth: np.ndarray
    """(B, 7) sqrt(weight) / sigma_z, 0 where missing."""
    depth_offset_m: np.ndarray
    """(7,) joint centre behind the seen surface: the model is z_joint - offset."""
    huber_k: float
    pair_mixed: np.ndarray
    """(B, 3) bool per LEG_PAIRS: the pair's depths measure its mean depth only (FusionInputs.depth_pair_mixed)."""

    def at(self, k: int) -> "CameraMeasurement":
        """Keyframe k alone (a batch of one)."""
        return CameraMeasurement(self.uv_px[k:k + 1], self.depth_m[k:k + 1], self.w_uv[k:k + 1],
                                 self.w_depth[k:k + 1], self.depth_offset_m, self.huber_k, self.pair_mixed[k:k + 1])


HIP_PAIR = 0
"""The hips' index in LEG_PAIRS."""


def pair_means(a: np.ndarray, mixed: np.ndarray) -> np.ndarray:
    """a (K, 7) with both joints of every mixed pair (mixed (K, 3), per LEG_PAIRS) holding the pair's mean."""
    out = np.array(a, dtype=float)
    for p, (r, l) in enumerate(LEG_PAIRS):
        both = mixed[:, p]
        out[both, r] = out[both, l] = 0.5 * (out[both, r] + out[both, l])
    return out


def far_sigma_scale(depth_m: np.ndarray, config: GraphConfig) -> np.ndarray:
    """(...) factor on the keypoints' pixel sigma at a person's depth (...) (config.image_far_m): 1 within
    image_far_m, (depth / image_far_m) ** image_far_power beyond; 1 where the depth is unknown (NaN)."""
    depth = np.nan_to_num(np.asarray(depth_m, dtype=float))
    if config.image_far_m <= 0:
        return np.ones_like(depth)
    return np.maximum(depth / config.image_far_m, 1.0) ** config.image_far_power


def camera_measurements(inputs: FusionInputs, config: GraphConfig, ks: slice | None = None) -> CameraMeasurement:
    """The CameraMeasurement of keyframes ks (all by default) from the inputs, switches and weights."""
    ks = slice(None) if ks is None else ks
    uv = inputs.uv_px[ks]
    seen = np.all(np.isfinite(uv), axis=-1) & config.use_image
    z = inputs.depth_m[ks]
    has_z = np.isfinite(z) & (z > config.min_depth_m) & config.use_depth
    w_uv = np.where(seen, np.sqrt(config.image_weight) / np.where(seen, inputs.pixel_sigma_px[ks], 1.0), 0.0)
    w_z = np.where(has_z, np.sqrt(config.depth_weight) / np.where(has_z, inputs.depth_sigma_m[ks], 1.0), 0.0)
    offset = np.zeros(N_JOINTS) if inputs.depth_surface_offset_m is None else inputs.depth_surface_offset_m
    right, left = (list(side) for side in zip(*LEG_PAIRS))
    mixed = np.zeros((len(z), len(LEG_PAIRS)), bool)
    if inputs.depth_pair_mixed is not None and config.mixed_pairs != "keep":
        mixed = inputs.depth_pair_mixed[ks] & has_z[:, right] & has_z[:, left]
    if config.mixed_pairs == "hips_mean":  # a mixed knee or foot pair gives no depth
        legs = mixed & (np.arange(len(LEG_PAIRS)) != HIP_PAIR)
        w_z[:, right] = np.where(legs, 0.0, w_z[:, right])
        w_z[:, left] = np.where(legs, 0.0, w_z[:, left])
        mixed = mixed & ~legs
    return CameraMeasurement(np.where(seen[..., None], uv, 0.0), np.where(has_z, z, 0.0), w_uv, w_z,
                             np.asarray(offset, dtype=float), robust_k(config), mixed)


def camera_measurement_at(inputs: FusionInputs, k: int, config: GraphConfig) -> CameraMeasurement:
    """The CameraMeasurement of keyframe k alone."""
    return camera_measurements(inputs, config, slice(k, k + 1))


def camera_residuals(m: CameraMeasurement, camera: Camera, x: np.ndarray, Jx: np.ndarray | None
                     ) -> tuple[np.ndarray, np.ndarray | None]:
    """Whitened, robustified image and depth residuals (B, 21), per joint [u, v, z], and d / d tangent (B, 21, 27).

    Image: (u, v)(n^j) - (u, v)_meas over sigma_px (paper II-C, item 2); depth: z(n^j) - offset - z_meas
    over sigma(z) (item 3). Each joint's pixel pair and its depth get their own Huber loss. Joints with
    no measurement, or nearer the camera plane than min_depth_m, give zero rows. A mixed pair (m.pair_mixed)
    has one depth row, in its right joint's place, on the pair's mean: (z_r + z_l) / 2 - offsets - the mean
    measured depth, over the mean of their sigmas (the two are one measurement); its left joint's row is 0.
    x (B, 7, 3) and Jx (B, 21, 27) come from `keyframe_state`.
    """
    p_c = (x - camera.pose.t_world_camera_m) @ camera.pose.R_world_camera
    valid = p_c[..., 2] > camera.min_depth_m
    p_c = np.where(valid[..., None], p_c, _AHEAD)
    intr = camera.intrinsics
    inv_z = 1.0 / p_c[..., 2]
    u = intr.fx_px * p_c[..., 0] * inv_z + intr.cx_px
    v = intr.fy_px * p_c[..., 1] * inv_z + intr.cy_px
    w_uv = np.where(valid, m.w_uv, 0.0)
    w_z = np.where(valid, m.w_depth, 0.0)
    e_uv, J_uv = huber_residual(np.stack([u - m.uv_px[..., 0], v - m.uv_px[..., 1]], axis=-1) * w_uv[..., None],
                                m.huber_k, lazy=True)
    raw_z = pair_means(p_c[..., 2] - m.depth_offset_m - m.depth_m, m.pair_mixed)
    mixed = np.nonzero(m.pair_mixed)  # (keyframes, pairs)
    if len(mixed[0]):
        right, left = (np.array(side)[mixed[1]] for side in zip(*LEG_PAIRS))
        b = mixed[0]
        w_r, w_l = w_z[b, right], w_z[b, left]
        with np.errstate(invalid="ignore", divide="ignore"):
            w_pair = np.where(w_r * w_l > 0, 2 * w_r * w_l / (w_r + w_l), 0.0)  # over the mean sigma
        w_z = w_z.copy()
        w_z[b, right], w_z[b, left] = w_pair, 0.0  # one row: the right joint's
    e_z, J_z = huber_residual((raw_z * w_z)[..., None], m.huber_k, lazy=True)
    r = np.concatenate([e_uv, e_z], axis=-1).reshape(len(x), 3 * N_JOINTS)
    if Jx is None:
        return r, None
    # d(u, v, z) / d p_c, whitened and robustified, then through p_c = R_wc^T (n - t) and the state.
    D = np.zeros(x.shape + (3,))
    D[..., 0, 0] = intr.fx_px * inv_z
    D[..., 0, 2] = -intr.fx_px * p_c[..., 0] * inv_z**2
    D[..., 1, 1] = intr.fy_px * inv_z
    D[..., 1, 2] = -intr.fy_px * p_c[..., 1] * inv_z**2
    D[..., :2, :] *= w_uv[..., None, None]
    if J_uv is not None:
        D[..., :2, :] = J_uv @ D[..., :2, :]
    D[..., 2, 2] = w_z if J_z is None else J_z[..., 0, 0] * w_z
    M = D @ camera.pose.R_world_camera.T  # (B, 7, 3, 3)
    Jn = Jx.reshape(len(x), N_JOINTS, 3, TANGENT_DIM)
    J = M @ Jn
    if len(mixed[0]):  # the mean's row also moves with the left joint: half of its z
        J[b, right, 2] = 0.5 * (J[b, right, 2] + (M[b, right, 2, None, :] @ Jn[b, left])[:, 0])
    return r, J.reshape(len(x), 3 * N_JOINTS, TANGENT_DIM)


_AHEAD = np.array([0.0, 0.0, 1.0])
"""Stand-in camera point for joints behind the camera (their rows are zeroed)."""


PROGRESSION_MATRIX = np.kron(np.full((N_JOINTS, N_JOINTS), 1.0 / N_JOINTS), np.diag([1.0, 1.0, 0.0]))
"""(21, 21): vec of the horizontal centroid step of a joint displacement, repeated for every joint."""


def progression_steps(x0: np.ndarray, xhat: np.ndarray) -> np.ndarray:
    """D (P, 7, 3): the horizontal step of the predicted centroid, xhat (P, 7, 3) against x0, for every joint.

    The Koopman map sees one pose, not how fast its owner walks: trained on many participants, it predicts
    their mean progression for that pose (on the suite's 10MWTs the true step is 0.72-1.24 of it). The factor
    predicts xhat + (s - 1) D, with s (PROGRESSION_KEY) estimated with the skeleton: the near keyframes,
    which the camera measures well, tell the graph the participant's pace, which then carries the far ones.
    """
    return ((xhat - x0).reshape(len(x0), -1) @ PROGRESSION_MATRIX.T).reshape(x0.shape)


MAX_KOOPMAN_STEPS = 15
"""Frame periods (0.5 s at 30 Hz) beyond which an interval, a gap in the recording, has no Koopman factor:
the map iterated that far predicts little (walking: 13 cm at 15 steps, BENCHMARKS.md), and a long gap
would cost one iteration per period at every linearisation."""


def _pair_weights(weight: float | np.ndarray, steps: np.ndarray, used: np.ndarray) -> np.ndarray:
    """(P, 7, 3): the factor weight (a scalar, or per joint coordinate (7, 3)) over the steps, 0 where unused."""
    w = np.broadcast_to(np.asarray(weight, dtype=float), (N_JOINTS, 3))
    return np.where(used[:, None, None], w / steps[:, None, None], 0.0)


def koopman_weight(prior: MotionPrior, config: GraphConfig) -> float | np.ndarray:
    """sqrt(koopman_weight) / sigma: sigma the prior's own sigma_m (scalar or (7, 3)) where it has one,
    else config.koopman_sigma_m."""
    sigma = getattr(prior, "sigma_m", None)
    if sigma is None:
        return float(np.sqrt(config.koopman_weight) / config.koopman_sigma_m)
    sigma = np.asarray(sigma, dtype=float)
    if sigma.shape not in ((), (N_JOINTS, 3)) or not np.all(np.isfinite(sigma) & (sigma > 0)):
        raise ValueError(f"MotionPrior.sigma_m must be a positive scalar or ({N_JOINTS}, 3); found shape {sigma.shape}")
    return np.sqrt(config.koopman_weight) / sigma


def koopman_residuals(prior: MotionPrior, activity: np.ndarray, weight: float, huber_k: float, x0: np.ndarray,
                      x1: np.ndarray, J0x: np.ndarray | None, J1x: np.ndarray | None, scale: float | None = None,
                      steps: np.ndarray | None = None
                      ) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None, np.ndarray | None]:
    """r_k = xhat_{k+1}(x_k) + (s - 1) D_k - x_{k+1} (P, 21), whitened and robustified per joint, for P pairs
    of keyframes; d r / d tangent_k and d r / d tangent_{k+1} (P, 21, 27) each (the length columns of both
    add up), and d r / d s (P, 21, 1) (None without a progression scale: s = 1, the paper's factor).

    Paper eq. (jacobian-wrt-general): d r / d S_k = (d xhat / d x_k)(d x_k / d S_k), the prior's
    Jacobian carrying N, K_a and N^-1, and d r / d S_{k+1} = -d x_{k+1} / d S_{k+1}, where d x / d S
    are eqs. (derivatives-joint-R) and (jac-links). D_k is linear in xhat - x_k (progression_steps), so
    with s the prediction's Jacobian becomes J + (s - 1) Pi (J - I). The activity of each pair is held fixed.

    The map predicts one camera frame period ahead (it is trained on the camera's clock). A pair `steps`
    n > 1 periods apart (records.frame_steps: frames were dropped; default 1) is predicted by iterating it n times
    (its Jacobian the product of the steps' Jacobians) and weighs 1/n: the iterated map's error grows
    about linearly with the steps (Koopman errors at 1, 5 and 15 steps in BENCHMARKS.md). A pair more
    than MAX_KOOPMAN_STEPS apart has no factor; its rows here are zero.
    """
    jacobian = J0x is not None
    P = len(x0)
    xhat, Jp = checked_predictions(prior, x0, activity, jacobian)
    steps = np.ones(P, int) if steps is None else np.asarray(steps, dtype=int)
    used = steps <= MAX_KOOPMAN_STEPS
    for n in range(2, int(steps[used].max(initial=1)) + 1):
        more = np.flatnonzero(used & (steps >= n))
        xhat[more], J_step = checked_predictions(prior, xhat[more], activity[more], jacobian)
        if jacobian:
            Jp[more] = J_step @ Jp[more]
    weight = _pair_weights(weight, steps, used)  # (P, 7, 3)
    if scale is not None:
        D = progression_steps(x0, xhat)
        xhat = xhat + (scale - 1.0) * D
        if jacobian:
            Jp = Jp + (scale - 1.0) * (PROGRESSION_MATRIX @ (Jp - np.eye(3 * N_JOINTS)))
    e, J_rob = huber_residual((xhat - x1) * weight, huber_k, lazy=True)  # (P, 7, 3), (P, 7, 3, 3) or None
    r = e.reshape(P, 3 * N_JOINTS)
    if not jacobian:
        return r, None, None, None
    rows = weight.reshape(P, 3 * N_JOINTS, 1)
    J0 = (rows * (Jp @ J0x)).reshape(P, N_JOINTS, 3, TANGENT_DIM)
    J1 = (-rows * J1x).reshape(P, N_JOINTS, 3, TANGENT_DIM)
    Js = None if scale is None else weight[..., None] * D[..., None]  # (P, 7, 3, 1)
    if J_rob is not None:
        J0, J1 = J_rob @ J0, J_rob @ J1
        Js = None if Js is None else J_rob @ Js
    return (r, J0.reshape(P, 3 * N_JOINTS, TANGENT_DIM), J1.reshape(P, 3 * N_JOINTS, TANGENT_DIM),
            None if Js is None else Js.reshape(P, 3 * N_JOINTS, 1))


def order2_residuals(prior: MotionPrior, activity: np.ndarray, weight: float | np.ndarray, huber_k: float,
                     xp: np.ndarray, x0: np.ndarray, x1: np.ndarray, Jpx: np.ndarray | None, J0x: np.ndarray | None,
                     J1x: np.ndarray | None, steps: np.ndarray | None = None,
                     previous_steps: np.ndarray | None = None
                     ) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None, np.ndarray | None]:
    """r_k = xhat_{k+1}(x_k, x_{k-1}) - x_{k+1} (P, 21) of a prior of order 2, whitened and robustified per
    joint, for P triplets of keyframes xp = x_{k-1}, x0 = x_k, x1 = x_{k+1} (P, 7, 3); d r / d tangent of
    k - 1, k and k + 1 (P, 21, 27) each (their length columns add up). weight: a scalar or (7, 3).

    Frame periods (records.frame_steps): n = steps from k to k + 1, m = previous_steps from k - 1 to k
    (default 1). The prior reads two keyframes one period apart, so x_{k-1} is first moved to one period
    before x_k along the line through both, x' = x_k - (x_k - x_{k-1}) / m (exact under constant
    velocity), and the prior is iterated n times on (x_k, x') as the order-1 factor iterates its map; the
    weight is 1/n of a single step's. For the constant-velocity prior this is xhat = x_k + (n / m)(x_k -
    x_{k-1}): the velocity scaled by the ratio of the intervals. A triplet with n or m beyond
    MAX_KOOPMAN_STEPS has no factor; its rows here are zero. There is no progression scale: an order-2
    prior reads the pace from x_k - x_{k-1}.
    """
    jacobian = J0x is not None
    P = len(x0)
    n = np.ones(P, int) if steps is None else np.asarray(steps, dtype=int)
    m = np.ones(P, int) if previous_steps is None else np.asarray(previous_steps, dtype=int)
    used = (n <= MAX_KOOPMAN_STEPS) & (m <= MAX_KOOPMAN_STEPS)
    c = (1.0 / m)[:, None, None]
    a, b = np.array(x0, dtype=float), x0 - c * (x0 - xp)  # the newest and the one before, one period apart
    if jacobian:
        eye = np.broadcast_to(np.eye(X_DIM), (P, X_DIM, X_DIM))
        A = np.concatenate([eye, np.zeros_like(eye)], axis=2)  # d vec a / d [vec x_k, vec x_{k-1}] (P, 21, 42)
        B = np.concatenate([(1.0 - c) * eye, c * eye], axis=2)
    for step in range(1, int(n[used].max(initial=0)) + 1):
        more = np.flatnonzero(used & (n >= step))
        xhat, J = checked_predictions(prior, np.stack([a[more], b[more]], axis=1), activity[more], jacobian)
        b[more], a[more] = a[more], xhat
        if jacobian:
            A_next = J[:, :, :X_DIM] @ A[more] + J[:, :, X_DIM:] @ B[more]
            B[more], A[more] = A[more], A_next
    w = _pair_weights(weight, n, used)
    e, J_rob = huber_residual((a - x1) * w, huber_k, lazy=True)
    r = e.reshape(P, X_DIM)
    if not jacobian:
        return r, None, None, None
    rows = w.reshape(P, X_DIM, 1)
    blocks = [rows * (A[:, :, X_DIM:] @ Jpx), rows * (A[:, :, :X_DIM] @ J0x), -rows * J1x]
    out = []
    for J in blocks:
        J = J.reshape(P, N_JOINTS, 3, TANGENT_DIM)
        out.append((J if J_rob is None else J_rob @ J).reshape(P, X_DIM, TANGENT_DIM))
    return r, *out


class RollMotion(NamedTuple):
    """What a heel roll's contact rows predict the ankle does: move dt_s v[0] along the stance shank's
    heading and dt_s v[1] up, per keyframe pair."""

    dt_s: np.ndarray
    """(C,) the pair's duration where its keyframes are in a heel roll, 0 elsewhere (no motion)."""
    R_shank: np.ndarray
    """(C, 3, 3) the stance shank's rotation at the pair's first keyframe."""
    velocity_m_s: np.ndarray
    """(2,) the shared roll velocity (ROLL_KEY)."""


_E_Y_HAT = np.array([[0.0, 0.0, 1.0], [0.0, 0.0, 0.0], [-1.0, 0.0, 0.0]])
"""hat(e_y): d(R e_y) / d theta = -R hat(e_y) for R exp(theta)."""
_HORIZONTAL = np.array([1.0, 1.0, 0.0])
_ROTATION_START = np.array([rotation_cols(i).start for i in range(N_LINKS)])


def contact_residuals(joint: np.ndarray, weight: np.ndarray, huber_k: float, x0: np.ndarray, x1: np.ndarray,
                      J0x: np.ndarray | None, J1x: np.ndarray | None, roll: RollMotion | None = None
                      ) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None, np.ndarray | None]:
    """Foot motion n^f_{k+1} - n^f_k - m (C, 3), whitened (weight sqrt(w P) / sigma) and robustified, for C
    contacts with foot joints joint (C,); d / d tangent_k and d / d tangent_{k+1} (C, 3, 27); d / d v (C, 3, 2)
    with `roll` (else None).

    m is the heel roll's motion (0 without `roll`): dt (v[0] h + v[1] e_z), h the horizontal heading of the
    stance shank at k (its y axis: skeleton.inverse_kinematics keeps the links' x axes lateral, so y points
    forward). While the heel rolls off, the ankle pivots forward and up about the toes, which stay down; with
    no foot segment in the skeleton the roll's velocity is one per recording, estimated where the camera sees
    the rolls (near it) and carrying the steps where it does not.
    """
    c = np.arange(len(joint))
    motion = 0.0
    if roll is not None:
        forward = roll.R_shank[:, :, 1] * _HORIZONTAL
        norm = np.linalg.norm(forward, axis=-1)
        heading = forward / norm[:, None]
        up = np.broadcast_to(np.array([0.0, 0.0, 1.0]), heading.shape)
        directions = roll.dt_s[:, None, None] * np.stack([heading, up], axis=-1)  # (C, 3, 2)
        motion = directions @ roll.velocity_m_s
    e, J_rob = huber_residual((x1[c, joint] - x0[c, joint] - motion) * weight[:, None], huber_k, lazy=True)
    if J0x is None:
        return e, None, None, None
    rows = 3 * joint[:, None] + np.arange(3)  # (C, 3)
    scale = weight[:, None, None] * (np.eye(3) if J_rob is None else J_rob)
    J0 = -scale @ J0x[c[:, None], rows]
    J_roll = None
    if roll is not None:
        J_roll = -scale @ directions
        d_heading = ((np.eye(3) - heading[:, :, None] * heading[:, None, :]) / norm[:, None, None] * _HORIZONTAL
                     ) @ (-roll.R_shank @ _E_Y_HAT)  # (C, 3, 3): d h / d theta of the shank
        shank_cols = _ROTATION_START[joint - 1][:, None] + np.arange(3)  # link j - 1 ends at joint j
        J0[c[:, None, None], np.arange(3)[None, :, None], shank_cols[:, None, :]] -= scale @ (
            (roll.dt_s * roll.velocity_m_s[0])[:, None, None] * d_heading)
    return e, J0, scale @ J1x[c[:, None], rows], J_roll


class BatchEvaluation:
    """All keyframes' custom-factor residuals (and Jacobians) at one Values, computed in one batch.

    The batch solver calls `evaluate` on the state arrays of a Values right before gtsam linearises
    that Values; each custom factor's error function then hands gtsam its cached rows. An error
    function uses the cache only while it is active (`deactivate` ends it) and only if the roots of
    its keyframes equal the cached ones bit for bit (else it computes its rows itself), so a stale
    cache cannot leak into a result: every solver step moves every root. `error` sums the cached
    residuals, which is how the solver evaluates the custom factors' share of the graph error.
    """

    def __init__(self, camera: Camera, measurement: CameraMeasurement | None):
        self.camera = camera
        self.measurement = measurement
        self.koopman: tuple[MotionPrior, float | np.ndarray, float, np.ndarray] | None = None
        self.activity: np.ndarray | None = None
        self.contacts = np.zeros((0, 3), int)  # (C, 3): k, foot joint, row
        self.contact_weight = np.zeros(0)
        self.contact_roll_dt_s = np.zeros(0)
        self.contact_huber_k = 0.0
        self.active = False
        self.root: np.ndarray | None = None
        self.scale: float | None = None
        self.roll: tuple[float, float] | None = None
        self.out: dict[str, tuple] = {}

    def set_koopman(self, prior: MotionPrior, activity: np.ndarray, weight: float | np.ndarray, huber_k: float,
                    steps: np.ndarray) -> None:
        """The Koopman factors of every pair k, k + 1 (a prior of order 2: every triplet k - 1, k, k + 1, at
        index k - 1): activity (K,) (of k), steps (K-1,) (records.frame_steps), weight (koopman_weight)."""
        self.koopman = (prior, weight, huber_k, np.asarray(steps, dtype=int))
        self.activity = np.asarray(activity, dtype=int).copy()

    def add_camera(self, k: int, measurement: CameraMeasurement) -> CameraMeasurement:
        """The camera factor of keyframe k: its rows of the batch's measurement (which covers all keyframes)."""
        return measurement.at(k)

    def add_koopman(self, index: int, measurement: "KoopmanMeasurement", previous_steps: int = 1) -> None:
        """Koopman factors read their rows from set_koopman's pairs: nothing to register."""

    def add_contact(self, k: int, joint: int, weight: float, huber_k: float, roll_dt_s: float = 0.0) -> int:
        """Register the contact of foot `joint` over keyframes k, k + 1 (a heel roll's over roll_dt_s > 0:
        ContactMeasurement); returns its row in the batch."""
        row = len(self.contacts)
        self.contacts = np.vstack([self.contacts, [k, joint, row]])
        self.contact_weight = np.append(self.contact_weight, weight)
        self.contact_roll_dt_s = np.append(self.contact_roll_dt_s, roll_dt_s)
        self.contact_huber_k = huber_k
        return row

    def evaluate(self, root_m: np.ndarray, R_world_link: np.ndarray, lengths_m: np.ndarray, jacobian: bool,
                 scale: float | None = None, roll_m_s: np.ndarray | None = None) -> None:
        """Compute every registered residual at the state (K, 3), (K, 6, 3, 3), (6,), progression scale
        (None: the Koopman factors have none) and roll velocity (2,) (None: no contact has a roll's motion)
        and activate the cache."""
        x, Jx = keyframe_state(root_m, R_world_link, lengths_m, jacobian)
        out = {}
        if self.measurement is not None:
            out["camera"] = camera_residuals(self.measurement, self.camera, x, Jx)
        if self.koopman is not None and prior_order(self.koopman[0]) == 2:
            prior, weight, huber_k, steps = self.koopman
            if len(x) > 2:
                out["koopman"] = order2_residuals(prior, self.activity[1:-1], weight, huber_k, x[:-2], x[1:-1],
                                                  x[2:], *((None,) * 3 if Jx is None else (Jx[:-2], Jx[1:-1], Jx[2:])),
                                                  steps[1:], steps[:-1])
        elif self.koopman is not None and len(x) > 1:
            prior, weight, huber_k, steps = self.koopman
            out["koopman"] = koopman_residuals(prior, self.activity[:-1], weight, huber_k, x[:-1], x[1:],
                                               None if Jx is None else Jx[:-1], None if Jx is None else Jx[1:],
                                               scale, steps)
        if len(self.contacts):
            k, joint = self.contacts[:, 0], self.contacts[:, 1]
            roll = None if roll_m_s is None else RollMotion(self.contact_roll_dt_s, R_world_link[k, joint - 1],
                                                            np.asarray(roll_m_s, dtype=float))
            out["contact"] = contact_residuals(joint, self.contact_weight, self.contact_huber_k, x[k], x[k + 1],
                                               None if Jx is None else Jx[k], None if Jx is None else Jx[k + 1], roll)
        self.out, self.jacobian, self.active, self.scale = out, jacobian, True, scale
        self.roll = None if roll_m_s is None else tuple(np.asarray(roll_m_s, dtype=float).tolist())
        self.root = [tuple(r) for r in np.asarray(root_m).tolist()]

    def error(self) -> float:
        """0.5 sum of squared residuals of every registered factor (their gtsam error: unit noise models)."""
        return float(sum(0.5 * np.sum(out[0] ** 2) for out in self.out.values()))

    def deactivate(self) -> None:
        self.active = False
        self.out = {}

    def lookup(self, kind: str, index: int, roots: tuple[tuple[int, np.ndarray], ...], jacobian: bool,
               scale: float | None = None, values: gtsam.Values | None = None, roll: tuple | None = None):
        """The cached (residual, Jacobians...) of factor `index` of `kind`, or None unless active and the
        factor's keyframes (k, root at k), and the progression scale or roll velocity of a factor that has
        one, all match the cached state (`values`, the factor's, is not read here)."""
        if not self.active or (jacobian and not self.jacobian) or kind not in self.out:
            return None
        if (scale is not None and scale != self.scale) or (roll is not None and roll != self.roll):
            return None
        if any(self.root[k] != tuple(root) for k, root in roots):
            return None
        return tuple(None if a is None else a[index] for a in self.out[kind])


class WindowEvaluation:
    """The custom-factor rows of a sliding window's keyframes, computed in one batch per smoother update.

    iSAM2 linearises every factor it relinearises in one update at the same linearisation point (its
    theta, moved by the step of the relinearised variables before any factor is linearised). While
    active (`updating`, around each update), the first factor gtsam asks computes the rows of every
    registered factor of the window's keyframes [first, last] from the Values it was handed: one
    keyframe_state per keyframe, shared by its camera, contact and Koopman factors, and one kernel call
    per kind. The others read their rows; a factor whose keyframes' roots (or progression scale, or roll
    velocity) differ from the cached ones bit for bit computes its own, so a stale cache cannot leak into a
    result. Factors register as they are built (camera_factor, contact_factor, koopman_factor with `batch`).
    """

    def __init__(self, camera: Camera):
        self.camera = camera
        self.measurement: dict[int, CameraMeasurement] = {}
        self.koopman: dict[int, tuple[KoopmanMeasurement, int]] = {}  # index -> measurement, previous steps
        self.activity: dict[int, int] = {}  # the Koopman factors' activity by keyframe (as _koopman_error reads it)
        # index -> k, foot joint, weight, huber_k, roll_dt_s
        self.contacts: dict[int, tuple[int, int, float, float, float]] = {}
        self.forgotten = 0
        self.roll: tuple[float, float] | None = None
        self.hits = self.misses = 0
        """Lookups while active that found their rows, and that did not (the factor computed its own)."""
        self.first, self.last = 0, -1
        self.active = False
        self.out: dict[str, tuple] | None = None
        self.rows: dict[str, dict[int, int]] = {}
        self.jacobian = False
        self.root: list[tuple] = []
        self.scale: float | None = None

    def add_camera(self, k: int, measurement: CameraMeasurement) -> CameraMeasurement:
        """Register keyframe k's camera factor; `measurement` holds keyframe k alone."""
        self.measurement[k] = measurement
        return measurement

    def add_koopman(self, index: int, measurement: "KoopmanMeasurement", previous_steps: int = 1) -> None:
        """Register the Koopman factor on keyframes index, index + 1 (order 2: index, index + 1, index + 2)."""
        self.koopman[index] = (measurement, previous_steps)
        self.activity[index + (1 if prior_order(measurement.prior) == 2 else 0)] = measurement.activity

    def add_contact(self, k: int, joint: int, weight: float, huber_k: float, roll_dt_s: float = 0.0) -> int:
        """Register the contact of foot `joint` over keyframes k, k + 1 (a heel roll's over roll_dt_s > 0);
        returns its index."""
        index = len(self.contacts) + self.forgotten
        self.contacts[index] = (k, joint, weight, huber_k, roll_dt_s)
        return index

    @contextmanager
    def updating(self, first: int, last: int):
        """Cache active for one smoother update whose Values hold keyframes first .. last; older
        registrations are forgotten (the smoother marginalised them)."""
        for k in [k for k in self.measurement if k < first]:
            del self.measurement[k]
        for k in [k for k in self.koopman if k < first]:
            del self.koopman[k]
        for k in [k for k in self.activity if k < first]:
            del self.activity[k]
        for index in [i for i, c in self.contacts.items() if c[0] < first]:
            del self.contacts[index]
            self.forgotten += 1
        self.first, self.last, self.active, self.out = first, last, True, None
        try:
            yield self
        finally:
            self.active, self.out = False, None

    def _evaluate(self, values: gtsam.Values, jacobian: bool) -> None:
        first, last = self.first, self.last
        ks = range(first, last + 1)
        root = np.array([values.atPoint3(root_key(k)) for k in ks])
        R = np.array([[values.atRot3(rot_key(k, i)).matrix() for i in range(N_LINKS)] for k in ks])
        x, Jx = keyframe_state(root, R, values.atVector(LENGTHS_KEY), jacobian)
        at = lambda J, i: None if J is None else J[i]  # noqa: E731
        out, rows = {}, {}
        cams = [k for k in ks if k in self.measurement]
        if cams:
            m = [self.measurement[k] for k in cams]
            stacked = CameraMeasurement(*(np.concatenate([getattr(a, f) for a in m]) for f in
                                          ("uv_px", "depth_m", "w_uv", "w_depth")), m[0].depth_offset_m,
                                        m[0].huber_k, np.concatenate([a.pair_mixed for a in m]))
            i = np.array(cams) - first
            out["camera"] = camera_residuals(stacked, self.camera, x[i], at(Jx, i))
            rows["camera"] = {k: n for n, k in enumerate(cams)}
        pairs = [j for j in sorted(self.koopman) if first <= j and j + self.span(j) <= last]
        self.scale = float(values.atVector(PROGRESSION_KEY)[0]) if values.exists(PROGRESSION_KEY) else None
        if pairs:
            ms = [self.koopman[j][0] for j in pairs]
            prior, weight, huber_k = ms[0].prior, ms[0].weight, ms[0].huber_k
            activity = np.array([m.activity for m in ms])
            steps = np.array([m.steps for m in ms])
            i = np.array(pairs) - first
            if prior_order(prior) == 2:
                previous = np.array([self.koopman[j][1] for j in pairs])
                out["koopman"] = order2_residuals(prior, activity, weight, huber_k, x[i], x[i + 1], x[i + 2],
                                                  at(Jx, i), at(Jx, i + 1), at(Jx, i + 2), steps, previous)
            else:
                out["koopman"] = koopman_residuals(prior, activity, weight, huber_k, x[i], x[i + 1], at(Jx, i),
                                                   at(Jx, i + 1), self.scale, steps)
            rows["koopman"] = {j: n for n, j in enumerate(pairs)}
        self.roll = tuple(values.atVector(ROLL_KEY).tolist()) if values.exists(ROLL_KEY) else None
        live = [c for c, (k, *_) in self.contacts.items() if first <= k < last]
        if live:
            k, joint, weight, huber_k, roll_dt_s = (np.array(a) for a in zip(*(self.contacts[c] for c in live)))
            i = k - first
            roll = None if self.roll is None else RollMotion(roll_dt_s, R[i, joint - 1], np.array(self.roll))
            out["contact"] = contact_residuals(joint, weight, float(huber_k[0]), x[i], x[i + 1], at(Jx, i),
                                               at(Jx, i + 1), roll)
            rows["contact"] = {c: n for n, c in enumerate(live)}
        self.out, self.rows, self.jacobian = out, rows, jacobian
        self.root = [tuple(r) for r in root.tolist()]

    def span(self, index: int) -> int:
        """Keyframes after `index` that the Koopman factor registered at `index` spans (1, or 2 for order 2)."""
        return 2 if prior_order(self.koopman[index][0].prior) == 2 else 1

    def lookup(self, kind: str, index: int, roots: tuple[tuple[int, np.ndarray], ...], jacobian: bool,
               scale: float | None = None, values: gtsam.Values | None = None, roll: tuple | None = None):
        """The rows of factor `index` of `kind` (computed from `values` on the first call of an update), or
        None when inactive or when its keyframes' roots, its progression scale or its roll velocity differ
        from the batch's."""
        if not self.active or values is None:
            return None
        if self.out is None or (jacobian and not self.jacobian):
            self._evaluate(values, jacobian)
        row = self.rows.get(kind, {}).get(index)
        if (row is None or (scale is not None and scale != self.scale) or (roll is not None and roll != self.roll)
                or any(not self.first <= k <= self.last or self.root[k - self.first] != tuple(root)
                       for k, root in roots)):
            self.misses += 1
            return None
        self.hits += 1
        return tuple(None if a is None else a[row] for a in self.out[kind])


class _Slot(NamedTuple):
    """Where a factor finds its rows in a BatchEvaluation or WindowEvaluation."""

    batch: "BatchEvaluation | WindowEvaluation"
    index: int


# --- image + depth ------------------------------------------------------------------------------------


def _camera_error(measurement: CameraMeasurement, camera: Camera, slot: _Slot | None, k: int,
                  this: gtsam.CustomFactor, values: gtsam.Values, H: list | None) -> np.ndarray:
    keys = this.keys()
    jacobian = H is not None
    root = values.atPoint3(keys[0])
    hit = None if slot is None else slot.batch.lookup("camera", slot.index, ((k, root),), jacobian, values=values)
    if hit is None:
        _, R = read_keyframe(values, keys)
        x, Jx = keyframe_state(root[None], R[None], values.atVector(keys[7]), jacobian)
        r, J = camera_residuals(measurement, camera, x, Jx)
        hit = (r[0], None if J is None else J[0])
    r, J = hit
    if jacobian:
        _fill(H, _split_state(J) + [J[:, LENGTH_COLS]], len(r))
    return r


def camera_factor(k: int, measurement: CameraMeasurement, camera: Camera, batch: BatchEvaluation | None = None
                  ) -> gtsam.CustomFactor:
    """All image and depth residuals of keyframe k in one factor on its root, rotations and L (21 rows).

    `measurement` holds keyframe k alone (CameraMeasurement.at(k)), or all keyframes with `batch`.
    """
    slot = None if batch is None else _Slot(batch, k)
    single = measurement if batch is None else batch.add_camera(k, measurement)
    return gtsam.CustomFactor(gtsam.noiseModel.Unit.Create(3 * N_JOINTS), keyframe_keys(k) + [LENGTHS_KEY],
                              partial(_camera_error, single, camera, slot, k))


# --- contact ------------------------------------------------------------------------------------------


class ContactMeasurement(NamedTuple):
    """A foot on the floor between two keyframes."""

    joint: int
    """FEET[0] (right) or FEET[1] (left)."""
    weight: float
    """sqrt(contact_weight P(contact)) / sigma_m."""
    huber_k: float
    roll_dt_s: float = 0.0
    """The pair's duration where its heel rolls and the roll velocity is estimated (the factor then has
    ROLL_KEY and predicts the roll's motion: contact_residuals), else 0."""


def _read_pair(values: gtsam.Values, keys, chain) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Roots (2, 3) and rotations (2, 6, 3, 3) (identity off the chain) of a contact factor's keys."""
    n = len(chain)
    root = np.array([values.atPoint3(keys[0]), values.atPoint3(keys[n + 1])])
    R = np.broadcast_to(np.eye(3), (2, N_LINKS, 3, 3)).copy()
    for i, link in enumerate(chain):
        R[0, link] = values.atRot3(keys[1 + i]).matrix()
        R[1, link] = values.atRot3(keys[n + 2 + i]).matrix()
    return root, R, values.atVector(keys[2 * n + 2])


def _contact_error(measurement: ContactMeasurement, slot: _Slot | None, k: int, this: gtsam.CustomFactor,
                   values: gtsam.Values, H: list | None) -> np.ndarray:
    keys = this.keys()
    chain = list(CHAINS[measurement.joint])
    jacobian = H is not None
    rolls = measurement.roll_dt_s > 0
    roll_m_s = values.atVector(ROLL_KEY) if rolls else None
    hit = None
    if slot is not None:
        roots = ((k, values.atPoint3(keys[0])), (k + 1, values.atPoint3(keys[len(chain) + 1])))
        hit = slot.batch.lookup("contact", slot.index, roots, jacobian, values=values,
                                roll=None if roll_m_s is None else tuple(roll_m_s.tolist()))
    if hit is None:
        root, R, lengths = _read_pair(values, keys, chain)
        x, Jx = keyframe_state(root, R, lengths, jacobian)
        joint = measurement.joint
        roll = RollMotion(np.array([measurement.roll_dt_s]), R[:1, joint - 1], roll_m_s) if rolls else None
        hit = tuple(None if a is None else a[0] for a in contact_residuals(
            np.array([joint]), np.array([measurement.weight]), measurement.huber_k, x[:1], x[1:],
            None if Jx is None else Jx[:1], None if Jx is None else Jx[1:], roll))
    e, J0, J1, J_roll = hit
    if jacobian:
        blocks = []
        for J in (J0, J1):
            blocks += _split_state(J, chain)
        _fill(H, blocks + [J0[:, LENGTH_COLS] + J1[:, LENGTH_COLS]] + ([J_roll] if rolls else []), 3)
    return e


def contact_factor(k: int, foot: int, probability: float, config: GraphConfig, batch: BatchEvaluation | None = None,
                   roll_dt_s: float = 0.0) -> gtsam.CustomFactor:
    """Foot `foot` (0 right, 1 left) stays put from keyframe k to k + 1: n^f_{k+1} - n^f_k = 0 (3 rows); in
    a heel roll with its velocity estimated (roll_dt_s > 0, the pair's duration) it moves as the roll does
    (contact_residuals).

    Information scales with the contact probability; keys: root and chain rotations of k, then of k + 1, L,
    and ROLL_KEY in a roll.
    """
    joint = FEET[foot]
    chain = CHAINS[joint]
    keys = ([root_key(k)] + [rot_key(k, i) for i in chain] + [root_key(k + 1)] + [rot_key(k + 1, i) for i in chain]
            + [LENGTHS_KEY] + ([ROLL_KEY] if roll_dt_s > 0 else []))
    weight = float(np.sqrt(config.contact_weight * probability) / config.contact_sigma_m)
    measurement = ContactMeasurement(joint, weight, robust_k(config), float(roll_dt_s))
    slot = None if batch is None else _Slot(batch, batch.add_contact(k, joint, weight, measurement.huber_k,
                                                                     measurement.roll_dt_s))
    return gtsam.CustomFactor(gtsam.noiseModel.Unit.Create(3), keys, partial(_contact_error, measurement, slot, k))


# --- Koopman ------------------------------------------------------------------------------------------


class KoopmanMeasurement(NamedTuple):
    """What the Koopman factor holds fixed while it is linearised: the prior, the activity, the weight."""

    prior: MotionPrior
    activity: int
    weight: float | np.ndarray
    """sqrt(koopman_weight) / sigma_m (koopman_weight): a scalar, or (7, 3) per joint coordinate."""
    huber_k: float
    steps: int = 1
    """Frame periods from keyframe k to k + 1 (records.frame_steps)."""


def _koopman_error(measurement: KoopmanMeasurement, slot: _Slot | None, k: int, this: gtsam.CustomFactor,
                   values: gtsam.Values, H: list | None) -> np.ndarray:
    keys = this.keys()
    jacobian = H is not None
    scale = float(values.atVector(keys[15])[0]) if len(keys) > 15 else None
    hit = None
    if slot is not None and slot.batch.activity is not None and slot.batch.activity[k] == measurement.activity:
        roots = ((k, values.atPoint3(keys[0])), (k + 1, values.atPoint3(keys[7])))
        hit = slot.batch.lookup("koopman", slot.index, roots, jacobian, scale, values)
    if hit is None:
        root0, R0 = read_keyframe(values, keys[0:7])
        root1, R1 = read_keyframe(values, keys[7:14])
        x, Jx = keyframe_state(np.array([root0, root1]), np.array([R0, R1]), values.atVector(keys[14]), jacobian)
        r, J0, J1, Js = koopman_residuals(measurement.prior, np.array([measurement.activity]), measurement.weight,
                                          measurement.huber_k, x[:1], x[1:], None if Jx is None else Jx[:1],
                                          None if Jx is None else Jx[1:], scale, np.array([measurement.steps]))
        hit = tuple(None if a is None else a[0] for a in (r, J0, J1, Js))
    r, J0, J1, Js = hit
    if jacobian:
        blocks = _split_state(J0) + _split_state(J1) + [J0[:, LENGTH_COLS] + J1[:, LENGTH_COLS]]
        _fill(H, blocks + ([] if scale is None else [Js]), len(r))
    return r


def koopman_factor(k: int, prior: MotionPrior, activity: int, config: GraphConfig,
                   batch: BatchEvaluation | None = None, steps: int = 1, previous_steps: int = 1
                   ) -> gtsam.CustomFactor:
    """The Koopman factor between keyframes k and k + 1 for a fixed activity a_k, `steps` frame periods apart
    (21 rows; 15 keys, and PROGRESSION_KEY with config.koopman_progression_sigma > 0).

    A prior of order 2 (fusion.prior.prior_order) gives the factor on keyframes k - 1, k, k + 1 instead
    (order2_residuals; k >= 1, `previous_steps` periods from k - 1 to k; 22 keys, no progression scale).
    """
    weight = koopman_weight(prior, config)
    measurement = KoopmanMeasurement(prior, int(activity), weight, robust_k(config), int(steps))
    if prior_order(prior) == 2:
        if k < 1:
            raise ValueError(f"koopman_factor: a prior of order 2 predicts keyframe k + 1 from k and k - 1; k = {k}")
        slot = None if batch is None else _Slot(batch, k - 1)
        if batch is not None:
            batch.add_koopman(k - 1, measurement, int(previous_steps))
        keys = keyframe_keys(k - 1) + keyframe_keys(k) + keyframe_keys(k + 1) + [LENGTHS_KEY]
        return gtsam.CustomFactor(gtsam.noiseModel.Unit.Create(3 * N_JOINTS), keys,
                                  partial(_order2_error, measurement, int(previous_steps), slot, k))
    slot = None if batch is None else _Slot(batch, k)
    if batch is not None:
        batch.add_koopman(k, measurement)
    keys = keyframe_keys(k) + keyframe_keys(k + 1) + [LENGTHS_KEY]
    return gtsam.CustomFactor(gtsam.noiseModel.Unit.Create(3 * N_JOINTS),
                              keys + ([PROGRESSION_KEY] if config.koopman_progression_sigma > 0 else []),
                              partial(_koopman_error, measurement, slot, k))


def _order2_error(measurement: KoopmanMeasurement, previous_steps: int, slot: _Slot | None, k: int,
                  this: gtsam.CustomFactor, values: gtsam.Values, H: list | None) -> np.ndarray:
    keys = this.keys()
    jacobian = H is not None
    hit = None
    if slot is not None and slot.batch.activity is not None and slot.batch.activity[k] == measurement.activity:
        roots = tuple((k - 1 + i, values.atPoint3(keys[7 * i])) for i in range(3))
        hit = slot.batch.lookup("koopman", slot.index, roots, jacobian, values=values)
    if hit is None:
        states = [read_keyframe(values, keys[7 * i:7 * i + 7]) for i in range(3)]
        x, Jx = keyframe_state(np.array([s[0] for s in states]), np.array([s[1] for s in states]),
                               values.atVector(keys[21]), jacobian)
        J3 = (None,) * 3 if Jx is None else (Jx[:1], Jx[1:2], Jx[2:])
        out = order2_residuals(measurement.prior, np.array([measurement.activity]), measurement.weight,
                               measurement.huber_k, x[:1], x[1:2], x[2:], *J3, np.array([measurement.steps]),
                               np.array([previous_steps]))
        hit = tuple(None if a is None else a[0] for a in out)
    r, Jp, J0, J1 = hit
    if jacobian:
        blocks = _split_state(Jp) + _split_state(J0) + _split_state(J1)
        _fill(H, blocks + [Jp[:, LENGTH_COLS] + J0[:, LENGTH_COLS] + J1[:, LENGTH_COLS]], len(r))
    return r


def roll_prior(sigma_m_s: float) -> gtsam.PriorFactorVector:
    """The roll velocity's prior: v = 0 give or take sigma (a weak one: the near rolls set it)."""
    return gtsam.PriorFactorVector(ROLL_KEY, np.zeros(2), gtsam.noiseModel.Isotropic.Sigma(2, float(sigma_m_s)))


def progression_prior(sigma: float) -> gtsam.PriorFactorVector:
    """The progression scale's prior: s = 1 (the Koopman map's own pace) give or take sigma."""
    return gtsam.PriorFactorVector(PROGRESSION_KEY, np.ones(1), gtsam.noiseModel.Isotropic.Sigma(1, float(sigma)))


# --- IMU ----------------------------------------------------------------------------------------------


def imu_factor(k: int, link: int, delta_R_link: np.ndarray, sigma_rad: float, huber_k: float
               ) -> gtsam.BetweenFactorRot3:
    """R_k^T R_{k+1} of `link` equals the gyro's rotation in the link frame (native BetweenFactorRot3)."""
    return gtsam.BetweenFactorRot3(rot_key(k, link), rot_key(k + 1, link), gtsam.Rot3(np.asarray(delta_R_link)),
                                   _noise(sigma_rad, 3, huber_k))


TRUNK_LINKS = (LINK_NAMES.index("r_pelvis"), LINK_NAMES.index("l_pelvis"))
"""The links from the sternum to the hips: no IMU is on them."""
TRUNK_ACTIVITIES = (ACTIVITIES.index("walking"), ACTIVITIES.index("standing"))
"""The activities in which the trunk's orientation changes slowly (not sitting down or standing up,
where it flexes by ~40 deg in under a second)."""


def trunk_factors(k: int, dt_s: float, activity: int, config: GraphConfig) -> list:
    """R_k^T R_{k+1} of each trunk link is about the identity when keyframe k is walking or standing
    (native BetweenFactorRot3; none otherwise, or with trunk_tilt_rate_rad_s = 0).

    The sigmas, in the link's frame (z along the link, near vertical), are dt_s times
    trunk_tilt_rate_rad_s for its two tilts and trunk_twist_rate_rad_s for the turn about it. Without
    an IMU on the trunk and, far from the camera, without depth, nothing else holds the trunk's lean
    towards or away from the camera, which the image does not show."""
    if activity not in TRUNK_ACTIVITIES or config.trunk_tilt_rate_rad_s <= 0:
        return []
    sigmas = float(dt_s) * np.array([config.trunk_tilt_rate_rad_s, config.trunk_tilt_rate_rad_s,
                                     config.trunk_twist_rate_rad_s])
    noise = _noise(sigmas, 3, robust_k(config))
    return [gtsam.BetweenFactorRot3(rot_key(k, link), rot_key(k + 1, link), gtsam.Rot3(), noise)
            for link in TRUNK_LINKS]


def finite_samples(stream: ImuStream) -> ImuStream:
    """The stream without its samples that hold NaN (perception keeps an IMU gap as NaN samples on its
    uniform clock): the gap then shows as two samples far apart, which the readers below treat as missing."""
    keep = np.all(np.isfinite(stream.gyro_rad_s), axis=1) & np.all(np.isfinite(stream.acc_m_s2), axis=1)
    if keep.all():
        return stream
    return ImuStream(stream.sensor, np.asarray(stream.t_s)[keep], np.asarray(stream.gyro_rad_s)[keep],
                     np.asarray(stream.acc_m_s2)[keep])


def integrate_gyro(stream: ImuStream, t_s: np.ndarray, bias_rad_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Sensor-frame rotations between consecutive keyframes (K-1, 3, 3) and which are covered (K-1,) bool.

    Zero-order hold: sample i's rate (minus the bias) acts on [t_i, t_{i+1}); the rotation over
    [t_k, t_{k+1}] is the ordered product of Exp((w_i - b) dt_i) over the overlapping pieces. An
    interval is covered when it lies inside the stream and no sample gap inside it exceeds twice the
    median sample period; NaN samples are missing ones (`finite_samples`). Uncovered intervals hold
    the identity.
    """
    stream = finite_samples(stream)
    t = np.asarray(stream.t_s, dtype=float)
    delta = np.broadcast_to(np.eye(3), (max(len(t_s) - 1, 0), 3, 3)).copy()
    if len(t) < 2:
        return delta, np.zeros(len(delta), bool)
    w = np.asarray(stream.gyro_rad_s, dtype=float) - np.asarray(bias_rad_s, dtype=float)
    period = float(np.median(np.diff(t)))
    ends = np.append(t[1:], t[-1] + period)
    a, b = np.asarray(t_s[:-1], dtype=float), np.asarray(t_s[1:], dtype=float)
    first = np.clip(np.searchsorted(t, a, side="right") - 1, 0, len(t) - 1)
    stop = np.searchsorted(t, b, side="left")
    n = stop - first
    gap = np.zeros(len(a), bool)
    for m in range(int(n.max(initial=0))):
        i = np.minimum(first + m, len(t) - 1)
        live = m < n
        d = np.clip(np.minimum(b, ends[i]) - np.maximum(a, t[i]), 0.0, None) * live
        gap |= live & (ends[i] - t[i] > 2.0 * period)
        delta = delta @ so3_exp(w[i] * d[:, None])
    covered = (a >= t[0]) & (b <= ends[-1]) & ~gap & (n > 0)
    delta[~covered] = np.eye(3)
    return delta, covered


def gyro_bias_from_still(stream: ImuStream, window_s: float, max_std_rad_s: float) -> np.ndarray | None:
    """Mean gyro (3,) over the still windows, or None if there are none.

    A window is still when the RMS deviation of its rates (all axes) stays below max_std_rad_s and
    below 1.5 x the quietest window's (the noise floor): standing sway moves a leg segment by a net
    degree or so, which would otherwise pass for a bias of ~1 deg/s. NaN samples are left out.
    """
    stream = finite_samples(stream)
    if len(stream.t_s) == 0:
        return None
    t = np.asarray(stream.t_s, dtype=float)
    w = np.asarray(stream.gyro_rad_s, dtype=float)
    index = np.floor((t - t[0]) / window_s).astype(int)
    n_windows = index[-1] + 1
    count = np.bincount(index, minlength=n_windows)
    sums = np.stack([np.bincount(index, w[:, a], n_windows) for a in range(3)], axis=1)
    squares = np.stack([np.bincount(index, w[:, a] ** 2, n_windows) for a in range(3)], axis=1)
    mean = sums / np.maximum(count, 1)[:, None]
    std = np.sqrt(np.clip((squares / np.maximum(count, 1)[:, None] - mean**2).mean(axis=1), 0.0, None))
    full = count >= 5
    if not full.any():
        return None
    still = full & (std < min(max_std_rad_s, 1.5 * std[full].min()))
    if not still.any():
        return None
    return sums[still].sum(axis=0) / count[still].sum()


def keyframe_gravity(stream: ImuStream, t_s: np.ndarray, quiet_acc_m_s2: float, quiet_gyro_rad_s: float,
                     period_s: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Gravity direction in the sensor frame at each keyframe (K, 3) and where it is trustworthy (K,) bool.

    The accelerometer (mean over the keyframe interval around t_k) reads +g up at rest; a keyframe is
    quiet when that mean's magnitude is within quiet_acc_m_s2 of g and the mean rate below
    quiet_gyro_rad_s (little linear or centripetal acceleration). NaN samples are left out; a keyframe
    with no sample around it is not quiet. The keyframe interval is period_s (default: the median of t_s's).
    """
    stream = finite_samples(stream)
    t = np.asarray(stream.t_s, dtype=float)
    if period_s is not None:
        half = 0.5 * float(period_s)
    else:
        half = 0.5 * float(np.median(np.diff(t_s))) if len(t_s) > 1 else 0.02
    first = np.searchsorted(t, t_s - half, side="left")
    stop = np.searchsorted(t, t_s + half, side="right")
    acc_sum = np.vstack([np.zeros(3), np.cumsum(stream.acc_m_s2, axis=0)])
    gyro_sum = np.vstack([np.zeros(3), np.cumsum(stream.gyro_rad_s, axis=0)])
    n = np.maximum(stop - first, 1)[:, None]
    acc = (acc_sum[stop] - acc_sum[first]) / n
    gyro = (gyro_sum[stop] - gyro_sum[first]) / n
    norm = np.linalg.norm(acc, axis=1)
    quiet = ((stop - first) > 0) & (np.abs(norm - GRAVITY_M_S2) < quiet_acc_m_s2)
    quiet &= np.linalg.norm(gyro, axis=1) < quiet_gyro_rad_s
    return acc / np.maximum(norm, 1e-9)[:, None], quiet


def keyframe_specific_force(stream: ImuStream, t_s: np.ndarray, bias_rad_s: np.ndarray, half_window_s: float
                            ) -> tuple[np.ndarray, np.ndarray]:
    """Specific force in the sensor frame at each keyframe (K, 3), moving or not, and where it is defined (K,).

    The mean of the accelerometer over [t_k - H, t_k + H] with triangle weights 1 - |t - t_k| / H, each
    sample turned into the sensor's frame at t_k by the gyro chain (bias removed). The triangle is the
    kernel of the second difference (p(t + H) - 2 p(t) + p(t - H)) / H^2, so this is what that difference
    of the sensor's positions gives, plus g, seen in the sensor frame. Defined where the window lies
    inside the stream (to TIME_TOLERANCE_S) and overlaps no gap (a step over twice the median sample period;
    NaN samples are missing ones, `finite_samples`).
    """
    stream = finite_samples(stream)
    t = np.asarray(stream.t_s, dtype=float)
    t_s = np.asarray(t_s, dtype=float)
    force = np.full((len(t_s), 3), np.nan)
    if len(t) < 2 or half_window_s <= 0:
        return force, np.zeros(len(t_s), bool)
    w = np.asarray(stream.gyro_rad_s, dtype=float) - np.asarray(bias_rad_s, dtype=float)
    dt = np.diff(t)
    steps = so3_exp(w[:-1] * dt[:, None])
    Q = np.empty((len(t), 3, 3))  # each sample's frame in the first sample's
    Q[0] = np.eye(3)
    for i, step in enumerate(steps):
        Q[i + 1] = Q[i] @ step
    f_first = np.einsum("nij,nj->ni", Q, np.asarray(stream.acc_m_s2, dtype=float))
    first = np.searchsorted(t, t_s - half_window_s, side="left")
    stop = np.searchsorted(t, t_s + half_window_s, side="right")
    total, weight = np.zeros((len(t_s), 3)), np.zeros(len(t_s))
    for m in range(int(np.max(stop - first, initial=0))):
        i = np.minimum(first + m, len(t) - 1)
        wm = np.where(m < stop - first, np.clip(1.0 - np.abs(t[i] - t_s) / half_window_s, 0.0, None), 0.0)
        total += wm[:, None] * f_first[i]
        weight += wm
    ok = (t_s - half_window_s >= t[0] - TIME_TOLERANCE_S) & (t_s + half_window_s <= t[-1] + TIME_TOLERANCE_S)
    ok &= weight > 0
    for i in np.flatnonzero(dt > 2.0 * np.median(dt)):  # a gap: no window that overlaps it
        ok &= (t_s + half_window_s <= t[i]) | (t_s - half_window_s >= t[i + 1])
    nearest = np.clip(np.searchsorted(t, t_s), 0, len(t) - 1)
    force[ok] = np.einsum("kji,kj->ki", Q[nearest[ok]], total[ok] / weight[ok, None])
    return force, ok


def link_specific_force(t_s: np.ndarray, point_m: np.ndarray, R_world_link: np.ndarray, half_window_s: float
                        ) -> tuple[np.ndarray, np.ndarray]:
    """The specific force a sensor at point_m (K, 3) on a link rotating as R_world_link (K, 3, 3) feels, in the
    link frame (K, 3), from the second difference of its positions over +-half_window_s (the kernel of
    `keyframe_specific_force`), and where it is defined (K,): the window inside t_s, the points finite."""
    t_s = np.asarray(t_s, dtype=float)
    p = np.asarray(point_m, dtype=float)
    seen = np.all(np.isfinite(p), axis=1)
    ok = seen & (t_s - half_window_s >= t_s[0] - TIME_TOLERANCE_S) & (t_s + half_window_s <= t_s[-1] + TIME_TOLERANCE_S)
    force = np.full((len(t_s), 3), np.nan)
    if half_window_s <= 0 or not ok.any():
        return force, np.zeros(len(t_s), bool)
    at = [np.stack([np.interp(t_s + d, t_s[seen], p[seen, c]) for c in range(3)], axis=1)
          for d in (-half_window_s, half_window_s)]
    acc = (at[0] - 2.0 * p + at[1]) / half_window_s**2
    acc[:, 2] += GRAVITY_M_S2
    force[ok] = np.einsum("kji,kj->ki", np.asarray(R_world_link, dtype=float)[ok], acc[ok])
    return force, ok


def _wahba(sets: list[tuple[np.ndarray, np.ndarray, np.ndarray]]) -> np.ndarray:
    """X in SO(3) minimising sum_sets sum_i w_i |b_i - X a_i|^2 / sum_i w_i |a_i|^2, by SVD (Kabsch)."""
    B = np.zeros((3, 3))
    for b, a, w in sets:
        if len(a):
            B += (w[:, None] * b).T @ a / max(np.sum(w * np.sum(a * a, axis=1)), 1e-300)
    U, _, Vt = np.linalg.svd(B)
    return U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt


def calibrate_mounting(delta_R_sensor: np.ndarray, delta_R_link: np.ndarray, pair_weight: np.ndarray | None = None,
                       gravity_sensor: np.ndarray | None = None, gravity_link: np.ndarray | None = None,
                       gravity_weight: np.ndarray | None = None, min_angle_rad: float = 0.05,
                       iterations: int = 8) -> tuple[np.ndarray, float, int]:
    """R_link_sensor X (3, 3) from rotation pairs, delta_R_link = X delta_R_sensor X^T (hand-eye, AX = XB),
    and optionally from gravity directions, g_link = X g_sensor.

    Log is equivariant, Log(X A X^T) = X Log(A), so the rotation axes obey a_link = X a_sensor: with
    the gravity directions a weighted Wahba problem (each set normalised to equal total weight),
    solved by SVD and re-weighted (Huber at 1.5 x the median residual of each set) against outliers
    of the vision rotations. Gravity matters: walking rotates a leg segment about one axis, which
    leaves X about that axis nearly unobserved by the rotations alone. Pairs with either rotation
    below min_angle_rad are skipped. Returns X, the RMS axis residual (rad) and the number of pairs
    used; raises ValueError with fewer than 3 pairs and no gravity directions. Pairs holding NaN
    (an IMU gap) are skipped.
    """
    delta_R_sensor, delta_R_link = np.asarray(delta_R_sensor, dtype=float), np.asarray(delta_R_link, dtype=float)
    finite = np.all(np.isfinite(delta_R_sensor), axis=(1, 2)) & np.all(np.isfinite(delta_R_link), axis=(1, 2))
    a_s = np.zeros((len(finite), 3))
    a_l = np.zeros((len(finite), 3))
    a_s[finite], a_l[finite] = so3_log(delta_R_sensor[finite]), so3_log(delta_R_link[finite])
    ok = finite & (np.linalg.norm(a_s, axis=1) > min_angle_rad) & (np.linalg.norm(a_l, axis=1) > min_angle_rad)
    w_pair = np.ones(len(a_s)) if pair_weight is None else np.asarray(pair_weight, dtype=float)
    ok &= np.isfinite(w_pair) & (w_pair > 0)
    a_s, a_l, w_pair = a_s[ok], a_l[ok], w_pair[ok]
    if gravity_sensor is None or gravity_link is None or len(gravity_sensor) == 0:
        g_s = g_l = np.zeros((0, 3))
        w_grav = np.zeros(0)
    else:
        g_s, g_l = np.asarray(gravity_sensor, dtype=float), np.asarray(gravity_link, dtype=float)
        w_grav = np.ones(len(g_s)) if gravity_weight is None else np.asarray(gravity_weight, dtype=float)
    if len(a_s) < 3 and len(g_s) == 0:
        raise ValueError(f"calibrate_mounting: {len(a_s)} rotation pairs above {min_angle_rad} rad; need 3")
    robust_pair, robust_grav = np.ones(len(a_s)), np.ones(len(g_s))
    X = np.eye(3)
    for _ in range(iterations):
        X = _wahba([(a_l, a_s, w_pair * robust_pair), (g_l, g_s, w_grav * robust_grav)])
        for b, a, robust in ((a_l, a_s, robust_pair), (g_l, g_s, robust_grav)):
            if len(a):
                residual = np.linalg.norm(b - a @ X.T, axis=1)
                c = 1.5 * max(np.median(residual), 1e-9)
                robust[:] = np.minimum(1.0, c / np.maximum(residual, 1e-12))
    residual = np.linalg.norm(a_l - a_s @ X.T, axis=1)
    rms = float(np.sqrt(np.mean(residual**2))) if len(residual) else float("nan")
    return X, rms, int(len(a_s))


@dataclass(frozen=True)
class ImuCalibration(_Frozen):
    """What the graph uses of one IMU: its calibration and its between-keyframe link rotations."""

    sensor: str
    link: int
    R_link_sensor: np.ndarray
    """(3, 3) given, or calibrated against the initial guess."""
    gyro_bias_rad_s: np.ndarray
    """(3,) subtracted before integration (given, from still periods, or zero)."""
    mounting_calibrated: bool
    bias_source: str
    """'given', 'still' or 'none'."""
    delta_R_link: np.ndarray
    """(K-1, 3, 3) R_link_sensor delta_R_sensor R_link_sensor^T between keyframes k and k + 1."""
    covered: np.ndarray
    """(K-1,) bool: the stream covers the interval."""
    sigma_rad: np.ndarray
    """(K-1,) between-rotation sigma: sqrt(imu_sigma_rad^2 + density^2 dt + (imu_rotation_sigma_fraction angle)^2)."""
    residual_rad: float
    """RMS axis residual of the mounting calibration (NaN when the rotation was given)."""


def calibrate_imu(imu: ImuInput, t_s: np.ndarray, R_world_link: np.ndarray, config: GraphConfig,
                  direction_sigma_rad: np.ndarray | None = None, point_m: np.ndarray | None = None) -> ImuCalibration:
    """Gyro bias and sensor-to-segment rotation of one IMU from the recording, then its link rotations.

    R_world_link (K, 6, 3, 3) is the initial guess (the EKF's) and direction_sigma_rad (K,) the
    uncertainty of its link direction per keyframe (weights; uniform when None). The mounting is the
    Wahba fit of `calibrate_mounting` on keyframe pairs calibration_pair_step apart and on the
    gravity direction at quiet keyframes (R^T e_z against the accelerometer). With fewer than
    calibration_min_quiet_keyframes quiet ones (a recording that starts and ends walking), the
    specific force at every keyframe takes their place: the accelerometer's (`keyframe_specific_force`)
    against the guess's at point_m (K, 3), the sensor's position on the link (`link_specific_force`).
    Walking turns a leg segment about one axis, so without a direction of gravity the mounting about
    that axis is a guess (a replayed CMU walk: 10-70 deg off).
    """
    if imu.gyro_bias_rad_s is not None:
        bias, source = np.asarray(imu.gyro_bias_rad_s, dtype=float), "given"
    else:
        still = gyro_bias_from_still(imu.stream, config.bias_still_window_s, config.bias_still_gyro_std_rad_s)
        bias, source = (np.zeros(3), "none") if still is None else (still, "still")
        if still is None:
            log.info("IMU %s: no still period for a gyro bias; using zero", imu.stream.sensor)
    delta_s, covered = integrate_gyro(imu.stream, t_s, bias)
    residual = float("nan")
    if imu.R_link_sensor is not None:
        X = np.asarray(imu.R_link_sensor, dtype=float)
    else:
        m = max(int(config.calibration_pair_step), 1)
        R = np.asarray(R_world_link[:, imu.link], dtype=float)
        K = len(t_s)
        var = np.ones(K) if direction_sigma_rad is None else np.asarray(direction_sigma_rad, dtype=float) ** 2
        starts = np.arange(0, max(K - m, 0))
        chained = np.broadcast_to(np.eye(3), (len(starts), 3, 3)).copy()
        ok = np.ones(len(starts), bool)
        for i in range(m):
            chained = chained @ delta_s[starts + i]
            ok &= covered[starts + i]
        delta_l = np.swapaxes(R[starts], -1, -2) @ R[starts + m]
        g_s, quiet = keyframe_gravity(imu.stream, t_s, config.calibration_quiet_acc_m_s2,
                                      config.calibration_quiet_gyro_rad_s)
        g_l = R[:, 2, :]
        window = config.calibration_force_window_s
        if quiet.sum() < config.calibration_min_quiet_keyframes and point_m is not None and window > 0:
            f_s, seen_s = keyframe_specific_force(imu.stream, t_s, bias, window)
            f_l, seen_l = link_specific_force(t_s, point_m, R, window)
            quiet = seen_s & seen_l
            g_s, g_l = (f / np.maximum(np.linalg.norm(f, axis=1, keepdims=True), 1e-9) for f in (f_s, f_l))
            log.debug("IMU %s: %d keyframes' specific force in place of gravity", imu.stream.sensor, int(quiet.sum()))
        X, residual, used = calibrate_mounting(
            chained[ok], delta_l[ok], 1.0 / (var[starts] + var[starts + m])[ok], g_s[quiet], g_l[quiet],
            1.0 / var[quiet], config.calibration_min_angle_rad)
        log.debug("IMU %s: mounting calibrated on %d pairs and %d quiet keyframes, RMS residual %.4f rad",
                  imu.stream.sensor, used, int(quiet.sum()), residual)
    delta_l = X @ delta_s @ X.T
    dt = np.diff(t_s)
    angle = np.linalg.norm(so3_log(delta_s), axis=-1)
    sigma = np.sqrt(config.imu_sigma_rad**2 + config.gyro_noise_density_rad_s_rt_hz**2 * dt
                    + (config.imu_rotation_sigma_fraction * angle) ** 2)
    return ImuCalibration(imu.stream.sensor, imu.link, X, bias, imu.R_link_sensor is None, source, delta_l, covered,
                          sigma, residual)


# --- weak priors --------------------------------------------------------------------------------------


def length_prior(lengths_m: np.ndarray, sigma_m: float) -> gtsam.PriorFactorVector:
    """Weak prior of the link lengths L (6,) on a guess."""
    return gtsam.PriorFactorVector(LENGTHS_KEY, np.asarray(lengths_m, dtype=float),
                                   gtsam.noiseModel.Isotropic.Sigma(N_LINKS, float(sigma_m)))


def keyframe_prior(k: int, root_m: np.ndarray, R_world_link: np.ndarray, root_sigma_m: float,
                   rotation_sigma_rad: float) -> list:
    """Weak priors of keyframe k's root (PriorFactorPoint3) and rotations (PriorFactorRot3) on a guess."""
    factors = [gtsam.PriorFactorPoint3(root_key(k), np.asarray(root_m, dtype=float),
                                       gtsam.noiseModel.Isotropic.Sigma(3, float(root_sigma_m)))]
    factors += rotation_anchor(k, R_world_link, rotation_sigma_rad)
    return factors


def rotation_anchor(k: int, R_world_link: np.ndarray, sigma_rad: float, links=None,
                    tilt_sigma_rad: float | None = None) -> list:
    """Weak PriorFactorRot3 on keyframe k's link rotations (6, 3, 3) (all, or `links`): fixes the unseen twists.

    The prior's error is Log(R_guess^T R) in the link frame, whose z axis is the link: sigma_rad applies to
    the twist about it and tilt_sigma_rad (default sigma_rad) to the two tilts of the link's direction.
    """
    links = range(N_LINKS) if links is None else links
    tilt = float(sigma_rad if tilt_sigma_rad is None else tilt_sigma_rad)
    noise = gtsam.noiseModel.Diagonal.Sigmas(np.array([tilt, tilt, float(sigma_rad)]))
    return [gtsam.PriorFactorRot3(rot_key(k, i), gtsam.Rot3(np.asarray(R_world_link[i])), noise) for i in links]


def insert_keyframe(values: gtsam.Values, k: int, root_m: np.ndarray, R_world_link: np.ndarray) -> None:
    """Insert keyframe k's root (3,) and rotations (6, 3, 3) into values."""
    values.insert(root_key(k), np.asarray(root_m, dtype=float))
    for i in range(N_LINKS):
        values.insert(rot_key(k, i), gtsam.Rot3(np.asarray(R_world_link[i], dtype=float)))
