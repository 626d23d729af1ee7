"""How learned priors reach the solver: two small protocols over plain arrays (STYLE.md item 10).

`MotionPrior` is the Koopman map of the paper (section IV): x_k (7, 3) -> xhat_{k+1} (7, 3) for an
activity a_k, with its Jacobian d vec(xhat) / d vec(x) (21, 21), row-major vec of (7, 3). A prior may
add batched predict_many / jacobian_many over (P, 7, 3) and (P,) codes; the batch solver then calls
them once per evaluation instead of P times (`checked_predictions`).
A prior of `order` 2 (an optional attribute; absent means 1) reads two keyframes, x (2, 7, 3) with
x[0] = x_k and x[1] = x_{k-1}, and its Jacobian is (21, 42) = [d / d vec x_k | d / d vec x_{k-1}]; its
batched methods take (P, 2, 7, 3) and return (P, 21, 42). A prior may also carry `sigma_m` ((7, 3) or a
scalar): its own prediction sigma per joint coordinate, which the factor then uses instead of the config's.
`ActivityClassifier` labels every keyframe of a joint trajectory (the ST-GCN, section IV-B).
learning.koopman provides the real ones; this module adds reference priors (constant position,
constant velocity, and a right-foot-centred linear map fitted by ridge least squares) and the checks
the factor relies on.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np

from pipeline.core.records import _Frozen
from pipeline.core.skeleton import CENTRE_JOINT, N_JOINTS

log = logging.getLogger(__name__)

X_DIM = 3 * N_JOINTS
"""21: the joint vector x = vec of (7, 3), row-major."""


@runtime_checkable
class MotionPrior(Protocol):
    """Predicts the next keyframe's joints from the current ones (paper eq. (jacobian-wrt-general))."""

    def predict(self, x: np.ndarray, activity: int) -> np.ndarray:
        """xhat_{k+1} (7, 3) from x_k (7, 3), world frame, metres."""
        ...

    def jacobian(self, x: np.ndarray, activity: int) -> np.ndarray:
        """d vec(xhat_{k+1}) / d vec(x_k) (21, 21), row-major vec of (7, 3)."""
        ...


@runtime_checkable
class ActivityClassifier(Protocol):
    """Per-keyframe activity codes (index into records.ACTIVITIES) of a joint trajectory."""

    def classify(self, joints: np.ndarray, t_s: np.ndarray) -> np.ndarray:
        """(K,) int codes for joints (K, 7, 3) at times t_s (K,). A classifier may also have
        `classify_last(joints, t_s) -> int`: the last of these codes alone, at less cost (the ST-GCN)."""
        ...


def prior_order(prior: MotionPrior) -> int:
    """How many keyframes the prior reads: its `order` attribute (1 or 2), 1 when it has none."""
    order = getattr(prior, "order", 1)
    if order not in (1, 2) or isinstance(order, bool):
        raise ValueError(f"MotionPrior.order is {order!r}; expected 1 or 2")
    return int(order)


def _input_shape(order: int) -> tuple[int, ...]:
    return (N_JOINTS, 3) if order == 1 else (order, N_JOINTS, 3)


def checked_prediction(prior: MotionPrior, x: np.ndarray, activity: int, jacobian: bool
                       ) -> tuple[np.ndarray, np.ndarray | None]:
    """prior.predict (7, 3) and, when asked, prior.jacobian (21, 21 order), with shapes and finiteness
    checked; x is (7, 3), or (2, 7, 3) = [x_k, x_{k-1}] for a prior of order 2.

    A wrongly shaped Jacobian handed on to gtsam would crash the process, so a bad prior raises here.
    """
    order = prior_order(prior)
    if np.shape(x) != _input_shape(order):
        raise ValueError(f"a MotionPrior of order {order} reads x of shape {_input_shape(order)}, "
                         f"given {np.shape(x)}")
    xhat = np.asarray(prior.predict(x, int(activity)), dtype=float)
    if xhat.shape != (N_JOINTS, 3):
        raise ValueError(f"MotionPrior.predict returned shape {xhat.shape}, expected ({N_JOINTS}, 3)")
    if not jacobian:
        return xhat, None
    J = np.asarray(prior.jacobian(x, int(activity)), dtype=float)
    if J.shape != (X_DIM, order * X_DIM):
        raise ValueError(f"MotionPrior.jacobian returned shape {J.shape}, expected ({X_DIM}, {order * X_DIM})")
    if not (np.all(np.isfinite(xhat)) and np.all(np.isfinite(J))):
        raise ValueError("MotionPrior returned non-finite values")
    return xhat, J


