"""Kinematics and measurement Jacobians shared by the EKF and the factors (paper, sections II-A and IV-D).

A keyframe's tangent is the 27-vector [d n0 (3), w^0 .. w^5 (6 x 3), d l (6)]: root, the right
perturbations R <- R Exp(w) of the six link rotations (gtsam's Rot3 retract), and the shared lengths.
`state_jacobian` gives d vec(x) / d tangent for the joint vector x = [n^0 .. n^6] (row-major (7, 3)),
from which every factor's Jacobians follow by the chain rule.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np
from scipy.spatial.transform import Rotation
from scipy.special import gammainc, gammaincinv

from pipeline.core.records import CameraIntrinsics, CameraPose
from pipeline.core.skeleton import CHAIN_MASK, N_JOINTS, N_LINKS

TANGENT_DIM = 3 + 3 * N_LINKS + N_LINKS
"""27: root, six rotations, six lengths."""
ROOT_COLS = slice(0, 3)
LENGTH_COLS = slice(3 + 3 * N_LINKS, TANGENT_DIM)


def rotation_cols(link: int) -> slice:
    """Columns of link `link`'s rotation perturbation in the 27-vector tangent."""
    return slice(3 + 3 * link, 6 + 3 * link)




def keyframe_joints(root_m: np.ndarray, R_world_link: np.ndarray, lengths_m: np.ndarray) -> np.ndarray:
    """Joints (7, 3) of one keyframe: root (3,), rotations (6, 3, 3), lengths (6,); paper eq. (ori_integr_unravel)."""
    return root_m + CHAIN_MASK @ (lengths_m[:, None] * R_world_link[:, :, 2])


def state_jacobian(R_world_link: np.ndarray, lengths_m: np.ndarray) -> np.ndarray:
    """d vec(x) / d [n0, w, l] (21, 27) of one keyframe, or (K, 21, 27) for rotations (K, 6, 3, 3).

    Paper eqs. (derivatives-joint-R) and (jac-links): d n^j / d w^{pq} = l^{pq} [-R e2, R e1, 0] and
    d n^j / d l^{pq} = R e3 for the links (p, q) on the chain of j; d n^j / d n^0 = I.
    """
    R = np.asarray(R_world_link, dtype=float)
    lead = R.shape[:-3]
    lengths = np.asarray(lengths_m, dtype=float)
    per_link = (R @ _SKEW_E3) * lengths[..., :, None, None]  # (..., 6, 3, 3) = l [-R e2, R e1, 0]
    rot = np.swapaxes(per_link, -3, -2).reshape(lead + (1, 3, 3 * N_LINKS)) * _CHAIN_ROT  # (..., 7, 3, 18)
    length = np.swapaxes(R[..., :, 2], -2, -1)[..., None, :, :] * _CHAIN_LEN  # (..., 7, 3, 6)
    root = np.broadcast_to(_ROOT_BLOCK3, lead + (N_JOINTS, 3, 3))
    return np.concatenate([root, rot, length], axis=-1).reshape(lead + (3 * N_JOINTS, TANGENT_DIM))


_SKEW_E3 = np.array([[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 0.0]])
"""R @ this = [-R e2, R e1, 0]: the right-perturbation derivative of R e3."""
_CHAIN_ROT = np.repeat(CHAIN_MASK, 3, axis=1)[:, None, :]  # (7, 1, 18)
_CHAIN_LEN = CHAIN_MASK[:, None, :]  # (7, 1, 6)
_ROOT_BLOCK3 = np.broadcast_to(np.eye(3), (N_JOINTS, 3, 3))


