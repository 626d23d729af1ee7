"""The Koopman prior (paper, section III): EDMD with a univariate Fourier basis, one matrix per activity.

A skeleton x_k (7, 3) is normalised (paper eq. n-map): N(x) = ((x - n^3_k) - c_min) / (c_max - c_min),
centred on its own right foot n^3_k and scaled with the training set's scalars c_min, c_max. The
coordinates x, y, z are decoupled: each is a 7-vector xbar_i that goes through the same matrix K_a.
Observables (Remark "Predicting x"):

    Psi(xbar_i) = [xbar_i, cos(pi c_m^T xbar_i) for c_m in {0, 1}^7]  in R^135,

with c_m the bits of m = 0..127 (c_m[j] = (m >> j) & 1, stored with the model as `frequencies`). K_a is
the ridge least-squares solution of Psi(N(x_{k+1})) ~ K_a Psi(N(x_k)) over the training pairs of
activity a (both frames normalised with the right foot of x_k). The prediction is

    xhat_{k+1} = N^-1(K_a^[7] Psi(N(x_k)))  with N^-1(xbar) = (c_max - c_min) xbar + c_min + n^3_k,

and its Jacobian with respect to x_k (paper eq. jacobian-wrt-general, with dN/dX carrying the centring
on x_k's own right foot) is, per coordinate i, D_i = J_i (I - 1 e_3^T) + 1 e_3^T, where
J_i = K_a^[7] dPsi/dxbar (xbar_i); the scale (c_max - c_min) cancels. The 21-vector orders joints first:
x.reshape(21) of a (7, 3) skeleton, [n^0_x, n^0_y, n^0_z, n^1_x, ...].

This is the `paper` form (KoopmanTrainingConfig.form). The `body` form (BodyKoopmanPrior, order 2:
it reads x_k and x_{k-1}) predicts in a body frame a residual over a (damped) constant-velocity step; see
its docstring.
An artifact's header names its form (absent: paper); `load_koopman` reads either.

`KoopmanPrior` is plain numpy (this module imports numpy, learning.artifacts and pipeline base modules
only; no torch, scipy or simulator): fusion gets it through the prior protocol (fusion.prior.MotionPrior).
Its .npz holds `K` (5, 135, 135), `fitted` (5,), `c_min`, `c_max`, `frequencies` (128, 7) and a header
(learning/artifacts.py), all plain arrays.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING, Protocol, Sequence

import numpy as np

from learning.artifacts import load_artifact, save_artifact
from pipeline.core.records import ACTIVITIES
from pipeline.core.skeleton import CENTRE_JOINT, N_JOINTS, skeleton_hash

if TYPE_CHECKING:
    from learning.datasets import KeyframeSequence, KoopmanPairs, KoopmanTriples
    from pipeline.core.config import KoopmanTrainingConfig

log = logging.getLogger(__name__)

KIND = "koopman"
VERSION = 1
"""Format version of koopman artifacts; bump when the file layout or the model's meaning changes."""
FREQUENCIES = ((np.arange(2**N_JOINTS)[:, None] >> np.arange(N_JOINTS)[None, :]) & 1).astype(np.int8)
"""(128, 7) the Fourier frequencies c_m in {0, 1}^7, row m holding the bits of m."""
N_OBSERVABLES = N_JOINTS + len(FREQUENCIES)
"""135: the identity (7) and the order-1 Fourier basis (128)."""
_CHUNK_ROWS = 65536