def checked_predictions(prior: MotionPrior, x: np.ndarray, activity: np.ndarray, jacobian: bool
                        ) -> tuple[np.ndarray, np.ndarray | None]:
    """Predictions (P, 7, 3) and Jacobians (P, 21, 21 order) for P keyframes x (P, 7, 3), or (P, 2, 7, 3)
    for a prior of order 2, with codes (P,).

    Uses the prior's optional batched methods predict_many(x, activity) / jacobian_many(x, activity)
    when it has them (one call instead of P), else predict / jacobian per keyframe; shapes checked.
    """
    P = len(x)
    order = prior_order(prior)
    cols = order * X_DIM
    if np.shape(x) != (P,) + _input_shape(order):
        raise ValueError(f"a MotionPrior of order {order} reads x of shape {(P,) + _input_shape(order)}, "
                         f"given {np.shape(x)}")
    many = getattr(prior, "predict_many", None), getattr(prior, "jacobian_many", None)
    if many[0] is not None and (many[1] is not None or not jacobian):
        xhat = np.asarray(many[0](x, activity), dtype=float)
        J = np.asarray(many[1](x, activity), dtype=float) if jacobian else None
        if xhat.shape != (P, N_JOINTS, 3) or (J is not None and J.shape != (P, X_DIM, cols)):
            raise ValueError(f"MotionPrior batched methods returned shapes {xhat.shape}, "
                             f"{None if J is None else J.shape}; expected ({P}, 7, 3), ({P}, 21, {cols})")
        if not np.all(np.isfinite(xhat)) or (J is not None and not np.all(np.isfinite(J))):
            raise ValueError("MotionPrior returned non-finite values")
        return xhat, J
    xhat = np.empty((P, N_JOINTS, 3))
    J = np.empty((P, X_DIM, cols)) if jacobian else None
    for p in range(P):
        xhat[p], Jp = checked_prediction(prior, x[p], int(activity[p]), jacobian)
        if jacobian:
            J[p] = Jp
    return xhat, J


def checked_activities(classifier: ActivityClassifier, joints: np.ndarray, t_s: np.ndarray, last: bool = False
                       ) -> np.ndarray:
    """classifier.classify with its output checked: (K,) int; with `last`, the last keyframe's code alone
    ((1,)), from the classifier's classify_last where it has one."""
    if last and hasattr(classifier, "classify_last"):
        return np.array([int(classifier.classify_last(joints, t_s))])
    codes = np.asarray(classifier.classify(joints, t_s))
    if codes.shape != (len(joints),):
        raise ValueError(f"ActivityClassifier.classify returned shape {codes.shape}, expected ({len(joints)},)")
    return codes.astype(int)[-1:] if last else codes.astype(int)


class ConstantPositionPrior:
    """xhat_{k+1} = x_k: the constant-position baseline (DESIGN.md "Learned priors"); a smoothness prior."""

    def predict(self, x: np.ndarray, activity: int) -> np.ndarray:
        return np.array(x, dtype=float)

    def jacobian(self, x: np.ndarray, activity: int) -> np.ndarray:
        return np.eye(X_DIM)