def camera_measurement(p_world_m: np.ndarray, intrinsics: CameraIntrinsics, pose: CameraPose
                       ) -> tuple[np.ndarray, np.ndarray]:
    """Pinhole (u, v, z) of world points (..., 3) and its Jacobian d(u, v, z) / d p_world (..., 3, 3).

    p_c = R_wc^T (p - t_wc); u = fx x / z + cx, v = fy y / z + cy; z is the depth along the optical
    axis. Points with z <= 0 give non-finite values: callers mask them first.
    """
    R_cw = pose.R_world_camera.T
    p_c = (np.asarray(p_world_m, dtype=float) - pose.t_world_camera_m) @ pose.R_world_camera
    x, y, z = p_c[..., 0], p_c[..., 1], p_c[..., 2]
    inv_z = 1.0 / z
    h = np.stack([intrinsics.fx_px * x * inv_z + intrinsics.cx_px,
                  intrinsics.fy_px * y * inv_z + intrinsics.cy_px, z], axis=-1)
    d_pc = np.zeros(p_c.shape + (3,))
    d_pc[..., 0, 0] = intrinsics.fx_px * inv_z
    d_pc[..., 0, 2] = -intrinsics.fx_px * x * inv_z**2
    d_pc[..., 1, 1] = intrinsics.fy_px * inv_z
    d_pc[..., 1, 2] = -intrinsics.fy_px * y * inv_z**2
    d_pc[..., 2, 2] = 1.0
    return h, d_pc @ R_cw


def so3_exp(w: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) of rotation vectors (..., 3)."""
    w = np.asarray(w, dtype=float)
    return Rotation.from_rotvec(w.reshape(-1, 3)).as_matrix().reshape(w.shape[:-1] + (3, 3))


def so3_log(R: np.ndarray) -> np.ndarray:
    """Rotation vectors (..., 3) of rotation matrices (..., 3, 3)."""
    R = np.asarray(R, dtype=float)
    return Rotation.from_matrix(R.reshape(-1, 3, 3)).as_rotvec().reshape(R.shape[:-2] + (3,))


@lru_cache(maxsize=64)
def block_threshold(k: float, dim: int) -> float:
    """The Huber threshold for the norm of a whitened d-block with the tail probability k has for one
    coordinate: sqrt(chi2_d^-1(chi2_1(k^2))) (1.345 -> 1.86 for pixel pairs, 2.22 for 3-D residuals).
    Without it most Gaussian pixel pairs and joint residuals would fall in the linear tail."""
    if k <= 0 or dim == 1:
        return float(k)
    return float(np.sqrt(chi2_ppf(chi2_cdf(k * k, 1), dim)))


def chi2_cdf(x: float, dof: int) -> float:
    """The chi-square distribution function (scipy.stats.chi2.cdf, without scipy.stats: its import costs
    ~0.35 s of every run)."""
    return float(gammainc(dof / 2.0, x / 2.0))


def chi2_ppf(q: float, dof: int) -> float:
    """The chi-square quantile function (scipy.stats.chi2.ppf, without scipy.stats)."""
    return float(2.0 * gammaincinv(dof / 2.0, q))


def huber_residual(e: np.ndarray, k: float, lazy: bool = False) -> tuple[np.ndarray, np.ndarray | None]:
    """Square-root Huber residual of whitened blocks e (..., d) and its Jacobian d r / d e (..., d, d).

    r = e g(s), s = |e|, with g = 1 for s <= k_d and g = sqrt(2 k_d s - k_d^2) / s beyond, so that
    |r|^2 / 2 = rho_Huber(s) exactly; the Jacobian is g I + g'(s) e e^T / s (continuous at s = k_d).
    k is the scalar threshold and k_d = block_threshold(k, d). Used inside factors that group several
    measurements, where a per-block robust loss cannot be a gtsam noise model (gtsam's Robust weighs
    a factor's whole error vector at once). With `lazy`, J is None when every block is an inlier
    (J = I), which spares callers a multiplication by the identity.
    """
    e = np.asarray(e, dtype=float)
    d = e.shape[-1]
    k = block_threshold(float(k), d)
    s = np.sqrt(np.sum(e * e, axis=-1))
    if k <= 0 or not np.any(s > k):
        return e, (None if lazy else np.broadcast_to(np.eye(d), e.shape + (d,)).copy())
    eye = np.eye(d)
    out = s > k
    s_safe = np.where(out, s, 1.0)
    root = np.sqrt(np.where(out, 2.0 * k * s_safe - k * k, 1.0))
    g = np.where(out, root / s_safe, 1.0)
    dg = np.where(out, (k / root) / s_safe - root / s_safe**2, 0.0)  # g'(s)
    J = g[..., None, None] * eye + (dg / s_safe)[..., None, None] * e[..., :, None] * e[..., None, :]
    return e * g[..., None], J