def observables(xbar: np.ndarray) -> np.ndarray:
    """Psi of normalised 7-vectors: (..., 7) -> (..., 135), identity first.

    cos(pi c_m^T xbar) for all m is built by angle addition, one joint at a time: appending joint j
    doubles the list (bit j of m). Computed in place, observables along the first axis, it is several
    times faster than 128 cosines and exact to rounding.
    """
    xbar = np.asarray(xbar, dtype=float)
    flat = xbar.reshape(-1, N_JOINTS).T  # (7, R)
    out = np.empty((N_OBSERVABLES, flat.shape[1]))
    out[:N_JOINTS] = flat
    cos, sin = out[N_JOINTS:], np.empty((len(FREQUENCIES), flat.shape[1]))
    cos[0], sin[0] = 1.0, 0.0
    cos_j, sin_j = np.cos(np.pi * flat), np.sin(np.pi * flat)
    scratch = np.empty((len(FREQUENCIES) // 2, flat.shape[1]))
    for j in range(N_JOINTS):
        n = 1 << j
        low, high, tmp = slice(0, n), slice(n, 2 * n), scratch[:n]
        np.multiply(cos[low], cos_j[j], out=cos[high])  # cos(a + b) = cos a cos b - sin a sin b
        cos[high] -= np.multiply(sin[low], sin_j[j], out=tmp)
        np.multiply(sin[low], cos_j[j], out=sin[high])  # sin(a + b) = sin a cos b + cos a sin b
        sin[high] += np.multiply(cos[low], sin_j[j], out=tmp)
    return out.T.reshape(xbar.shape[:-1] + (N_OBSERVABLES,))


def observables_jacobian(xbar: np.ndarray) -> np.ndarray:
    """dPsi/dxbar: (..., 7) -> (..., 135, 7); the Fourier rows are -sin(pi c^T xbar) pi c^T."""
    xbar = np.asarray(xbar, dtype=float)
    sines = -np.pi * np.sin(np.pi * (xbar @ FREQUENCIES.T))  # (..., 128)
    fourier = sines[..., :, None] * FREQUENCIES  # (..., 128, 7)
    identity = np.broadcast_to(np.eye(N_JOINTS), xbar.shape[:-1] + (N_JOINTS, N_JOINTS))
    return np.concatenate([identity, fourier], axis=-2)


@dataclass(frozen=True)
class Normalisation:
    """The map N of the paper: centre on a right foot, then scale by the training set's c_min, c_max."""

    c_min: float
    c_max: float

    @property
    def scale(self) -> float:
        return self.c_max - self.c_min

    def forward(self, x: np.ndarray, foot: np.ndarray | None = None) -> np.ndarray:
        """N(x): skeletons (..., 7, 3) -> normalised (..., 7, 3); `foot` (..., 3) defaults to x's own joint 3."""
        x = np.asarray(x, dtype=float)
        foot = x[..., CENTRE_JOINT, :] if foot is None else np.asarray(foot, dtype=float)
        return (x - foot[..., None, :] - self.c_min) / self.scale

    def inverse(self, xbar: np.ndarray, foot: np.ndarray) -> np.ndarray:
        """N^-1: normalised (..., 7, 3) back to the world, around the same right foot (..., 3)."""
        return np.asarray(xbar, dtype=float) * self.scale + self.c_min + np.asarray(foot, dtype=float)[..., None, :]

    @classmethod
    def of_centred(cls, centred: Sequence[np.ndarray]) -> "Normalisation":
        """c_min, c_max: the smallest and largest coordinate of already centred skeletons."""
        values = [np.asarray(c) for c in centred if np.size(c)]
        if not values:
            raise ValueError("Normalisation.of_centred: no coordinates")
        c_min, c_max = min(float(v.min()) for v in values), max(float(v.max()) for v in values)
        if not c_max > c_min:
            raise ValueError(f"Normalisation.of_centred: c_max {c_max} must exceed c_min {c_min}")
        return cls(c_min, c_max)


def activity_code(activity: int | str) -> int:
    """An activity name or code as its code (index into ACTIVITIES)."""
    if isinstance(activity, str):
        if activity not in ACTIVITIES:
            raise ValueError(f"unknown activity {activity!r}; expected one of {', '.join(ACTIVITIES)}")
        return ACTIVITIES.index(activity)
    code = int(activity)
    if not 0 <= code < len(ACTIVITIES):
        raise ValueError(f"activity code {code} outside 0..{len(ACTIVITIES) - 1}")
    return code


@dataclass(frozen=True)
class KoopmanPrior:
    """One Koopman matrix per activity and the normalisation: predicts the next skeleton, with Jacobian."""

    K: np.ndarray
    """(5, 135, 135) one matrix per activity (ACTIVITIES order); zeros where not fitted."""
    fitted: np.ndarray
    """(5,) bool: which activities have a matrix."""
    normalisation: Normalisation
    config_hash: str
    """Hash of the training config that made it."""
    skeleton_hash: str = skeleton_hash()
    version: int = VERSION

    def __post_init__(self):
        for array in (self.K, self.fitted):
            array.flags.writeable = False

    @property
    def c_min(self) -> float:
        return self.normalisation.c_min

    @property
    def c_max(self) -> float:
        return self.normalisation.c_max

    @property
    def activities(self) -> tuple[str, ...]:
        """Names of the activities with a matrix."""
        return tuple(a for a, ok in zip(ACTIVITIES, self.fitted) if ok)

    def _rows(self, activity: int | str) -> np.ndarray:
        code = activity_code(activity)
        if not self.fitted[code]:
            raise ValueError(f"no Koopman matrix for {ACTIVITIES[code]!r}; fitted: {', '.join(self.activities)}")
        return self.K[code, :N_JOINTS]  # K^[7]

    def predict(self, x: np.ndarray, activity: int | str) -> np.ndarray:
        """xhat_{k+1} = N^-1(K^[7] Psi(N(x_k))): skeletons (..., 7, 3) -> (..., 7, 3), all with `activity`."""
        x = np.asarray(x, dtype=float)
        foot = x[..., CENTRE_JOINT, :]
        xbar = np.swapaxes(self.normalisation.forward(x), -1, -2)  # (..., 3, 7): one 7-vector per coordinate
        nxt = observables(xbar) @ self._rows(activity).T
        return self.normalisation.inverse(np.swapaxes(nxt, -1, -2), foot)

    def rollout(self, x: np.ndarray, activity: int | str, steps: int) -> np.ndarray:
        """Iterated predictions xhat_{k+1..k+steps}, each re-centred on its own predicted right foot:
        (..., 7, 3) -> (steps, ..., 7, 3)."""
        out = []
        for _ in range(steps):
            x = self.predict(x, activity)
            out.append(x)
        return np.stack(out)

    def jacobian(self, x: np.ndarray, activity: int | str) -> np.ndarray:
        """d xhat_{k+1} / d x_k (21, 21) at one skeleton (7, 3), joint-major order (x.reshape(21))."""
        return self._jacobians(np.asarray(x, dtype=float).reshape(1, N_JOINTS, 3), activity)[0]

    def _jacobians(self, x: np.ndarray, activity: int | str) -> np.ndarray:
        """d xhat_{k+1} / d x_k (P, 21, 21) at skeletons x (P, 7, 3), all with `activity`."""
        xbar = np.swapaxes(self.normalisation.forward(x), -1, -2)  # (P, 3, 7)
        rows = self._rows(activity)
        # K^[7] dPsi/dxbar with dPsi/dxbar = [I; diag(-pi sin(pi C xbar)) C] (observables_jacobian), C = FREQUENCIES
        sines = -np.pi * np.sin(np.pi * (xbar @ FREQUENCIES.T))  # (P, 3, 128)
        J = rows[:, :N_JOINTS] + (rows[:, N_JOINTS:] * sines[..., None, :]) @ FREQUENCIES  # (P, 3, 7, 7)
        ones_e3 = np.zeros((N_JOINTS, N_JOINTS))
        ones_e3[:, CENTRE_JOINT] = 1.0  # 1 e_3^T: every joint moves with the centring foot
        D = J @ (np.eye(N_JOINTS) - ones_e3) + ones_e3  # (P, 3, 7, 7): d xbar_{k+1,i} / d x_{k,i}
        out = np.zeros((len(x), N_JOINTS, 3, N_JOINTS, 3))
        for i in range(3):  # coordinates are decoupled: one 7 x 7 block per coordinate
            out[:, :, i, :, i] = D[:, i]
        return out.reshape(len(x), 3 * N_JOINTS, 3 * N_JOINTS)

    def predict_many(self, x: np.ndarray, activity: np.ndarray) -> np.ndarray:
        """predict for skeletons x (P, 7, 3), each with its own activity code (P,): one pass per activity."""
        return self._per_activity(self.predict, x, activity, (N_JOINTS, 3))

    def jacobian_many(self, x: np.ndarray, activity: np.ndarray) -> np.ndarray:
        """jacobian (P, 21, 21) for skeletons x (P, 7, 3), each with its own activity code (P,)."""
        return self._per_activity(self._jacobians, x, activity, (3 * N_JOINTS, 3 * N_JOINTS))

    @staticmethod
    def _per_activity(function, x: np.ndarray, activity: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
        x, activity = np.asarray(x, dtype=float), np.asarray(activity)
        out = np.empty((len(x),) + shape)
        for code in np.unique(activity):
            rows = activity == code
            out[rows] = function(x[rows], int(code))
        return out

    def save(self, path: str | Path) -> Path:
        """Write the .npz artifact (deterministic bytes)."""
        arrays = {"K": self.K, "fitted": self.fitted, "c_min": np.float64(self.c_min),
                  "c_max": np.float64(self.c_max), "frequencies": FREQUENCIES}
        return save_artifact(path, KIND, self.version, self.config_hash, arrays,
                             activities=list(ACTIVITIES), centre_joint=CENTRE_JOINT)

    order = 1
    form = "paper"

    @classmethod
    def load(cls, path: str | Path) -> "KoopmanPrior":
        """Read a .npz written by `save`; an ArtifactError names the file on any mismatch."""
        prior = load_koopman(path)
        if not isinstance(prior, cls):
            from learning.artifacts import ArtifactError

            raise ArtifactError(Path(path), f"holds a {prior.form}-form Koopman model; expected the paper form "
                                            "(learning.koopman.load_koopman reads either)")
        return prior

    @classmethod
    def from_artifact(cls, artifact) -> "KoopmanPrior":
        from learning.artifacts import ArtifactError

        K, fitted = artifact["K"], artifact["fitted"]
        n_act = len(ACTIVITIES)
        if K.shape != (n_act, N_OBSERVABLES, N_OBSERVABLES) or fitted.shape != (n_act,):
            raise ArtifactError(artifact.path, f"K has shape {K.shape}, fitted {fitted.shape}; expected "
                                               f"({n_act}, {N_OBSERVABLES}, {N_OBSERVABLES}) and ({n_act},)")
        if not np.array_equal(artifact["frequencies"], FREQUENCIES):
            raise ArtifactError(artifact.path, "its Fourier frequencies differ from this koopgait's basis")
        _check_activities(artifact)
        normalisation = Normalisation(float(artifact["c_min"]), float(artifact["c_max"]))
        return cls(K.astype(float), fitted.astype(bool), normalisation, artifact.field("config_hash", str))


# --------------------------------------------------------------------------------------------------
# EDMD


def accumulate_gram(xbar: np.ndarray, ybar: np.ndarray, weight: float = 1.0,
                    out: tuple[np.ndarray, np.ndarray] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Add weight * (Psi_X^T Psi_X, Psi_X^T Psi_Y) of row pairs xbar, ybar (R, 7) to `out` (135 x 135 each)."""
    if out is None:
        out = (np.zeros((N_OBSERVABLES, N_OBSERVABLES)), np.zeros((N_OBSERVABLES, N_OBSERVABLES)))
    G, H = out
    for start in range(0, len(xbar), _CHUNK_ROWS):
        px = observables(xbar[start:start + _CHUNK_ROWS])
        py = observables(ybar[start:start + _CHUNK_ROWS])
        G += weight * (px.T @ px)
        H += weight * (px.T @ py)
    return G, H


def solve_edmd(G: np.ndarray, H: np.ndarray, n_rows: float, ridge: float) -> np.ndarray:
    """K (P, P) minimising sum_r |Psi(y_r) - K Psi(x_r)|^2 + ridge n_rows |K|_F^2, from the Gram sums.

    K = H^T (G + ridge n I)^-1, solved by SVD least squares (the minimum-norm solution when ridge = 0).
    """
    A = G / n_rows + ridge * np.eye(len(G))
    Kt, *_ = np.linalg.lstsq(A, H / n_rows, rcond=None)
    return Kt.T


def fit_edmd(xbar: np.ndarray, ybar: np.ndarray, ridge: float) -> np.ndarray:
    """K (135, 135) from row pairs of normalised 7-vectors xbar -> ybar, each (R, 7)."""
    G, H = accumulate_gram(np.asarray(xbar, dtype=float), np.asarray(ybar, dtype=float))
    return solve_edmd(G, H, len(xbar), ridge)


def projection_directions(angles_rad: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The horizontal directions the rotated x and y coordinates project onto, with their multiplicity.

    Rotating by theta makes x' = (cos -theta, sin -theta).(x, y) and y' = (cos(pi/2 - theta), sin(pi/2 - theta)).(x, y):
    projections onto the directions -theta and pi/2 - theta. For the paper's 24 x 15 deg every direction
    appears twice (y' at theta is x' at theta - 90 deg), so the fit computes each once with weight 2.
    Returns (phi (D,), count (D,)).
    """
    phi = np.mod(np.concatenate([-angles_rad, np.pi / 2 - angles_rad]), 2 * np.pi)
    key = np.mod(np.round(phi / (2 * np.pi) * 1e9).astype(np.int64), 10**9)
    _, first, count = np.unique(key, return_index=True, return_counts=True)
    return phi[first], count


def _project(centred: np.ndarray, phi: float) -> np.ndarray:
    """Centred skeletons (M, 7, 3) -> their horizontal coordinate along direction phi, (M, 7)."""
    return centred[..., 0] * np.cos(phi) + centred[..., 1] * np.sin(phi)


def fit_koopman(pairs: "KoopmanPairs", config: "KoopmanTrainingConfig", config_hash: str,
                progress: bool = False) -> KoopmanPrior:
    """One matrix per activity from right-foot-centred pairs, with the rotation augmentation.

    Every pair is rotated by each of config.rotations angles (config.rotation_step_deg apart) about the
    vertical through the centring foot, and its x, y and z 7-vectors all enter the ridge least squares
    of the activity of x_k; c_min, c_max span every rotated coordinate of x_k and x_{k+1}. The sums are
    the same as for the materialised augmented set, computed without repeats: the z rows do not change
    under the rotation (weight = rotations), and the x, y rows are projections onto the directions of
    `projection_directions` (each with its multiplicity).
    """
    from tqdm import tqdm

    from learning.datasets import rotation_angles

    if len(pairs) == 0:
        raise ValueError("fit_koopman: no training pairs")
    angles = rotation_angles(config.rotations, config.rotation_step_deg)
    phis, counts = projection_directions(angles)
    coordinates = [pairs.x_m[..., 2], pairs.y_m[..., 2]]
    for phi in phis:  # the extremes only, not every rotated copy
        coordinates += [np.array([p.min(), p.max()]) for p in (_project(pairs.x_m, phi), _project(pairs.y_m, phi))]
    normalisation = Normalisation.of_centred(coordinates)
    scale, c_min = normalisation.scale, normalisation.c_min
    K = np.zeros((len(ACTIVITIES), N_OBSERVABLES, N_OBSERVABLES))
    fitted = np.zeros(len(ACTIVITIES), bool)
    subsets = [(code, pairs.of(code)) for code in range(len(ACTIVITIES))]
    for code, subset in subsets:
        if 0 < len(subset) < config.min_pairs:
            log.warning("koopman: %d pairs of %s (< %d): no matrix", len(subset), ACTIVITIES[code], config.min_pairs)
    subsets = [(code, subset) for code, subset in subsets if len(subset) >= config.min_pairs]
    with tqdm(total=len(subsets) * (len(phis) + 1), desc="koopman fit", unit="direction",
              disable=not progress) as bar:
        for code, subset in subsets:
            gram = accumulate_gram((subset.x_m[..., 2] - c_min) / scale, (subset.y_m[..., 2] - c_min) / scale,
                                   weight=float(len(angles)))
            bar.update()
            for phi, count in zip(phis, counts):
                gram = accumulate_gram((_project(subset.x_m, phi) - c_min) / scale,
                                       (_project(subset.y_m, phi) - c_min) / scale, weight=float(count), out=gram)
                bar.update()
            K[code] = solve_edmd(*gram, n_rows=3 * len(subset) * len(angles), ridge=config.ridge)
            fitted[code] = True
            log.debug("koopman: %s from %d pairs x %d rotations", ACTIVITIES[code], len(subset), len(angles))
    return KoopmanPrior(K, fitted, normalisation, config_hash)


# --------------------------------------------------------------------------------------------------
# the body form (order 2)

HIPS = (1, 4)
"""(right, left) hip joints: the body frame's origin is their midpoint, its x axis their horizontal line."""
LEG_LINKS = ((1, 2), (2, 3), (4, 5), (5, 6))
"""Thigh and shank links (parent, child): the body frame's scale is their summed length over two."""
_HAT_Z = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 0.0]])
"""dRz(theta)/dtheta = Rz(theta) _HAT_Z."""
_X2_DIM = 2 * 3 * N_JOINTS
"""42: the order-2 input (x_k, x_k - x_{k-1}) in the body frame."""


@dataclass(frozen=True)
class BodyFrame:
    """The body frame of skeletons x_k (..., 7, 3): pelvis origin, heading of the hips about z, leg scale."""

    origin_m: np.ndarray
    """(..., 3) midpoint of the hips."""
    heading_rad: np.ndarray
    """(...,) angle about z of the horizontal right-minus-left hip line (the body x axis)."""
    scale_m: np.ndarray
    """(...,) mean leg length (thigh + shank)."""

    @classmethod
    def of(cls, x: np.ndarray) -> "BodyFrame":
        x = np.asarray(x, dtype=float)
        lateral = x[..., HIPS[0], :] - x[..., HIPS[1], :]
        scale = 0.5 * sum(np.linalg.norm(x[..., b, :] - x[..., a, :], axis=-1) for a, b in LEG_LINKS)
        return cls(0.5 * (x[..., HIPS[0], :] + x[..., HIPS[1], :]), np.arctan2(lateral[..., 1], lateral[..., 0]),
                   scale)

    @property
    def rotation(self) -> np.ndarray:
        """(..., 3, 3) R_world_body = Rz(heading)."""
        c, s = np.cos(self.heading_rad), np.sin(self.heading_rad)
        R = np.zeros(np.shape(c) + (3, 3))
        R[..., 0, 0], R[..., 0, 1], R[..., 1, 0], R[..., 1, 1], R[..., 2, 2] = c, -s, s, c, 1.0
        return R

    def to_body(self, p: np.ndarray) -> np.ndarray:
        """World points (..., N, 3) -> body R^T (p - o) / s, (..., N, 3)."""
        return (p - self.origin_m[..., None, :]) @ self.rotation / self.scale_m[..., None, None]

    def to_world(self, z: np.ndarray) -> np.ndarray:
        """Body points (..., N, 3) -> world o + s R z."""
        return self.origin_m[..., None, :] + self.scale_m[..., None, None] * z @ np.swapaxes(self.rotation, -1, -2)

    def jacobians(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """d origin / dx (3, 21), d heading / dx (..., 21), d scale / dx (..., 21) at x (..., 7, 3)."""
        x = np.asarray(x, dtype=float)
        d_origin = np.zeros((3, N_JOINTS, 3))
        for hip in HIPS:
            d_origin[:, hip, :] = 0.5 * np.eye(3)
        lateral = x[..., HIPS[0], :] - x[..., HIPS[1], :]
        horizontal = lateral[..., 0] ** 2 + lateral[..., 1] ** 2
        d_lateral = np.stack([-lateral[..., 1], lateral[..., 0], np.zeros_like(horizontal)], -1) / horizontal[..., None]
        d_heading = np.zeros(x.shape)
        d_heading[..., HIPS[0], :], d_heading[..., HIPS[1], :] = d_lateral, -d_lateral
        d_scale = np.zeros(x.shape)
        for a, b in LEG_LINKS:
            link = x[..., b, :] - x[..., a, :]
            unit = 0.5 * link / np.linalg.norm(link, axis=-1, keepdims=True)
            d_scale[..., b, :] += unit
            d_scale[..., a, :] -= unit
        flat = x.shape[:-2] + (3 * N_JOINTS,)
        return d_origin.reshape(3, 3 * N_JOINTS), d_heading.reshape(flat), d_scale.reshape(flat)


def body_features(u: np.ndarray, omega: np.ndarray, phase: np.ndarray) -> np.ndarray:
    """Psi = [u, 1, cos(omega u + phase)] (P, 43 + F) of standardised inputs u (P, 42)."""
    return np.concatenate([u, np.ones((len(u), 1)), np.cos(u @ omega.T + phase)], axis=1)


def _blocks(R: np.ndarray) -> np.ndarray:
    """(P, 3, 3) -> (P, 21, 21) block diagonal I_7 (x) R for joint-major 21-vectors."""
    out = np.zeros((len(R), N_JOINTS, 3, N_JOINTS, 3))
    for j in range(N_JOINTS):
        out[:, j, :, j, :] = R
    return out.reshape(len(R), 3 * N_JOINTS, 3 * N_JOINTS)


@dataclass(frozen=True)
class BodyKoopmanPrior:
    """The order-2 body form: constant velocity in the body frame plus a learned residual, one per activity.

    With z = R^T (x - o) / s in the body frame of x_k (BodyFrame), the observables of (x_k, x_{k-1}) are
    Psi = [u, 1, cos(Omega u + b)], u = (v - mean) / std, v = (z_k, z_k - z_{k-1}) (42), and

        xhat_{k+1} = o + s R (2 z_k - z_{k-1} + W_a^T Psi),

    i.e. the state rows of a linear map of Psi. W_a = 0 is constant velocity; W_a is the ridge fit of the
    residual over it (fit_body_koopman), which therefore never does worse in squared error on the training
    triples; or, with the damping and shrink chosen on held-out subjects (select_body_dynamics), a damped
    step z_k + a (z_k - z_{k-1}) plus a shrunk fit, both in W_a. No rotation copies: the body frame removes
    the heading.
    """

    W: np.ndarray
    """(5, 43 + F, 21) residual weights per activity (ACTIVITIES order); zeros where not fitted."""
    fitted: np.ndarray
    """(5,) bool: which activities have weights."""
    u_mean: np.ndarray
    """(42,) mean of v over all training triples."""
    u_std: np.ndarray
    """(42,) standard deviation of v (1 where v is constant)."""
    omega: np.ndarray
    """(F, 42) random frequencies."""
    phase: np.ndarray
    """(F,) random phases (rad)."""
    config_hash: str
    skeleton_hash: str = skeleton_hash()
    version: int = VERSION
    order = 2
    """Reads (x_k, x_{k-1}) (fusion.prior's order-2 protocol)."""
    form = "body"

    def __post_init__(self):
        for array in (self.W, self.fitted, self.u_mean, self.u_std, self.omega, self.phase):
            array.flags.writeable = False

    @property
    def activities(self) -> tuple[str, ...]:
        return tuple(a for a, ok in zip(ACTIVITIES, self.fitted) if ok)

    def _code(self, activity: int | str) -> int:
        code = activity_code(activity)
        if not self.fitted[code]:
            raise ValueError(f"no Koopman weights for {ACTIVITIES[code]!r}; fitted: {', '.join(self.activities)}")
        return code

    def _inputs(self, x: np.ndarray) -> tuple[BodyFrame, np.ndarray, np.ndarray, np.ndarray]:
        """Frame, z_k, z_{k-1} (P, 21) and standardised u (P, 42) of order-2 inputs x (P, 2, 7, 3)."""
        frame = BodyFrame.of(x[:, 0])
        z = frame.to_body(x.reshape(len(x), 2 * N_JOINTS, 3)).reshape(len(x), 2, 3 * N_JOINTS)
        zk, zp = z[:, 0], z[:, 1]
        return frame, zk, zp, (np.concatenate([zk, zk - zp], axis=1) - self.u_mean) / self.u_std

    def _angles(self, u: np.ndarray) -> np.ndarray:
        return u @ self.omega.T + self.phase

    def features(self, u: np.ndarray) -> np.ndarray:
        """Psi (P, 43 + F) of standardised inputs u (P, 42)."""
        return body_features(u, self.omega, self.phase)

    def _predict(self, x: np.ndarray, activity: int | str) -> np.ndarray:
        code = self._code(activity)
        frame, zk, zp, u = self._inputs(x)
        g = 2 * zk - zp + self.features(u) @ self.W[code]
        return frame.to_world(g.reshape(len(x), N_JOINTS, 3))

    def predict(self, x: np.ndarray, activity: int | str) -> np.ndarray:
        """xhat_{k+1} (..., 7, 3) from x (..., 2, 7, 3) = [x_k, x_{k-1}], all with `activity`."""
        x = np.asarray(x, dtype=float)
        lead = x.shape[:-3]
        return self._predict(x.reshape((-1, 2, N_JOINTS, 3)), activity).reshape(lead + (N_JOINTS, 3))

    def rollout(self, x: np.ndarray, activity: int | str, steps: int) -> np.ndarray:
        """Iterated predictions xhat_{k+1..k+steps}, each fed back as the next x_k: (..., 2, 7, 3) -> (steps, ..., 7, 3)."""
        x = np.asarray(x, dtype=float)
        out = []
        for _ in range(steps):
            nxt = self.predict(x, activity)
            out.append(nxt)
            x = np.stack([nxt, x[..., 0, :, :]], axis=-3)
        return np.stack(out)

    def jacobian(self, x: np.ndarray, activity: int | str) -> np.ndarray:
        """[d xhat / d x_k | d xhat / d x_{k-1}] (21, 42) at x (2, 7, 3), joint-major 21-vectors."""
        return self._jacobians(np.asarray(x, dtype=float).reshape(1, 2, N_JOINTS, 3), activity)[0]

    def _jacobians(self, x: np.ndarray, activity: int | str) -> np.ndarray:
        """(P, 21, 42) at x (P, 2, 7, 3). xhat = o + s R g(z_k, z_{k-1}) with z = R^T (x - o) / s and
        o, R, s functions of x_k: the direct terms R G R^T and R H R^T, plus those through o, heading, scale."""
        n = 3 * N_JOINTS
        code = self._code(activity)
        W = self.W[code]
        frame, zk, zp, u = self._inputs(x)
        sines = -np.sin(self._angles(u))  # (P, F)
        dr_du = W[:_X2_DIM].T + (W[_X2_DIM + 1:].T * sines[:, None, :]) @ self.omega  # (P, 21, 42)
        dr_du = dr_du / self.u_std
        G = 2 * np.eye(n) + dr_du[:, :, :n] + dr_du[:, :, n:]  # d g / d z_k
        H = -np.eye(n) - dr_du[:, :, n:]  # d g / d z_{k-1}
        g = 2 * zk - zp + self.features(u) @ W
        Rb = _blocks(frame.rotation)
        RbT = np.swapaxes(Rb, 1, 2)
        d_prev = Rb @ H @ RbT
        d_origin, d_heading, d_scale = frame.jacobians(x[:, 0])
        tile = np.tile(np.eye(3), (N_JOINTS, 1))  # (21, 3): every joint moves with o
        by_origin = tile - Rb @ (G + H) @ RbT @ tile  # (P, 21, 3)
        by_scale = np.einsum("pij,pj->pi", Rb, g - np.einsum("pij,pj->pi", G, zk) - np.einsum("pij,pj->pi", H, zp))
        S = np.kron(np.eye(N_JOINTS), _HAT_Z)
        turn = g @ S.T - np.einsum("pij,pj->pi", G, zk @ S.T) - np.einsum("pij,pj->pi", H, zp @ S.T)
        by_heading = frame.scale_m[:, None] * np.einsum("pij,pj->pi", Rb, turn)
        d_now = (Rb @ G @ RbT + by_origin @ d_origin + by_scale[:, :, None] * d_scale[:, None, :]
                 + by_heading[:, :, None] * d_heading[:, None, :])
        return np.concatenate([d_now, d_prev], axis=2)

    def predict_many(self, x: np.ndarray, activity: np.ndarray) -> np.ndarray:
        """predict for x (P, 2, 7, 3), each with its own activity code (P,)."""
        return KoopmanPrior._per_activity(self._predict, x, activity, (N_JOINTS, 3))

    def jacobian_many(self, x: np.ndarray, activity: np.ndarray) -> np.ndarray:
        """jacobian (P, 21, 42) for x (P, 2, 7, 3), each with its own activity code (P,)."""
        return KoopmanPrior._per_activity(self._jacobians, x, activity, (3 * N_JOINTS, _X2_DIM))

    def save(self, path: str | Path) -> Path:
        """Write the .npz artifact (deterministic bytes), header form 'body'."""
        arrays = {"W": self.W, "fitted": self.fitted, "u_mean": self.u_mean, "u_std": self.u_std,
                  "omega": self.omega, "phase": self.phase}
        return save_artifact(path, KIND, self.version, self.config_hash, arrays, activities=list(ACTIVITIES),
                             form=self.form)

    @classmethod
    def from_artifact(cls, artifact) -> "BodyKoopmanPrior":
        from learning.artifacts import ArtifactError

        _check_activities(artifact)
        W, fitted, mean, std, omega, phase = (artifact[k] for k in ("W", "fitted", "u_mean", "u_std", "omega", "phase"))
        F = len(phase)
        shapes = {"W": (W.shape, (len(ACTIVITIES), _X2_DIM + 1 + F, 3 * N_JOINTS)), "fitted": (fitted.shape, (5,)),
                  "u_mean": (mean.shape, (_X2_DIM,)), "u_std": (std.shape, (_X2_DIM,)),
                  "omega": (omega.shape, (F, _X2_DIM))}
        for name, (found, expected) in shapes.items():
            if found != expected:
                raise ArtifactError(artifact.path, f"{name} has shape {found}; expected {expected}")
        if not np.all(std > 0):
            raise ArtifactError(artifact.path, "u_std must be positive")
        return cls(W.astype(float), fitted.astype(bool), mean.astype(float), std.astype(float), omega.astype(float),
                   phase.astype(float), artifact.field("config_hash", str))

    @classmethod
    def load(cls, path: str | Path) -> "BodyKoopmanPrior":
        prior = load_koopman(path)
        if not isinstance(prior, cls):
            from learning.artifacts import ArtifactError

            raise ArtifactError(Path(path), f"holds a {prior.form}-form Koopman model; expected the body form")
        return prior


def _body_basis(config: "KoopmanTrainingConfig", basis: tuple[np.ndarray, np.ndarray] | None
                ) -> tuple[np.ndarray, np.ndarray]:
    """(omega (F, 42), phase (F,)): `basis`, or drawn from config.body_seed."""
    if basis is not None:
        return tuple(np.asarray(a, dtype=float) for a in basis)
    rng = np.random.default_rng(config.body_seed)
    omega = rng.normal(0.0, 1.0 / config.body_length_scale, (config.body_features, _X2_DIM))
    return omega, rng.uniform(0.0, 2 * np.pi, config.body_features)


@dataclass(frozen=True)
class _BodyGrams:
    """The weighted least-squares sums of fit_body_koopman per activity, shared by every damping."""

    u_mean: np.ndarray
    u_std: np.ndarray
    sums: dict
    """code -> (G, H over constant velocity, H of the last step d = z_k - z_{k-1}, summed weight)."""


def _body_grams(triples: "KoopmanTriples", config: "KoopmanTrainingConfig", omega: np.ndarray,
                phase: np.ndarray) -> _BodyGrams:
    n, F = 3 * N_JOINTS, len(phase)
    frame = BodyFrame.of(triples.x_m[:, 0])
    z = frame.to_body(np.concatenate([triples.x_m.reshape(len(triples), 2 * N_JOINTS, 3), triples.y_m], axis=1))
    z = z.reshape(len(triples), 3, n)
    v = np.concatenate([z[:, 0], z[:, 0] - z[:, 1]], axis=1)
    mean, std = v.mean(axis=0), v.std(axis=0)  # over all activities: one scale keeps rollouts stable
    std = np.where(std > 1e-12, std, 1.0)
    residual = z[:, 2] - 2 * z[:, 0] + z[:, 1]
    weight = frame.scale_m ** 2
    sums = {}
    for code in range(len(ACTIVITIES)):
        rows = np.flatnonzero(triples.activity == code)
        if 0 < len(rows) < config.min_pairs:
            log.warning("koopman: %d triples of %s (< %d): no weights", len(rows), ACTIVITIES[code], config.min_pairs)
        if len(rows) < config.min_pairs:
            continue
        G, H, Hd = np.zeros((_X2_DIM + 1 + F,) * 2), np.zeros((_X2_DIM + 1 + F, n)), np.zeros((_X2_DIM + 1 + F, n))
        for start in range(0, len(rows), _CHUNK_ROWS // 4):
            chunk = rows[start:start + _CHUNK_ROWS // 4]
            psi = body_features((v[chunk] - mean) / std, omega, phase)
            wpsi = psi * weight[chunk, None]
            G += wpsi.T @ psi
            H += wpsi.T @ residual[chunk]
            Hd += wpsi.T @ v[chunk, n:]
        sums[code] = (G, H, Hd, weight[rows].sum())
    return _BodyGrams(mean, std, sums)


def _body_weights(grams: _BodyGrams, ridge: float, damping: np.ndarray, shrink: np.ndarray, F: int
                  ) -> tuple[np.ndarray, np.ndarray]:
    """W (5, 43 + F, 21) and fitted (5,) for per-activity damping a and shrink lam (see fit_body_koopman)."""
    n = 3 * N_JOINTS
    W = np.zeros((len(ACTIVITIES), _X2_DIM + 1 + F, n))
    fitted = np.zeros(len(ACTIVITIES), bool)
    for code, (G, H, Hd, total) in grams.sums.items():
        slow = 1.0 - float(damping[code])  # residual over the damped step: z_{k+1} - 2 z_k + z_{k-1} + slow d
        base = np.zeros_like(W[code])  # -slow d in the basis: d = std u_d + mean_d (the linear and constant rows)
        base[n + np.arange(n), np.arange(n)] = -slow * grams.u_std[n:]
        base[_X2_DIM] = -slow * grams.u_mean[n:]
        W[code] = base + float(shrink[code]) * solve_edmd(G, H + slow * Hd, total, ridge).T
        fitted[code] = True
    return W, fitted


def fit_body_koopman(triples: "KoopmanTriples", config: "KoopmanTrainingConfig", config_hash: str,
                     basis: tuple[np.ndarray, np.ndarray] | None = None, damping: Sequence[float] | None = None,
                     shrink: Sequence[float] | None = None) -> BodyKoopmanPrior:
    """Residual weights per activity by ridge least squares, rows weighted by s^2 (world squared error).

    With an activity's damping a and shrink lam (each default 1), its prediction is the damped step
    z_k + a (z_k - z_{k-1}) (a = 1 constant velocity, a = 0 constant position) plus lam times
    the ridge fit minimising sum_r s_r^2 |z_{k+1} - z_k - a (z_k - z_{k-1}) - W^T Psi_r|^2 + ridge n |W|^2
    over the triples of the activity; both terms are rows of W (the step through Psi's linear and constant
    rows). With a = lam = 1, W = 0 (constant velocity) is a candidate, so the fit is never worse on them.
    The random frequencies and phases are drawn from config.body_seed, or given as `basis` (omega (F, 42), phase (F,)).
    """
    if len(triples) == 0:
        raise ValueError("fit_body_koopman: no training triples")
    omega, phase = _body_basis(config, basis)
    grams = _body_grams(triples, config, omega, phase)
    ones = np.ones(len(ACTIVITIES))
    damping = ones if damping is None else np.asarray(damping, dtype=float)
    shrink = ones if shrink is None else np.asarray(shrink, dtype=float)
    W, fitted = _body_weights(grams, config.body_ridge, damping, shrink, len(phase))
    for code in np.flatnonzero(fitted):
        log.debug("koopman: body form %s, damping %g, shrink %g", ACTIVITIES[code], damping[code], shrink[code])
    return BodyKoopmanPrior(W, fitted, grams.u_mean, grams.u_std, omega, phase, config_hash)


@dataclass(frozen=True)
class BodySelection:
    """Each activity's damping and shrink of the body form, chosen on held-out subjects (select_body_dynamics)."""

    damping: np.ndarray
    """(5,) a of the damped step z_k + a (z_k - z_{k-1}); 1 where not chosen."""
    shrink: np.ndarray
    """(5,) lam on the fitted residual; 1 where not chosen."""
    subjects: tuple[str, ...]
    """The held-out subjects they were chosen on."""
    errors_cm: dict
    """activity -> (one-step, select-steps) error of the choice and of (1, 1) on the held-out subjects."""

    def to_dict(self) -> dict:
        return {"held_out_subjects": list(self.subjects),
                "activities": {name: {"damping": float(self.damping[code]), "shrink": float(self.shrink[code]),
                                      **({"held_out_error_cm": self.errors_cm[name]} if name in self.errors_cm else {})}
                               for code, name in enumerate(ACTIVITIES)}}


def select_body_dynamics(sequences: Sequence["KeyframeSequence"], config: "KoopmanTrainingConfig",
                         basis: tuple[np.ndarray, np.ndarray] | None = None) -> BodySelection:
    """Per activity, the (damping, shrink) of config's candidates with the lowest config.body_select_steps
    error on held-out subjects, among those whose one-step error there is at most constant velocity's
    plus config.body_select_slack_cm.

    Only config.body_select_activities are chosen for. Every config.body_select_every-th subject
    (participant ids sorted) is held out, the rest fitted; an activity not chosen for, or without held-out
    windows or training triples, keeps (1, 1), the residual over constant velocity.
    """
    from learning.datasets import koopman_triples

    ones = np.ones(len(ACTIVITIES))
    subjects = sorted({s.participant for s in sequences})
    every = config.body_select_every
    held = tuple(subjects[every - 1::every]) if every else ()
    fit = [s for s in sequences if s.participant not in held]
    check = [s for s in sequences if s.participant in held]
    triples = koopman_triples(fit)
    if not held or not check or len(triples) == 0:
        return BodySelection(ones, ones, held, {})
    omega, phase = _body_basis(config, basis)
    grams = _body_grams(triples, config, omega, phase)
    steps = config.body_select_steps
    chosen = [ACTIVITIES.index(name) for name in config.body_select_activities]
    windows = {code: w for code, w in _held_out_windows(check, steps).items() if code in chosen}
    scores: dict = {}  # code -> [(steps error, one-step error, cv one-step, a, lam)]
    for a in config.body_damping:
        for lam in config.body_shrink:
            W, fitted = _body_weights(grams, config.body_ridge, np.full(len(ACTIVITIES), a),
                                      np.full(len(ACTIVITIES), lam), len(phase))
            prior = BodyKoopmanPrior(W, fitted, grams.u_mean, grams.u_std, omega, phase, "selection")
            for code, (x, first, last) in windows.items():
                if not fitted[code]:
                    continue
                roll = prior.rollout(x, code, steps)
                cv = _sum_error_m(2 * x[:, 0] - x[:, 1], first) / len(x)
                scores.setdefault(code, []).append((100 * _sum_error_m(roll[-1], last) / len(x),
                                                    100 * _sum_error_m(roll[0], first) / len(x), 100 * cv,
                                                    float(a), float(lam)))
    damping, shrink, errors = ones.copy(), ones.copy(), {}
    for code, found in scores.items():
        for c in found:
            log.debug("koopman: %s damping %g shrink %g: held-out one-step %.4f cm (CV %.4f), %d-step %.4f cm",
                      ACTIVITIES[code], c[3], c[4], c[1], c[2], steps, c[0])
        allowed = [c for c in found if c[1] <= c[2] + config.body_select_slack_cm] or found
        best = min(allowed, key=lambda c: (c[0], -c[3], -c[4]))
        damping[code], shrink[code] = best[3], best[4]
        plain = next((c for c in found if (c[3], c[4]) == (1.0, 1.0)), best)
        errors[ACTIVITIES[code]] = {"chosen": [round(best[1], 4), round(best[0], 4)],
                                    "cv_residual": [round(plain[1], 4), round(plain[0], 4)]}
        log.info("koopman: %s damping %g shrink %g: held-out %d-step error %.3f cm (residual over CV %.3f cm)",
                 ACTIVITIES[code], best[3], best[4], steps, best[0], plain[0])
    return BodySelection(damping, shrink, held, errors)


def _check_activities(artifact) -> None:
    from learning.artifacts import ArtifactError

    if tuple(artifact.header.get("activities", ())) != ACTIVITIES:
        raise ArtifactError(artifact.path, f"activities {artifact.header.get('activities')}; expected "
                                           f"{list(ACTIVITIES)}")


FORMS = ("paper", "body")
"""Koopman forms (KoopmanTrainingConfig.form); an artifact without a form field is of the paper form."""


def load_koopman(path: str | Path) -> "KoopmanPrior | BodyKoopmanPrior":
    """A Koopman artifact of either form, by its header's form (absent: paper)."""
    from learning.artifacts import ArtifactError

    artifact = load_artifact(path, KIND, VERSION)
    form = artifact.header.get("form", "paper")
    if form == "paper":
        return KoopmanPrior.from_artifact(artifact)
    if form == "body":
        return BodyKoopmanPrior.from_artifact(artifact)
    raise ArtifactError(artifact.path, f"Koopman form {form!r}; this koopgait reads {', '.join(FORMS)}")


SELECT_STRIDE = 3
"""select_body_dynamics scores windows starting every SELECT_STRIDE-th keyframe (neighbours overlap)."""


def _held_out_windows(sequences: Sequence["KeyframeSequence"], steps: int) -> dict:
    """code -> (inputs (M, 2, 7, 3), x_{k+1} (M, 7, 3), x_{k+steps} (M, 7, 3)) of the labelled windows
    k-1 .. k+steps of one activity (as evaluate_koopman's), every SELECT_STRIDE-th start."""
    parts: dict = {}
    for seq in sequences:
        joints, label = seq.joints_world_m, np.asarray(seq.activity, dtype=np.int64)
        ks = _windows(seq.valid, label, steps)[::SELECT_STRIDE]
        for code in np.unique(label[ks]):
            if code < 0:
                continue
            k = ks[label[ks] == code]
            parts.setdefault(int(code), []).append((np.stack([joints[k], joints[k - 1]], axis=1), joints[k + 1],
                                                    joints[k + steps]))
    return {code: tuple(np.concatenate(a) for a in zip(*chunks)) for code, chunks in sorted(parts.items())}


def fit_form(data, config: "KoopmanTrainingConfig", config_hash: str, progress: bool = False,
             basis: tuple[np.ndarray, np.ndarray] | None = None, selection: BodySelection | None = None):
    """fit_koopman (pairs) or fit_body_koopman (triples, with `basis` and `selection`'s damping and shrink
    if given), as config.form says."""
    if config.form == "body":
        if selection is None:
            return fit_body_koopman(data, config, config_hash, basis)
        return fit_body_koopman(data, config, config_hash, basis, selection.damping, selection.shrink)
    return fit_koopman(data, config, config_hash, progress=progress)


def training_data(sequences: Sequence["KeyframeSequence"], form: str):
    """The fit's data of `form`: Koopman pairs (paper) or triples (body)."""
    from learning.datasets import koopman_pairs, koopman_triples

    return koopman_triples(sequences) if form == "body" else koopman_pairs(sequences)


# --------------------------------------------------------------------------------------------------
# evaluation


@dataclass(frozen=True)
class ErrorRow:
    """Mean joint error (cm) at one horizon over windows of one (true activity, model) combination."""

    activity: str
    """The label of the windows ('unlabelled' where the data has none)."""
    model: str
    """The Koopman matrix used."""
    horizon: int
    """Keyframes predicted ahead (iterated beyond 1)."""
    windows: int
    koopman_cm: float
    constant_position_cm: float
    constant_velocity_cm: float


@dataclass(frozen=True)
class ClassifierReport:
    """Activity classifier against the labels (filled when a classifier is given; the ST-GCN hooks in here)."""

    accuracy: float
    confusion: np.ndarray
    """(5, 5) counts, rows true activity, columns predicted."""
    frames: int


@dataclass(frozen=True)
class KoopmanEvaluation:
    """One-step and iterated Koopman errors next to the constant-position and constant-velocity predictors."""

    rows: tuple[ErrorRow, ...]
    classifier: ClassifierReport | None = None
    bound: tuple[ErrorRow, ...] = ()
    """One-step rows of the in-sample bound (in_sample_bound), where computed."""
    form: str = "paper"
    """The Koopman form evaluated (FORMS)."""

    def table(self) -> str:
        """A plain-text table for the command line."""
        def line(r: ErrorRow) -> str:
            return (f"{r.activity:<13} {r.model:<13} {r.horizon:>5} {r.windows:>7} {r.koopman_cm:>8.2f} "
                    f"{r.constant_position_cm:>9.2f} {r.constant_velocity_cm:>9.2f}")

        head = f"{'activity':<13} {'model':<13} {'steps':>5} {'windows':>7} {'koopman':>8} {'const.pos':>9} " \
               f"{'const.vel':>9}  (mean joint error, cm)"
        lines = [f"Koopman form: {self.form}", head] + [line(r) for r in self.rows]
        if self.bound:
            lines.append("in-sample bound: the same model form fitted on these very pairs, one step (no "
                         "training set predicts them better in squared error)")
            lines += [line(r) for r in self.bound]
        if self.classifier is not None:
            lines.append(f"activity classifier: {100 * self.classifier.accuracy:.2f}% of "
                         f"{self.classifier.frames} labelled frames")
        return "\n".join(lines)

    def to_dict(self) -> dict:
        out = {"form": self.form, "rows": [vars(r) for r in self.rows]}
        if self.bound:
            out["in_sample_bound"] = [vars(r) for r in self.bound]
        if self.classifier is not None:
            out["classifier"] = {"accuracy": self.classifier.accuracy, "frames": self.classifier.frames,
                                 "activities": list(ACTIVITIES), "confusion": self.classifier.confusion.tolist()}
        return out


class ActivityClassifier(Protocol):
    """Per-keyframe activity codes of a joint trajectory (the ST-GCN; fusion.prior has the same)."""

    def classify(self, joints: np.ndarray, t_s: np.ndarray) -> np.ndarray:
        """(K,) int codes (index into ACTIVITIES) for joints (K, 7, 3) at times t_s (K,)."""
        ...


def _windows(valid: np.ndarray, key: np.ndarray, horizon: int) -> np.ndarray:
    """Start frames k (k >= 1) whose frames k-1 .. k+horizon are all valid with one `key`."""
    k = np.arange(1, len(valid) - horizon)
    frames = k[:, None] + np.arange(-1, horizon + 1)[None, :]
    keep = valid[frames].all(axis=1) & (key[frames] == key[k][:, None]).all(axis=1)
    return k[keep]


def evaluate_koopman(prior: "KoopmanPrior | BodyKoopmanPrior", sequences: Sequence["KeyframeSequence"], horizons: Sequence[int] = (1, 5, 15),
                     classifier: ActivityClassifier | None = None,
                     targets: Sequence["KeyframeSequence"] | None = None) -> KoopmanEvaluation:
    """Koopman errors per activity and horizon, with constant-position and constant-velocity baselines.

    Windows are keyframes k-1 .. k+h, all present and of one activity (k-1 feeds constant velocity:
    x_k + h (x_k - x_{k-1})); the Koopman prediction is iterated h times from x_k (and x_{k-1} for the
    order-2 body form) with one matrix.
    The matrix is that of the frame labels; where a sequence has no labels, every window is evaluated
    with each fitted matrix (rows 'unlabelled' x model). With a `classifier` (the ST-GCN hook), its
    per-frame activity picks the matrix instead, and its accuracy and confusion against the labels
    are reported. `targets` (default: the sequences themselves) are what the predictions are scored
    against, frame for frame: ground truth when the inputs are estimates or noisy.
    """
    targets = sequences if targets is None else targets
    if len(targets) != len(sequences) or any(t.joints_world_m.shape != s.joints_world_m.shape
                                             for s, t in zip(sequences, targets)):
        raise ValueError("evaluate_koopman: targets must match the sequences frame for frame")
    horizons = sorted({int(h) for h in horizons})
    if not horizons or horizons[0] < 1:
        raise ValueError(f"horizons must be positive integers, found {horizons}")
    n_act = len(ACTIVITIES)
    order = getattr(prior, "order", 1)
    sums: dict[tuple[str, str, int], np.ndarray] = {}
    confusion = np.zeros((n_act, n_act), np.int64)
    for seq, target_seq in zip(sequences, targets):
        joints, truth = seq.joints_world_m, np.asarray(seq.activity, dtype=np.int64)
        valid = seq.valid & target_seq.valid
        if classifier is not None:
            model = np.asarray(classifier.classify(joints, seq.t_s), dtype=np.int64)
            known = (truth >= 0) & valid & (model >= 0)
            np.add.at(confusion, (truth[known], model[known]), 1)
        else:
            model = truth if np.any(truth >= 0) else None
        for h in horizons:
            if model is None:
                starts = _windows(valid, truth, h)
                groups = [(m, starts) for m in np.flatnonzero(prior.fitted)]
            else:
                starts = _windows(valid, model * (n_act + 1) + truth + 1, h)
                groups = [(m, starts[model[starts] == m]) for m in np.unique(model[starts])
                          if m >= 0 and prior.fitted[m]]
            for m, ks in groups:
                inputs = np.stack([joints[ks], joints[ks - 1]], axis=1) if order == 2 else joints[ks]
                predicted = prior.rollout(inputs, int(m), h)[-1]
                still = joints[ks]
                moving = still + h * (still - joints[ks - 1])
                for t in np.unique(truth[ks]):
                    sel = truth[ks] == t
                    target = target_seq.joints_world_m[ks[sel] + h]
                    key = (ACTIVITIES[t] if t >= 0 else "unlabelled", ACTIVITIES[m], h)
                    add = np.array([*(_sum_error_m(p[sel], target) for p in (predicted, still, moving)), sel.sum()])
                    sums[key] = sums.get(key, 0.0) + add
    rows = tuple(ErrorRow(a, m, h, int(s[3]), 100 * s[0] / s[3], 100 * s[1] / s[3], 100 * s[2] / s[3])
                 for (a, m, h), s in sorted(sums.items(), key=lambda kv: _row_order(kv[0])))
    report = None
    if classifier is not None and confusion.sum() > 0:
        report = ClassifierReport(float(np.trace(confusion) / confusion.sum()), confusion, int(confusion.sum()))
    return KoopmanEvaluation(rows, report, form=getattr(prior, "form", "paper"))


IN_SAMPLE_RIDGE = 1e-12
"""Ridge of in_sample_bound (1e-10 and 1e-14 give the same to 0.01 cm on the held-out participants)."""


def in_sample_bound(sequences: Sequence["KeyframeSequence"], config: "KoopmanTrainingConfig",
                    basis: tuple[np.ndarray, np.ndarray] | None = None) -> tuple[ErrorRow, ...]:
    """One-step rows of the best matrices of this model form for labelled `sequences` themselves.

    The same basis, decoupling and normalisation, fitted by plain least squares (IN_SAMPLE_RIDGE, no
    rotation copies, config.min_pairs per activity) on the sequences' own pairs and scored on them. Each
    of the first 7 rows of K (the prediction) is then the least-squares fit of one output on these very
    pairs, so no training set gives a matrix of this form that predicts them better in squared error:
    what a prior's error above this owes to its training data, and what is left, to the model's form.
    The body form (config.form) is refitted on the sequences' triples with the random features `basis`
    of the prior evaluated (drawn from config when None): the bound holds for its weights, the
    standardisation then being that of these sequences. Empty where no activity has config.min_pairs
    labelled pairs.
    """
    pairs = training_data(tuple(sequences), config.form)
    if not any(len(pairs.of(code)) >= config.min_pairs for code in range(len(ACTIVITIES))):
        return ()
    plain = replace(config, rotations=1, ridge=IN_SAMPLE_RIDGE, body_ridge=IN_SAMPLE_RIDGE)
    return evaluate_koopman(fit_form(pairs, plain, "in-sample bound", basis=basis), sequences, (1,)).rows


def _sum_error_m(predicted: np.ndarray, truth: np.ndarray) -> float:
    """Sum over windows of the mean joint error (m)."""
    return float(np.linalg.norm(predicted - truth, axis=-1).mean(axis=-1).sum())


def _row_order(key: tuple[str, str, int]) -> tuple:
    names = (*ACTIVITIES, "unlabelled")
    return names.index(key[0]), ACTIVITIES.index(key[1]), key[2]