@dataclass(frozen=True)
class ConstantVelocityPrior(_Frozen):
    """xhat_{k+1} = 2 x_k - x_{k-1} (order 2): the constant-velocity (white-noise acceleration) prior.

    Its Jacobian is [2 I, -I]; the activity is not used. sigma_m (7, 3) is the RMS of the second difference
    x_{k+1} - 2 x_k + x_{k-1} on training motion (learning.train.cv_sigma), per joint, the two horizontal
    axes pooled; None leaves the factor's sigma to the config.
    """

    sigma_m: np.ndarray | None = None
    """(7, 3) prediction sigma per joint coordinate, or None."""
    order = 2

    def predict(self, x: np.ndarray, activity: int) -> np.ndarray:
        x = np.asarray(x, dtype=float)
        return 2.0 * x[0] - x[1]

    def jacobian(self, x: np.ndarray, activity: int) -> np.ndarray:
        return _CONSTANT_VELOCITY_JACOBIAN.copy()

    def predict_many(self, x: np.ndarray, activity: np.ndarray) -> np.ndarray:
        """predict for P keyframe pairs (P, 2, 7, 3) -> (P, 7, 3)."""
        x = np.asarray(x, dtype=float)
        return 2.0 * x[:, 0] - x[:, 1]

    def jacobian_many(self, x: np.ndarray, activity: np.ndarray) -> np.ndarray:
        """jacobian for P keyframe pairs: (P, 21, 42)."""
        return np.broadcast_to(_CONSTANT_VELOCITY_JACOBIAN, (len(x), X_DIM, 2 * X_DIM)).copy()


_CONSTANT_VELOCITY_JACOBIAN = np.hstack([2.0 * np.eye(X_DIM), -np.eye(X_DIM)])
"""(21, 42): [d xhat / d x_k | d xhat / d x_{k-1}] of xhat = 2 x_k - x_{k-1}."""


@dataclass(frozen=True)
class CentredLinearPrior(_Frozen):
    """A linear map on right-foot-centred joints, one per activity (a DMD-like stand-in for Koopman).

    xbar = x - n^3 (paper eq. (n-map) without scaling); xhat_{k+1} = n^3_k + A_a vec(xbar_k) + b_a.
    The map is affine in x, so d vec(xhat) / d vec(x) = A_a C + S with C the centring and S the
    re-centring on n^3 (paper eq. (jacobian-wrt-general) with identity observables).
    """

    A: np.ndarray
    """(n_activities, 21, 21)"""
    b: np.ndarray
    """(n_activities, 21)"""

    def _index(self, activity: int) -> int:
        a = int(activity)
        return a if 0 <= a < len(self.A) else 0

    def predict(self, x: np.ndarray, activity: int) -> np.ndarray:
        x = np.asarray(x, dtype=float)
        a = self._index(activity)
        foot = x[CENTRE_JOINT]
        return foot + (self.A[a] @ (x - foot).reshape(-1) + self.b[a]).reshape(N_JOINTS, 3)

    def jacobian(self, x: np.ndarray, activity: int) -> np.ndarray:
        return self.A[self._index(activity)] @ _CENTRING + _RECENTRING

    def predict_many(self, x: np.ndarray, activity: np.ndarray) -> np.ndarray:
        """predict for P keyframes at once: (P, 7, 3), codes (P,) -> (P, 7, 3)."""
        x = np.asarray(x, dtype=float)
        a = self._indices(activity)
        foot = x[:, CENTRE_JOINT:CENTRE_JOINT + 1]
        flat = np.einsum("pij,pj->pi", self.A[a], (x - foot).reshape(len(x), -1)) + self.b[a]
        return foot + flat.reshape(len(x), N_JOINTS, 3)

    def jacobian_many(self, x: np.ndarray, activity: np.ndarray) -> np.ndarray:
        """jacobian for P keyframes at once: (P, 21, 21)."""
        return self.A[self._indices(activity)] @ _CENTRING + _RECENTRING

    def _indices(self, activity: np.ndarray) -> np.ndarray:
        a = np.asarray(activity, dtype=int)
        return np.where((a >= 0) & (a < len(self.A)), a, 0)


_RECENTRING = np.zeros((X_DIM, X_DIM))
"""S (21, 21): S vec(x) repeats n^3 for every joint."""
for _j in range(N_JOINTS):
    _RECENTRING[3 * _j:3 * _j + 3, 3 * CENTRE_JOINT:3 * CENTRE_JOINT + 3] = np.eye(3)
_CENTRING = np.eye(X_DIM) - _RECENTRING
"""C (21, 21): vec(x - n^3) = C vec(x)."""


def fit_centred_linear_prior(sequences: list[np.ndarray], activities: list[np.ndarray] | None = None,
                             n_activities: int = 5, ridge: float = 1e-6) -> CentredLinearPrior:
    """Ridge least squares of CentredLinearPrior on pairs (x_k, x_{k+1}) of joint sequences (K_i, 7, 3).

    Pairs with a NaN are dropped; an activity without pairs gets the pooled fit.
    """
    X, Y, codes = [], [], []
    for i, seq in enumerate(sequences):
        seq = np.asarray(seq, dtype=float)
        foot = seq[:-1, CENTRE_JOINT:CENTRE_JOINT + 1]
        x = (seq[:-1] - foot).reshape(len(seq) - 1, -1)
        y = (seq[1:] - foot).reshape(len(seq) - 1, -1)
        a = (np.zeros(len(seq), int) if activities is None else np.asarray(activities[i], int))[:-1]
        ok = np.all(np.isfinite(x), axis=1) & np.all(np.isfinite(y), axis=1)
        X.append(x[ok]), Y.append(y[ok]), codes.append(a[ok])
    X, Y, codes = np.concatenate(X), np.concatenate(Y), np.concatenate(codes)
    if len(X) < 2:
        raise ValueError("fit_centred_linear_prior: fewer than two finite keyframe pairs")

    def solve(x, y):
        # Least squares on [x 1] with a ridge on x (not the offset), minimum norm where rank-deficient
        # (the centring joint's own coordinates are always zero).
        xa = np.hstack([x, np.ones((len(x), 1))])
        reg = np.sqrt(ridge * len(x)) * np.eye(xa.shape[1])[:-1]
        W = np.linalg.lstsq(np.vstack([xa, reg]), np.vstack([y, np.zeros((len(reg), y.shape[1]))]), rcond=None)[0]
        return W[:-1].T, W[-1]

    pooled = solve(X, Y)
    A = np.empty((n_activities, X_DIM, X_DIM))
    b = np.empty((n_activities, X_DIM))
    for a in range(n_activities):
        sel = codes == a
        A[a], b[a] = solve(X[sel], Y[sel]) if sel.sum() > 2 * X_DIM else pooled
    log.debug("fitted a centred linear prior on %d pairs", len(X))
    return CentredLinearPrior(A=A, b=b)


class FixedActivities:
    """An ActivityClassifier that returns given labels (truth, or a previous pass) at the nearest time."""

    def __init__(self, t_s: np.ndarray, codes: np.ndarray):
        self.t_s = np.asarray(t_s, dtype=float)
        self.codes = np.asarray(codes, dtype=int)
        if self.t_s.shape != self.codes.shape or self.t_s.ndim != 1 or len(self.t_s) == 0:
            raise ValueError("FixedActivities: t_s and codes must be equally long, non-empty 1-D arrays")

    def classify(self, joints: np.ndarray, t_s: np.ndarray) -> np.ndarray:
        t = np.asarray(t_s, dtype=float)
        i = np.clip(np.searchsorted(self.t_s, t), 1, len(self.t_s) - 1) if len(self.t_s) > 1 else np.zeros(len(t), int)
        if len(self.t_s) > 1:
            i = np.where(np.abs(self.t_s[i - 1] - t) <= np.abs(self.t_s[i] - t), i - 1, i)
        return self.codes[i].copy()
