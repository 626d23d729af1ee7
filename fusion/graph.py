"""The factor graph solvers: batch Levenberg-Marquardt over the recording, and a fixed-lag window.

Batch (offline default): Levenberg-Marquardt driven from Python on gtsam's linearisation: linearise,
add damping lambda I on every variable, solve (multifrontal Cholesky in keyframe order, the lengths
and the progression scale last), retract, accept the step if the error fell, with Nielsen's damping update; stop when an
accepted step lowers the error by less than relative_tolerance. gtsam's own optimizers call the
Python factors through a copy of the whole Values, which is far slower (DESIGN.md "Factor graph").
Before each linearisation or error evaluation the custom factors' residuals and Jacobians of all
keyframes are computed in one vectorised batch (factors.BatchEvaluation), which the factors' error
functions hand to gtsam. With a classifier, the Koopman factors' activities are classified once per
outer iteration on the current estimate and held fixed while linearising (paper IV-B); the same labels
switch the trunk factors on where the body walks or stands (factors.trunk_factors). A prior of order 2
(fusion.prior.prior_order; the constant-velocity prior) gives factors on three keyframes k - 1, k, k + 1
instead of two, and no progression scale. The Koopman
factors of an order-1 prior share one progression scale (factors.progression_steps), a variable like the lengths: the
keyframes the camera measures well set the participant's pace, which carries the far ones. After solving,
depth samples further than depth_gate_sigma of their sigma from the solution are dropped and the graph
solved again (at most twice): past ~12 m the few depth samples left are often another surface, and
with nothing else placing the person in depth they would pull the whole body towards the camera.

Fixed lag (online): gtsam's IncrementalFixedLagSmoother (iSAM2, relinearize threshold from the
config) over a window of K keyframes, fed one keyframe at a time (FixedLagGraph.step, which reads
nothing after its keyframe; solve_fixed_lag drives it over a recording); keyframe k is reported when
it leaves the window, so every estimate has seen K - 1 keyframes after it (the last K: the final
window). New keyframes start from the forward (causal) EKF guess. The custom factors' rows of one
update come from one batch over the window (factors.WindowEvaluation). The IMU mounting calibration
uses the whole recording in both modes (an online system would calibrate on a first stretch). iSAM2
has no damping: keep rotation_anchor_sigma_rad > 0, or the unseen link twists make the system singular.

Any subset of the four IMUs works, none included (camera + Koopman prior only). Batch joint sigmas
(config.marginals) come from the marginal covariances of the graph linearised at the solution, by one
block-banded factorisation (marginal_covariances; gtsam.Marginals gives the same, ~30 ms per keyframe).
A graph solved in segments gets each segment's (lengths held by the segments' tight prior). In the
fixed lag they come from the smoother's joint marginal of each keyframe leaving the window
(fixed_lag_sigma).
"""

from __future__ import annotations

import contextlib
import ctypes
import logging
import time
from dataclasses import dataclass, field, replace
from typing import NamedTuple

import gtsam
import numpy as np

from fusion import factors as fa
from fusion.inputs import FusionInputs
from fusion.kinematics import so3_exp, so3_log, state_jacobian
from fusion.prior import ActivityClassifier, MotionPrior, checked_activities, prior_order
from pipeline.core.config import GraphConfig
from pipeline.core.records import ACTIVITIES, ImuStream, _Frozen, frame_steps, runs, true_runs
from pipeline.core.skeleton import LINK_NAMES, LINKS, N_JOINTS, N_LINKS, forward_kinematics

log = logging.getLogger(__name__)

WALKING, STANDING, SITTING = (ACTIVITIES.index(a) for a in ("walking", "standing", "sitting"))
TRANSITIONS = (ACTIVITIES.index("standing_up"), ACTIVITIES.index("sitting_down"))


@dataclass(frozen=True)
class GraphResult(_Frozen):
    """The fused skeleton for K keyframes."""

    t_s: np.ndarray
    """(K,)"""
    root_m: np.ndarray
    """(K, 3)"""
    R_world_link: np.ndarray
    """(K, 6, 3, 3)"""
    lengths_m: np.ndarray
    """(6,)"""
    joints_m: np.ndarray
    """(K, 7, 3) forward kinematics of the estimate."""
    joint_sigma_m: np.ndarray | None
    """(K, 7, 3) marginal standard deviations of the joints, when computed."""
    activity: np.ndarray
    """(K,) activity codes the Koopman factors used last (-1 where none)."""
    imu: tuple[fa.ImuCalibration, ...]
    iterations: int
    """LM iterations (batch) or smoother updates (fixed lag)."""
    initial_error: float
    """Graph error at the initial guess (0.5 sum of squared whitened residuals, robust)."""
    final_error: float
    converged: bool
    mode: str
    timings_s: dict = field(default_factory=dict)
    """Wall time of the parts: calibrate, build, linearize, solve, error, classify, total."""
    depth_rejected: np.ndarray | None = None
    """(K, 7) bool: depth samples the batch solver's gate dropped (None: no gate ran)."""
    progression_scale: float | None = None
    """The Koopman factors' estimated progression scale s (fusion.factors.progression_steps); None: none."""
    roll_velocity_m_s: np.ndarray | None = None
    """(2,) the heel rolls' estimated ankle velocity, forward and up (fusion.factors.ROLL_KEY); None: none."""
    segments: tuple[tuple[int, int], ...] = ()
    """Batch: the keyframe ranges [first, stop) solved apart when the check (check_cost_ratio) found the whole
    solution worse than its initial guess in view and the segments did better; () when solved as one."""
    notes: tuple[str, ...] = ()
    """Warnings about the solution (the check's), for the outputs' notes."""
    joint_cov_m2: np.ndarray | None = None
    """(K, 21, 21) marginal covariance of each keyframe's joint coordinates (joint-major), when computed."""


# --- BLAS threads -------------------------------------------------------------------------------------


def _openblas_handles() -> list[tuple[ctypes._CFuncPtr, ctypes._CFuncPtr]]:
    """(get, set) thread-count functions of every OpenBLAS this process has loaded (Linux)."""
    try:
        with open("/proc/self/maps") as maps:
            paths = sorted({line.split()[-1] for line in maps if "openblas" in line.lower() and "/" in line})
    except OSError:
        return []
    handles = []
    for path in paths:
        try:
            lib = ctypes.CDLL(path)
        except OSError:
            continue
        for suffix in ("64_", "_64_", ""):
            for prefix in ("scipy_openblas", "openblas"):
                get = getattr(lib, f"{prefix}_get_num_threads{suffix}", None)
                put = getattr(lib, f"{prefix}_set_num_threads{suffix}", None)
                if get is not None and put is not None:
                    handles.append((get, put))
                    break
            else:
                continue
            break
    return handles


@contextlib.contextmanager
def blas_threads(threads: int | None):
    """BLAS on `threads` threads inside the block (None: unchanged; threadpoolctl if installed, else
    OpenBLAS via ctypes); yields the thread count before it (None where no BLAS was found)."""
    if threads is None:
        yield None
        return
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:
        threadpool_limits = None
    if threadpool_limits is not None:
        with threadpool_limits(limits=threads, user_api="blas") as limiter:
            yield limiter.get_original_num_threads().get("blas")
        return
    handles = _openblas_handles()
    previous = [get() for get, _ in handles]
    for _, put in handles:
        put(threads)
    try:
        yield max(previous, default=None)
    finally:
        for (_, put), n in zip(handles, previous, strict=True):
            put(n)


def single_threaded_blas():
    """BLAS pinned to one thread inside the block (blas_threads(1)).

    Measured in this project: two BLAS threads on two shared cores made banded solves 5x slower. The
    ST-GCN's relabelling inside the solve is the exception: its large matrix products run 1.4x faster on
    two (solve_batch gives it the threads from before the block).
    """
    return blas_threads(1)


# --- building ----------------------------------------------------------------------------------------


def _initial_values(root_m: np.ndarray, R_world_link: np.ndarray, lengths_m: np.ndarray, ks,
                    progression: bool, roll: bool = False) -> gtsam.Values:
    values = gtsam.Values()
    for k in ks:
        fa.insert_keyframe(values, k, root_m[k], R_world_link[k])
    values.insert(fa.LENGTHS_KEY, np.asarray(lengths_m, dtype=float))
    if progression:
        values.insert(fa.PROGRESSION_KEY, np.ones(1))
    if roll:
        values.insert(fa.ROLL_KEY, np.zeros(2))
    return values


def progression_used(config: GraphConfig, prior: MotionPrior | None) -> bool:
    """Whether the graph estimates a progression scale for its Koopman factors (never for a prior of order 2,
    which reads the pace from two keyframes: koopman_progression_sigma does not apply to it)."""
    return (config.use_koopman and prior is not None and config.koopman_progression_sigma > 0
            and prior_order(prior) == 1)


def read_progression(values: gtsam.Values) -> float:
    return float(values.atVector(fa.PROGRESSION_KEY)[0])


def read_roll(values: gtsam.Values) -> np.ndarray | None:
    """The heel rolls' velocity (2,) (fusion.factors.ROLL_KEY), None where not estimated."""
    return values.atVector(fa.ROLL_KEY) if values.exists(fa.ROLL_KEY) else None


def calibrate_imus(inputs: FusionInputs, initial, config: GraphConfig) -> tuple[fa.ImuCalibration, ...]:
    """Calibrate every IMU of the inputs against an initial guess (R_world_link (K, 6, 3, 3); its
    joint_sigma_m (K, 7, 3) and lengths_m weigh the keyframes when it has them, as an EkfResult does)."""
    if not config.use_imu:
        return ()
    R = np.asarray(initial.R_world_link)
    sigma = getattr(initial, "joint_sigma_m", None)
    joints = forward_kinematics(np.asarray(initial.root_m), R, np.asarray(initial.lengths_m))
    out = []
    for imu in inputs.imus:
        parent, child = LINKS[imu.link]
        direction_sigma = None
        if sigma is not None:
            var = np.sum(sigma[:, parent] ** 2, axis=1) + np.sum(sigma[:, child] ** 2, axis=1)
            direction_sigma = np.sqrt(var) / max(float(initial.lengths_m[imu.link]), 1e-3)
        midpoint = 0.5 * (joints[:, parent] + joints[:, child])  # where a leg IMU sits, about
        out.append(fa.calibrate_imu(imu, inputs.t_s, R, config, direction_sigma, midpoint))
    return tuple(out)


def unseen_stretches(inputs: FusionInputs, min_s: float) -> list[tuple[int, int]]:
    """The runs [a, b) of keyframes with no keypoint and no depth at all that last at least min_s, from
    the last keyframe seen before them to the first seen after (or their own span at either end)."""
    seen = np.isfinite(inputs.uv_px[..., 0]).any(axis=1) | np.isfinite(inputs.depth_m).any(axis=1)
    t, K = inputs.t_s, len(seen)
    return [(int(a), int(b)) for a, b in true_runs(~seen) if t[min(b, K - 1)] - t[max(a - 1, 0)] >= min_s]


def bridged_rotations(R_world_link: np.ndarray, imus: tuple[fa.ImuCalibration, ...],
                      stretches: list[tuple[int, int]]) -> np.ndarray:
    """R_world_link (K, 6, 3, 3) with each IMU link's rotations over the unseen stretches [a, b) its gyro's:
    integrated forward from keyframe a - 1 and backward from keyframe b (the ones seen either side), and
    blended along the stretch on the geodesic from the forward to the backward one (weight growing from 0
    at a - 1 to 1 at b); one-sided at the recording's start or end. Links without an IMU, and IMUs that
    do not cover the whole stretch, keep R_world_link's."""
    R = np.array(R_world_link, dtype=float)
    K = len(R)
    for a, b in stretches:
        lo, hi = a - 1, b  # the keyframes seen before and after; -1 or K where there is none
        first, last = max(lo, 0), min(hi, K - 1)
        for imu in imus:
            if not imu.covered[first:last].all():
                continue
            delta = imu.delta_R_link[first:last]
            forward = [R[first, imu.link]]
            for d in delta:
                forward.append(forward[-1] @ d)
            backward = [R[last, imu.link]]
            for d in delta[::-1]:
                backward.append(backward[-1] @ d.T)
            forward, backward = np.stack(forward), np.stack(backward[::-1])
            if lo < 0:
                weight = np.ones(len(forward))
            elif hi >= K:
                weight = np.zeros(len(forward))
            else:
                weight = np.linspace(0.0, 1.0, len(forward))
            between = so3_log(np.swapaxes(forward, 1, 2) @ backward)
            R[a:b, imu.link] = (forward @ so3_exp(weight[:, None] * between))[a - first:b - first]
    return R


def imu_factors(imus: tuple[fa.ImuCalibration, ...], k: int, config: GraphConfig) -> list:
    """The IMU between-rotation factors from keyframe k - 1 to k."""
    return [fa.imu_factor(k - 1, imu.link, imu.delta_R_link[k - 1], imu.sigma_rad[k - 1] / np.sqrt(config.imu_weight),
                          fa.robust_k(config)) for imu in imus if imu.covered[k - 1]]


def keyframe_factors(inputs: FusionInputs, k: int, config: GraphConfig, imus: tuple[fa.ImuCalibration, ...],
                     camera: fa.Camera, contact: ContactWeights | None,
                     batch: fa.BatchEvaluation | fa.WindowEvaluation | None = None,
                     pixel_sigma_scale: float = 1.0) -> list:
    """The factors that arrive with keyframe k: its camera factor, and the IMU and contact factors
    from k - 1 to k (the Koopman factor and the priors are added apart); `contact` holds the contact
    factors' weights (contact_weights). With `batch`, the custom factors read their rows from it (its
    measurement covers all keyframes)."""
    factors = []
    if config.use_image or config.use_depth:
        if isinstance(batch, fa.BatchEvaluation):
            factors.append(fa.camera_factor(k, batch.measurement, camera, batch))
        else:
            measurement = fa.camera_measurement_at(inputs, k, config)
            if pixel_sigma_scale != 1.0:
                measurement = measurement._replace(w_uv=measurement.w_uv / pixel_sigma_scale)
            factors.append(fa.camera_factor(k, measurement, camera, batch))
    if k == 0:
        return factors
    factors += imu_factors(imus, k, config)
    if config.use_contact and contact is not None:
        factors += contact_pair_factors(contact, k, inputs.t_s, config, batch)
    return factors


def person_depth(camera: fa.Camera, root_m: np.ndarray) -> np.ndarray:
    """(...) depth from the camera of the root joint (the sternum) at root_m (..., 3): the distance
    factors.far_sigma_scale scales the keypoints' pixel sigmas at."""
    return camera.pose.to_camera(np.asarray(root_m, dtype=float))[..., 2]


BRIDGED_CONTACT_P = 0.9
"""contact_weights holds a short break only between two contacts that each reach this P somewhere: a
flicker just over contact_min_probability inside a swing (the foot at 1 m/s) is no contact to hold."""


class ContactWeights(NamedTuple):
    """The contact factors' weights per keyframe and foot, and where the heel rolls."""

    weight: np.ndarray
    """(K, 2)"""
    rolling: np.ndarray
    """(K, 2) bool: keyframes in the last contact_roll_s of a contact that ends."""


def contact_weights(contact_probability: np.ndarray | None, t_s: np.ndarray, config: GraphConfig
                    ) -> ContactWeights | None:
    """The contact factors' weights (K, 2): P(contact) above contact_min_probability (else 0), held through
    breaks shorter than contact_min_swing_s (from the last keyframe in contact to the next) between two
    confident contacts (BRIDGED_CONTACT_P), and in the last contact_roll_s of each contact that ends, where
    the heel rolls off and the ankle (the skeleton's foot joint) moves forward and up, scaled to a sigma of
    contact_roll_sigma_m instead of contact_sigma_m; and those rolling keyframes."""
    if contact_probability is None:
        return None
    p = np.nan_to_num(np.asarray(contact_probability, dtype=float))
    on = p > config.contact_min_probability
    weight = np.where(on, p, 0.0)
    rolling = np.zeros(p.shape, bool)
    if config.contact_min_swing_s > 0:
        for foot in range(p.shape[1]):
            contacts = true_runs(on[:, foot])
            for before, after in zip(contacts[:-1], contacts[1:]):
                a, b = before[1], after[0]  # the break: keyframes a .. b - 1
                confident = min(p[slice(*before), foot].max(), p[slice(*after), foot].max()) >= BRIDGED_CONTACT_P
                if confident and t_s[b] - t_s[a - 1] < config.contact_min_swing_s - fa.TIME_TOLERANCE_S:
                    on[a:b, foot] = True
                    weight[a:b, foot] = min(p[a - 1, foot], p[b, foot])
    if config.contact_roll_s > 0:
        scale = (config.contact_sigma_m / config.contact_roll_sigma_m) ** 2
        for foot in range(p.shape[1]):
            for a, b in true_runs(on[:, foot]):  # keyframes a .. b - 1 in contact
                if b < len(p):  # one that lasts to the end has not ended
                    rolling[a:b, foot] = t_s[a:b] > t_s[b - 1] - config.contact_roll_s + fa.TIME_TOLERANCE_S
                    weight[a:b, foot] = np.where(rolling[a:b, foot], scale * weight[a:b, foot], weight[a:b, foot])
    return ContactWeights(weight, rolling)


def roll_used(config: GraphConfig) -> bool:
    """Whether the graph estimates the heel rolls' velocity (fusion.factors.ROLL_KEY)."""
    return config.use_contact and config.contact_roll_s > 0 and config.contact_roll_speed_sigma_m_s > 0


def contact_pair_factors(contact: ContactWeights, k: int, t_s: np.ndarray, config: GraphConfig,
                         batch: fa.BatchEvaluation | fa.WindowEvaluation | None, first: int = 0) -> list:
    """The contact factors from keyframe k - 1 to k, from the weights of keyframes first .. (`contact`)."""
    factors = []
    for foot in range(2):
        both = min(contact.weight[k - 1 - first, foot], contact.weight[k - first, foot])
        if both > 0:
            rolls = roll_used(config) and contact.rolling[k - first, foot]
            factors.append(fa.contact_factor(k - 1, foot, float(both), config, batch,
                                             float(t_s[k] - t_s[k - 1]) if rolls else 0.0))
    return factors


def prior_factors(root_m: np.ndarray, R_world_link: np.ndarray, lengths_m: np.ndarray, ks, first: bool,
                  config: GraphConfig) -> list:
    """Weak priors: lengths and first keyframe (when `first`), and rotation anchors for keyframes ks."""
    factors = []
    if first:
        factors.append(fa.length_prior(lengths_m, config.length_prior_sigma_m))
        factors += fa.keyframe_prior(ks[0], root_m[ks[0]], R_world_link[ks[0]], config.first_root_sigma_m,
                                     config.first_rotation_sigma_rad)
    if config.rotation_anchor_sigma_rad > 0:
        for k in ks:
            factors += fa.rotation_anchor(k, R_world_link[k], config.rotation_anchor_sigma_rad,
                                          tilt_sigma_rad=config.rotation_anchor_tilt_sigma_rad)
    return factors


def _graph(factors) -> gtsam.NonlinearFactorGraph:
    graph = gtsam.NonlinearFactorGraph()
    for f in factors:
        graph.add(f)
    return graph


def still_posture(inputs: FusionInputs, imus: tuple[fa.ImuCalibration, ...], config: GraphConfig,
                  at: int | None = None, period_s: float | None = None) -> np.ndarray:
    """(K,) int8 activity codes of the keyframes where every IMU is quiet (factors.keyframe_gravity with
    standing_quiet_acc_m_s2 and calibration_quiet_gyro_rad_s): STANDING where both thighs lie within
    config.standing_max_thigh_tilt_deg of vertical, SITTING where both tilt more than
    config.sitting_min_thigh_tilt_deg from it (the accelerometer's up through the calibrated mounting
    against the link, which points from hip to knee); -1 elsewhere, and everywhere without both thigh
    IMUs. With `at`, keyframe `at` alone ((1,)), from the IMU samples within half a frame period_s of it
    (default: the median keyframe interval)."""
    t_s = inputs.t_s if at is None else inputs.t_s[at:at + 1]
    posture = np.full(len(t_s), -1, np.int8)
    if period_s is None:
        period_s = float(np.median(np.diff(inputs.t_s)))
    thighs = {LINK_NAMES.index("r_thigh"), LINK_NAMES.index("l_thigh")}
    stand, sit = config.standing_max_thigh_tilt_deg, config.sitting_min_thigh_tilt_deg
    if (stand <= 0 and sit <= 0) or not thighs <= {imu.link for imu in imus}:
        return posture
    streams = {imu.stream.sensor: imu.stream for imu in inputs.imus}
    quiet = np.ones(len(t_s), bool)
    upright = np.full(len(t_s), stand > 0)
    level = np.full(len(t_s), sit > 0)
    for imu in imus:
        stream = streams[imu.sensor]
        if at is not None:  # the samples near the keyframe only (keyframe_gravity sums the whole stream)
            a, b = np.searchsorted(stream.t_s, [t_s[0] - period_s, t_s[0] + period_s])
            stream = ImuStream(stream.sensor, stream.t_s[a:b], stream.gyro_rad_s[a:b], stream.acc_m_s2[a:b])
        up_sensor, still = fa.keyframe_gravity(stream, t_s, config.standing_quiet_acc_m_s2,
                                               config.calibration_quiet_gyro_rad_s, period_s)
        quiet &= still
        if imu.link in thighs:
            down_along_link = -(up_sensor @ imu.R_link_sensor.T)[:, 2]
            upright &= down_along_link >= np.cos(np.deg2rad(stand))
            level &= down_along_link <= np.cos(np.deg2rad(sit))
    posture[quiet & upright] = STANDING
    posture[quiet & level] = SITTING
    return posture


def _activities(inputs: FusionInputs, joints: np.ndarray, t_s: np.ndarray, classifier: ActivityClassifier | None,
                index: np.ndarray, posture: np.ndarray | None = None, min_transition_s: float = 0.0,
                last: bool = False) -> np.ndarray:
    """Activity codes for keyframes `index`: the classifier's on joints (n, 7, 3), else the inputs', else 0;
    where `posture` (K,) (still_posture) says the body stands or sits still, walking and the other of the
    two are that posture; no stand-up or sit-down shorter than min_transition_s (drop_short_transitions).
    With `last`, the code of the last of them alone ((1,); no transition dropped)."""
    picked = index[-1:] if last else index
    if classifier is not None:
        codes = checked_activities(classifier, joints, t_s, last)
    elif inputs.activity is not None:
        codes = inputs.activity[picked]
    else:
        codes = np.zeros(len(picked), int)
    codes = np.where(codes < 0, 0, codes)
    if posture is not None:
        for held, other in ((STANDING, SITTING), (SITTING, STANDING)):
            codes = np.where((posture[picked] == held) & np.isin(codes, (WALKING, other)), held, codes)
    return drop_short_transitions(codes, t_s[-1:] if last else t_s, min_transition_s)


def drop_short_transitions(codes: np.ndarray, t_s: np.ndarray, min_s: float) -> np.ndarray:
    """Codes (n,) with every run of standing_up or sitting_down that lasts less than min_s seconds (its
    first keyframe to the next run's) relabelled with the first run after it that stays. The last run
    stays: it may still be going on (a fixed-lag window's end)."""
    out = np.array(codes)
    starts, stops = runs(out)
    label = out[-1]
    for start, stop in zip(starts[-2::-1], stops[-2::-1]):  # backwards, so `label` is the next run that stays
        if out[start] in TRANSITIONS and t_s[stop] - t_s[start] < min_s:
            out[start:stop] = label
        else:
            label = out[start]
    return out


def read_estimate(values: gtsam.Values, ks) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Root (n, 3), rotations (n, 6, 3, 3), lengths (6,) of keyframes ks from values."""
    root = np.array([values.atPoint3(fa.root_key(k)) for k in ks]).reshape(-1, 3)
    R = np.array([[values.atRot3(fa.rot_key(k, i)).matrix() for i in range(N_LINKS)] for k in ks])
    return root, R.reshape(-1, N_LINKS, 3, 3), values.atVector(fa.LENGTHS_KEY)


def _joint_sigmas(graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, K: int) -> np.ndarray:
    """(K, 7, 3) joint standard deviations from gtsam.Marginals (slow: ~30 ms per keyframe); the reference
    that marginal_covariances is tested against."""
    marginals = gtsam.Marginals(graph, values)
    _, R, lengths = read_estimate(values, range(K))
    cov = np.array([marginals.jointMarginalCovariance(gtsam.KeyVector(fa.keyframe_keys(k) + [fa.LENGTHS_KEY]))
                    .fullMatrix() for k in range(K)])
    return joint_sigmas(joint_covariances(cov, R, lengths))


KEYFRAME_DIM = 3 + 3 * N_LINKS
"""Tangent dimension of one keyframe's state: root, then the six link rotations."""


def marginal_covariances(linear: gtsam.GaussianFactorGraph, K: int) -> np.ndarray:
    """(K, 27, 27) joint marginal covariance of each keyframe's [root, rotations 0..5] and the lengths, from
    the linearised graph `linear` (graph.linearize at the solution): the same as gtsam.Marginals'
    jointMarginalCovariance (tests check to 1e-6), from one sparse pass.

    The information matrix H = A^T A (A: the whitened sparse Jacobian) is block-banded in keyframe order
    (factors span at most w neighbouring keyframes: blocks of w keyframes make it block-tridiagonal) with
    a dense border: the lengths, the progression scale and the roll velocity. The banded part B is factored
    once (block LDL^T), its block diagonal inverted by the backward recursion Sigma_i = D_i^-1 + L_i^T Sigma_{i+1} L_i
    (Takahashi), and the border enters through its Schur complement S = H_cc - C^T B^-1 C:
    cov = B^-1 + (B^-1 C) S^-1 (B^-1 C)^T, cov(., border) = -(B^-1 C) S^-1, cov(border) = S^-1.
    With a robust (Huber) loss these are the marginals of the reweighted linearisation GTSAM builds (each
    residual's whitened rows scaled by the square root of its Huber weight at the solution), as
    gtsam.Marginals gives them too. Raises np.linalg.LinAlgError when H is singular.
    """
    from scipy import linalg, sparse

    triplets = linear.sparseJacobian_()
    rows, cols, vals = triplets[0].astype(int) - 1, triplets[1].astype(int) - 1, triplets[2]
    keys = sorted(linear.keys())  # sparseJacobian_'s columns: the keys in order, each its dimension
    border_dims = {key: d for key, d in ((fa.LENGTHS_KEY, N_LINKS), (fa.PROGRESSION_KEY, 1), (fa.ROLL_KEY, 2))
                   if key in keys}
    dims = {key: border_dims.get(key, 3) for key in keys}
    n_border = sum(border_dims.values())
    n_state = K * KEYFRAME_DIM
    where = {}  # key -> first column in keyframe order (k: root, rotations), then L, s and v
    for k in range(K):
        for i, key in enumerate(fa.keyframe_keys(k)):
            where[key] = k * KEYFRAME_DIM + 3 * i
    start = n_state
    for key, d in border_dims.items():
        where[key] = start
        start += d
    if len(keys) != 7 * K + len(border_dims) or fa.LENGTHS_KEY not in dims:
        raise ValueError(f"marginal_covariances: the graph has {len(keys)} variables, not those of {K} keyframes")
    column = np.empty(sum(dims[key] for key in keys), int)
    start = 0
    for key in keys:
        column[start:start + dims[key]] = where[key] + np.arange(dims[key])
        start += dims[key]
    inside = cols < len(column)  # the last column is b
    rows, cols, vals = rows[inside], column[cols[inside]], vals[inside]
    n = n_state + n_border
    A = sparse.csc_matrix((vals, (rows, cols)), shape=(int(rows.max()) + 1, n))
    H = (A.T @ A).tocoo()
    i, j, h = H.row, H.col, H.data
    state = (i < n_state) & (j < n_state)
    w = max(1, int(np.max(np.abs(i[state] // KEYFRAME_DIM - j[state] // KEYFRAME_DIM), initial=0)))
    m = w * KEYFRAME_DIM
    nb = -(-K // w)
    diag = np.zeros((nb, m, m))
    pad = np.arange(n_state, nb * m)  # past keyframe K (K not a multiple of w): decoupled unit variables
    diag[pad // m, pad % m, pad % m] = 1.0
    lower = np.zeros((nb, m, m))  # H[block b + 1, block b]
    border = np.zeros((nb, m, n_border))
    bi, bj = i // m, j // m
    same = state & (bi == bj)
    np.add.at(diag, (bi[same], i[same] % m, j[same] % m), h[same])
    below = state & (bi == bj + 1)
    np.add.at(lower, (bj[below], i[below] % m, j[below] % m), h[below])
    right = (i < n_state) & (j >= n_state)
    np.add.at(border, (bi[right], i[right] % m, j[right] - n_state), h[right])
    corner = np.zeros((n_border, n_border))
    inner = (i >= n_state) & (j >= n_state)
    np.add.at(corner, (i[inner] - n_state, j[inner] - n_state), h[inner])

    # block LDL^T of the banded part, and Y = L^-1 C on the way
    factors, gain = [], np.zeros((nb, m, m))  # gain[b] = L_{b+1,b} = H_{b+1,b} D_b^-1
    Y = border.copy()
    D = diag[0]
    for b in range(nb):
        c = linalg.cho_factor(D, lower=True, check_finite=False)
        factors.append(c)
        if b + 1 < nb:
            gain[b] = linalg.cho_solve(c, lower[b].T, check_finite=False).T
            D = diag[b + 1] - gain[b] @ lower[b].T
            Y[b + 1] -= gain[b] @ Y[b]
    X = np.empty_like(Y)  # B^-1 C
    Sigma = np.empty((nb, m, m))  # block diagonal of B^-1
    for b in range(nb - 1, -1, -1):
        d_inv = linalg.cho_solve(factors[b], np.eye(m), check_finite=False)
        X[b] = d_inv @ Y[b]
        Sigma[b] = d_inv
        if b + 1 < nb:
            X[b] -= gain[b].T @ X[b + 1]
            Sigma[b] += gain[b].T @ Sigma[b + 1] @ gain[b]
    S = corner - np.einsum("bmi,bmj->ij", border, X)
    P = linalg.cho_solve(linalg.cho_factor(S, lower=True, check_finite=False), np.eye(n_border), check_finite=False)
    XP = X @ P  # (nb, m, n_border)
    block_cov = Sigma + XP @ np.swapaxes(X, 1, 2)
    XP_k = XP.reshape(nb * w, KEYFRAME_DIM, n_border)[:K, :, :N_LINKS]
    cov = np.empty((K, KEYFRAME_DIM + N_LINKS, KEYFRAME_DIM + N_LINKS))
    for r in range(w):  # each keyframe's own diagonal sub-block of its block of w
        ks = np.arange(r, K, w)
        cov[ks, :KEYFRAME_DIM, :KEYFRAME_DIM] = block_cov[ks // w][:, r * KEYFRAME_DIM:(r + 1) * KEYFRAME_DIM,
                                                                  r * KEYFRAME_DIM:(r + 1) * KEYFRAME_DIM]
    cov[:, :KEYFRAME_DIM, KEYFRAME_DIM:] = -XP_k
    cov[:, KEYFRAME_DIM:, :KEYFRAME_DIM] = -np.swapaxes(XP_k, 1, 2)
    cov[:, KEYFRAME_DIM:, KEYFRAME_DIM:] = P[:N_LINKS, :N_LINKS]
    return cov


def joint_covariances(cov: np.ndarray, R_world_link: np.ndarray, lengths_m: np.ndarray) -> np.ndarray:
    """(K, 21, 21) covariance of each keyframe's joints (joint-major, x y z) from the state covariances cov
    (K, 27, 27) (marginal_covariances), propagated through forward kinematics at rotations (K, 6, 3, 3) and
    lengths (6,)."""
    J = state_jacobian(R_world_link, lengths_m)  # (K, 21, 27)
    return J @ cov @ np.swapaxes(J, 1, 2)


def joint_sigmas(joint_cov: np.ndarray) -> np.ndarray:
    """(K, 7, 3) joint standard deviations from their covariances (K, 21, 21)."""
    return np.sqrt(np.clip(np.diagonal(joint_cov, 0, 1, 2), 0.0, None)).reshape(-1, N_JOINTS, 3)


# --- batch --------------------------------------------------------------------------------------------


class _Damping:
    """lambda I on every variable as unit JacobianFactors, for lambda on a grid of 4 steps per decade
    (cached: building them costs about half a linear solve)."""

    STEPS_PER_DECADE = 4

    def __init__(self, dims: dict[int, int]):
        self.dims = dims
        self.cache: dict[int, gtsam.GaussianFactorGraph] = {}

    def snap(self, lam: float) -> float:
        """The grid value nearest lam."""
        return 10.0 ** (round(np.log10(lam) * self.STEPS_PER_DECADE) / self.STEPS_PER_DECADE)

    def __call__(self, lam: float) -> gtsam.GaussianFactorGraph:
        step = int(round(np.log10(lam) * self.STEPS_PER_DECADE))
        if step not in self.cache:
            graph = gtsam.GaussianFactorGraph()
            s = float(np.sqrt(10.0 ** (step / self.STEPS_PER_DECADE)))
            by_dim: dict[int, list[int]] = {}
            for key, d in self.dims.items():
                by_dim.setdefault(d, []).append(key)
            for d, keys in by_dim.items():  # three variables per (block-diagonal) factor: fewer to eliminate
                for i in range(0, len(keys), 3):
                    group = keys[i:i + 3]
                    rows = d * len(group)
                    args = []
                    for j, key in enumerate(group):
                        A = np.zeros((rows, d))
                        A[j * d:(j + 1) * d] = s * np.eye(d)
                        args += [key, A]
                    graph.add(gtsam.JacobianFactor(*args, np.zeros(rows), gtsam.noiseModel.Unit.Create(rows)))
            if len(self.cache) > 24:
                self.cache.clear()
            self.cache[step] = graph
        return self.cache[step]


class _Problem:
    """The batch graph: custom factors batched, the IMU factors rebuilt per calibration, the Koopman
    and trunk factors rebuilt per activity labelling."""

    def __init__(self, inputs: FusionInputs, initial_state, config: GraphConfig, prior: MotionPrior | None):
        K = inputs.n_keyframes
        root0, R0, L0 = initial_state
        self.K, self.config, self.prior = K, config, prior
        camera = fa.Camera(inputs.intrinsics, inputs.camera_pose, config.min_depth_m)
        uses_camera = config.use_image or config.use_depth
        self.batch = fa.BatchEvaluation(camera, fa.camera_measurements(inputs, config) if uses_camera else None)
        self._w_uv = None if self.batch.measurement is None else self.batch.measurement.w_uv.copy()
        self.far = (config.use_image and config.image_far_m > 0 and self._w_uv is not None
                    and bool(np.any(person_depth(camera, root0) > config.image_far_m)))
        if self.far:
            self.set_person_depth(person_depth(camera, root0))
        contact = contact_weights(inputs.contact_probability, inputs.t_s, config)
        factors = []
        for k in range(K):
            factors += keyframe_factors(inputs, k, config, (), camera, contact, self.batch)
        factors += prior_factors(root0, R0, L0, list(range(K)), True, config)
        self.static = _graph(factors)
        self.native_static = _graph(f for f in factors if not isinstance(f, gtsam.CustomFactor))
        self.dt_s = np.diff(inputs.t_s)
        self.koopman_steps = frame_steps(inputs.t_s)
        self.imu_graph = gtsam.NonlinearFactorGraph()
        self.koopman_graph = gtsam.NonlinearFactorGraph()
        self.trunk_graph = gtsam.NonlinearFactorGraph()
        self.koopman = config.use_koopman and prior is not None
        self.progression = progression_used(config, prior)
        if self.progression:
            self.static.add(fa.progression_prior(config.koopman_progression_sigma))
            self.native_static.add(fa.progression_prior(config.koopman_progression_sigma))
        self.roll = roll_used(config) and contact is not None
        if self.roll:
            self.static.add(fa.roll_prior(config.contact_roll_speed_sigma_m_s))
            self.native_static.add(fa.roll_prior(config.contact_roll_speed_sigma_m_s))
        self.ordering = gtsam.Ordering()
        dims = {}
        for k in range(K):
            for key in fa.keyframe_keys(k):
                self.ordering.push_back(key)
                dims[key] = 3
        self.ordering.push_back(fa.LENGTHS_KEY)
        dims[fa.LENGTHS_KEY] = N_LINKS
        if self.progression:
            self.ordering.push_back(fa.PROGRESSION_KEY)
            dims[fa.PROGRESSION_KEY] = 1
        if self.roll:
            self.ordering.push_back(fa.ROLL_KEY)
            dims[fa.ROLL_KEY] = 2
        self.damping = _Damping(dims)
        self.graph = self._assemble()

    def _assemble(self) -> gtsam.NonlinearFactorGraph:
        graph = gtsam.NonlinearFactorGraph(self.static)
        graph.push_back(self.imu_graph)
        graph.push_back(self.koopman_graph)
        graph.push_back(self.trunk_graph)
        self.native = gtsam.NonlinearFactorGraph(self.native_static)
        self.native.push_back(self.imu_graph)
        self.native.push_back(self.trunk_graph)
        return graph

    def set_imus(self, imus: tuple[fa.ImuCalibration, ...]) -> None:
        self.imu_graph = _graph(f for k in range(1, self.K) for f in imu_factors(imus, k, self.config))
        self.graph = self._assemble()

    def set_person_depth(self, depth_m: np.ndarray) -> None:
        """Scale the pixel sigmas by factors.far_sigma_scale at the person's depth (K,) (in place, as
        drop_depth does)."""
        self.batch.measurement.w_uv[:] = self._w_uv / fa.far_sigma_scale(depth_m, self.config)[:, None]

    def drop_depth(self, rejected: np.ndarray) -> None:
        """Zero the weight of the depth samples `rejected` (K, 7), restoring every other one. The per-keyframe
        camera factors hold views (CameraMeasurement.at) of the batch's arrays, so the change reaches them."""
        m = self.batch.measurement
        if not hasattr(self, "_w_depth"):
            self._w_depth = m.w_depth.copy()
        m.w_depth[:] = np.where(rejected, 0.0, self._w_depth)

    def set_activities(self, codes: np.ndarray) -> None:
        if not self.koopman:
            return
        config = self.config
        steps = self.koopman_steps
        self.batch.set_koopman(self.prior, codes, fa.koopman_weight(self.prior, config), fa.robust_k(config), steps)
        if prior_order(self.prior) == 2:  # k - 1, k -> k + 1: none for the first keyframe
            factors = (fa.koopman_factor(k, self.prior, codes[k], config, self.batch, steps[k], steps[k - 1])
                       for k in range(1, self.K - 1) if max(steps[k], steps[k - 1]) <= fa.MAX_KOOPMAN_STEPS)
        else:
            factors = (fa.koopman_factor(k, self.prior, codes[k], config, self.batch, steps[k])
                       for k in range(self.K - 1) if steps[k] <= fa.MAX_KOOPMAN_STEPS)
        self.koopman_graph = _graph(factors)
        self.trunk_graph = _graph(f for k in range(self.K - 1)
                                  for f in fa.trunk_factors(k, self.dt_s[k], codes[k], config))
        self.graph = self._assemble()

    def evaluate(self, values: gtsam.Values, jacobian: bool, state=None):
        """graph.linearize (jacobian) or graph.error at values (whose arrays `state` mirrors, when given),
        the custom factors batched: their error is summed from the batch, the built-in factors' by gtsam."""
        self.batch.evaluate(*(read_estimate(values, range(self.K)) if state is None else state), jacobian,
                            read_progression(values) if self.progression else None,
                            read_roll(values) if self.roll else None)
        try:
            if jacobian:
                return self.graph.linearize(values)
            return self.batch.error() + self.native.error(values)
        finally:
            self.batch.deactivate()


GATE_TOLERANCE_FACTOR = 30.0
"""With the depth gate on, the solve before the gate stops at this multiple of relative_tolerance."""


def depth_outliers(inputs: FusionInputs, joints_m: np.ndarray, gate_sigma: float,
                   pair_mean: np.ndarray | None = None) -> np.ndarray:
    """(K, 7) bool: depth samples further than gate_sigma of their sigma from the depth of joints (K, 7, 3);
    of a pair whose depths measure its mean only (pair_mean (K, 3), CameraMeasurement.pair_mixed) both,
    when their mean is that far from the joints'."""
    offset = 0.0 if inputs.depth_surface_offset_m is None else inputs.depth_surface_offset_m
    error = inputs.camera_pose.to_camera(joints_m)[..., 2] - offset - inputs.depth_m
    sigma = inputs.depth_sigma_m
    if pair_mean is not None:
        error, sigma = fa.pair_means(error, pair_mean), fa.pair_means(sigma, pair_mean)
    with np.errstate(invalid="ignore"):
        return np.abs(error) > gate_sigma * sigma


def _retract(values: gtsam.Values, state: tuple, delta: gtsam.VectorValues, K: int) -> tuple[gtsam.Values, tuple]:
    """values.retract(delta), and the same step on the arrays (root, R, L) that mirror values.

    The VectorValues stacks its keys in key order: L ('l'), the roots ('n'), the rotations ('r', keyframe
    by keyframe), which the arrays follow, then the progression scale ('s') and the roll velocity ('v') when
    there are; a check on two roots falls back to reading the values.
    """
    new = values.retract(delta)
    v = delta.vector()
    root, R, L = state
    n_state = N_LINKS + 3 * K + 3 * N_LINKS * K
    if v.size == n_state + int(new.exists(fa.PROGRESSION_KEY)) + 2 * int(new.exists(fa.ROLL_KEY)):
        L = L + v[:N_LINKS]
        root = root + v[N_LINKS:N_LINKS + 3 * K].reshape(K, 3)
        R = R @ so3_exp(v[N_LINKS + 3 * K:n_state].reshape(K, N_LINKS, 3))
        ends = (0, K - 1)
        if all(np.array_equal(root[k], new.atPoint3(fa.root_key(k))) for k in ends):
            return new, (root, R, L)
    return new, read_estimate(new, range(K))


def _levenberg_marquardt(problem: _Problem, values: gtsam.Values, config: GraphConfig, relabel, timings: dict,
                         resumed: bool = False, tolerance: float | None = None
                         ) -> tuple[gtsam.Values, float, float, int, bool]:
    """LM from Python on gtsam's linearisation, with Nielsen's damping update.

    A step is accepted when the error falls; the damping then shrinks by max(1/3, 1 - (2 rho - 1)^3),
    rho being the actual over the linear model's predicted decrease, and a rejected step multiplies it
    by nu (2, doubling on every further rejection). relabel(state) -> True when the Koopman activities
    changed (the error is then re-evaluated); it runs before every iteration but the first, and before
    that one too when `resumed` (from an earlier solve's solution, whose last step relabel has not
    seen). It stops when an accepted step lowers the error by less than `tolerance` (default
    config.relative_tolerance), or when two steps together, relabellings included, move it by less than
    that: labels flipping back and forth near an activity change re-weight the Koopman factors and raise
    the error again at every iteration, so the steps alone kept lowering it by more and LM went on to
    max_iterations. Returns values, initial and final error, iterations, converged.
    """
    tolerance = config.relative_tolerance if tolerance is None else tolerance
    state = read_estimate(values, range(problem.K))
    error = initial_error = problem.evaluate(values, False, state)
    lam, nu = config.lambda_initial, 2.0
    converged = small_before = False
    iterations = 0
    settled = [error]  # the error after each step (and at the start)
    for iterations in range(1, config.max_iterations + 1):
        relabelled = False
        if iterations > 1 or resumed:
            t = time.perf_counter()
            if relabel(state):
                error, relabelled = problem.evaluate(values, False, state), True
            timings["classify"] += time.perf_counter() - t
        t = time.perf_counter()
        linear = problem.evaluate(values, True, state)
        model_at_zero = linear.error(values.zeroVectors())
        timings["linearize"] += time.perf_counter() - t
        accepted = False
        while lam <= config.lambda_max:
            t = time.perf_counter()
            damped = gtsam.GaussianFactorGraph()
            damped.push_back(linear)
            damped.push_back(problem.damping(lam))
            try:
                delta = damped.optimize(problem.ordering)
            except RuntimeError as exc:  # gtsam's IndeterminateSystemException: too little damping for the
                if "Indeterminate linear system" not in str(exc):  # conditioning; a rejected step
                    raise
                timings["solve"] += time.perf_counter() - t
                log.debug("LM: the damped system at lambda %.1e is indeterminate; more damping", lam)
                lam = problem.damping.snap(lam * nu)
                nu *= 2.0
                continue
            trial, trial_state = _retract(values, state, delta, problem.K)
            predicted = model_at_zero - linear.error(delta)
            timings["solve"] += time.perf_counter() - t
            t = time.perf_counter()
            trial_error = problem.evaluate(trial, False, trial_state)
            timings["error"] += time.perf_counter() - t
            if np.isfinite(trial_error) and trial_error < error:
                step_lambda = lam
                rho = (error - trial_error) / max(predicted, 1e-300)
                lam *= max(1.0 / 3.0, 1.0 - (2.0 * min(rho, 1.0) - 1.0) ** 3)
                lam, nu = problem.damping.snap(max(lam, 1e-9)), 2.0
                accepted = True
                break
            lam = problem.damping.snap(lam * nu)
            nu *= 2.0
        if not accepted:
            converged = True  # no damping lowers the error: a (local) minimum
            break
        decrease = (error - trial_error) / max(error, 1e-300)  # by this step, on the current labels
        values, state, error = trial, trial_state, trial_error
        settled.append(error)
        # over the last two steps, relabellings included: labels that flip back and forth raise the error
        # again at every relabelling (LM never stopped on its steps' decrease) and leave it where it was two
        # steps before (a rise means the labels are still settling: go on)
        progress = (settled[-3] - error) / max(settled[-3], 1e-300) if len(settled) >= 3 else np.inf
        log.debug("LM iteration %d: error %.6g (-%.2e, over two steps -%.2e), lambda %.1e%s", iterations, error,
                  decrease, progress, lam, ", relabelled" if relabelled else "")
        # One heavily damped step that lowers the error little says nothing of convergence; two in a row do.
        settling = decrease < tolerance and (step_lambda <= config.lambda_initial or small_before)
        if settling or abs(progress) < tolerance:
            converged = True
            break
        small_before = decrease < tolerance
    return values, initial_error, error, iterations, converged


def solve_batch(inputs: FusionInputs, initial, config: GraphConfig, prior: MotionPrior | None = None,
                classifier: ActivityClassifier | None = None, compute_sigma: bool | None = None) -> GraphResult:
    """The batch factor graph over all K keyframes, solved by Levenberg-Marquardt (see module docs).

    `initial` has root_m (K, 3), R_world_link (K, 6, 3, 3), lengths_m (6,) (an EkfResult; its
    joint_sigma_m weighs the IMU calibration). The Koopman factors need `prior` (and
    config.use_koopman); activities come from `classifier`, else inputs.activity, else 0, and are
    standing or sitting where the IMUs say the body stands or sits still (still_posture). With
    depth_gate_sigma, depth samples far off the solution are dropped and the graph solved again
    from it; with calibration_refinements, IMU mountings calibrated here are re-fitted on the
    solution and the graph solved again from it. compute_sigma (default config.marginals): the joints'
    marginal sigmas (marginal_covariances) at the solution, in joint_sigma_m.
    """
    start = time.perf_counter()
    timings = dict.fromkeys(("calibrate", "build", "linearize", "solve", "error", "classify"), 0.0)
    K = inputs.n_keyframes
    root0, R0, L0 = (np.asarray(initial.root_m), np.asarray(initial.R_world_link), np.asarray(initial.lengths_m))
    if root0.shape != (K, 3) or R0.shape != (K, N_LINKS, 3, 3) or L0.shape != (N_LINKS,):
        raise ValueError(f"solve_batch: initial guess shapes {root0.shape}, {R0.shape}, {L0.shape} do not fit K={K}")
    with single_threaded_blas() as threads_before:
        t = time.perf_counter()
        imus = calibrate_imus(inputs, initial, config)
        timings["calibrate"] = time.perf_counter() - t
        t = time.perf_counter()
        stretches = unseen_stretches(inputs, config.gap_bridge_min_s) if config.gap_bridge_min_s > 0 else []
        if stretches:
            R0 = bridged_rotations(R0, imus, stretches)
            log.info("batch graph: %d keyframes unseen in %d stretch(es) start from the gyros' rotations",
                     sum(b - a for a, b in stretches), len(stretches))
        problem = _Problem(inputs, (root0, R0, L0), config, prior)
        bound = config.calibration_max_residual_rad
        unfit = {c.sensor for c in imus if c.mounting_calibrated and c.residual_rad > bound}  # NaN: no pairs, fits
        notes: list[str] = []
        if unfit:
            log.warning("batch graph: IMU mounting of %s does not fit the initial guess (RMS residual %s rad > %g); "
                        "solving without, then calibrating on that solution", ", ".join(sorted(unfit)),
                        ", ".join(f"{c.residual_rad:.2f}" for c in imus if c.sensor in unfit),
                        config.calibration_max_residual_rad)
        problem.set_imus(tuple(c for c in imus if c.sensor not in unfit))
        activity = np.full(K, -1)
        posture = still_posture(inputs, imus, config) if problem.koopman else None

        def classify(root: np.ndarray, R: np.ndarray, L: np.ndarray) -> np.ndarray:
            with blas_threads(threads_before):  # the ST-GCN's products: faster on the threads from before
                return _activities(inputs, forward_kinematics(root, R, L), inputs.t_s, classifier, np.arange(K),
                                   posture, config.min_transition_s)

        if problem.koopman:
            activity = classify(root0, R0, L0)
            problem.set_activities(activity)
        values = _initial_values(root0, R0, L0, range(K), problem.progression, problem.roll)
        timings["build"] = time.perf_counter() - t

        def relabel(state: tuple) -> bool:
            nonlocal activity
            if not problem.koopman or classifier is None:
                return False
            codes = classify(*state)
            if np.array_equal(codes, activity):
                return False
            activity = codes
            problem.set_activities(activity)
            return True

        # With the depth gate, or the pixel sigmas scaled far away (problem.far), the first solve stops early
        # (a thirtieth of the precision): the far scaling then takes the person's depth from it (the guess's,
        # which it started from, lies metres too near where no depth is left), the gate drops the outliers,
        # and the solve goes on to full precision.
        gate = config.depth_gate_sigma > 0 and config.use_depth and problem.batch.measurement is not None
        coarse = gate or problem.far
        values, initial_error, error, iterations, converged = _levenberg_marquardt(
            problem, values, config, relabel, timings, tolerance=GATE_TOLERANCE_FACTOR * config.relative_tolerance
            if coarse else None)
        if problem.far:
            problem.set_person_depth(person_depth(problem.batch.camera, read_estimate(values, range(K))[0]))
        rejected = np.zeros((K, N_JOINTS), bool) if gate else None
        for _ in range(2 if gate else 0):
            outliers = depth_outliers(inputs, forward_kinematics(*read_estimate(values, range(K))),
                                      config.depth_gate_sigma, problem.batch.measurement.pair_mixed)
            if np.array_equal(outliers, rejected):
                break
            rejected = outliers
            log.info("batch graph: %d depth samples off the solution by > %g sigma dropped; solving again",
                     int(outliers.sum()), config.depth_gate_sigma)
            problem.drop_depth(rejected)
            values, _, error, more, converged = _levenberg_marquardt(problem, values, config, relabel, timings, True)
            iterations += more
        if coarse and not (gate and rejected.any()):  # nothing dropped: finish the first solve
            values, _, error, more, converged = _levenberg_marquardt(problem, values, config, relabel, timings, True)
            iterations += more
        if unfit:
            t = time.perf_counter()
            values, imus, note = _recalibrate_unfit(inputs, values, imus, unfit, config, problem)
            notes += [note] if note else []
            timings["calibrate"] += time.perf_counter() - t
            values, _, error, more, converged = _levenberg_marquardt(problem, values, config, relabel, timings, True)
            iterations += more
        for _ in range(config.calibration_refinements if any(c.mounting_calibrated for c in imus) else 0):
            t = time.perf_counter()
            root, R, L = read_estimate(values, range(K))
            used = {c.sensor for c in imus}
            refit = [c for c in calibrate_imus(inputs, _State(root, R, L), config) if c.sensor in used]
            imus = tuple(new if old.mounting_calibrated else old for old, new in zip(imus, refit, strict=True))
            problem.set_imus(imus)
            timings["calibrate"] += time.perf_counter() - t
            values, _, error, more, converged = _levenberg_marquardt(problem, values, config, relabel, timings, True)
            iterations += more
        root, R, L = read_estimate(values, range(K))
        sigma = joint_cov = None
        if config.marginals if compute_sigma is None else compute_sigma:
            t = time.perf_counter()
            try:
                cov = marginal_covariances(problem.evaluate(values, True, (root, R, L)), K)
                joint_cov = joint_covariances(cov, R, L)
                sigma = joint_sigmas(joint_cov)
            except np.linalg.LinAlgError as exc:
                notes.append(f"no joint sigmas: the graph's information matrix is singular at the solution ({exc})")
                log.warning("batch graph: %s", notes[-1])
            timings["marginals"] = time.perf_counter() - t
        scale = read_progression(values) if problem.progression else None
        roll = read_roll(values)
        worse = np.zeros(K, bool)
        if config.check_cost_ratio > 0 and problem.batch.measurement is not None:
            t = time.perf_counter()
            initial_cost = camera_costs(problem.batch, forward_kinematics(root0, R0, L0))
            cost = camera_costs(problem.batch, forward_kinematics(root, R, L))
            worse = worse_stretches(cost, initial_cost, inputs.t_s, config)
            timings["check"] = time.perf_counter() - t
    timings["total"] = time.perf_counter() - start
    log.info("batch graph: %d keyframes, %d iterations, error %.6g -> %.6g in %.2f s%s%s", K, iterations,
             initial_error, error, timings["total"], "" if scale is None else f", progression scale {scale:.3f}",
             "" if roll is None else f", heel roll {roll[0]:.2f} m/s forward, {roll[1]:.2f} up")
    result = GraphResult(
        t_s=inputs.t_s.copy(), root_m=root, R_world_link=R, lengths_m=L, joints_m=forward_kinematics(root, R, L),
        joint_sigma_m=sigma, joint_cov_m2=joint_cov, activity=np.asarray(activity, dtype=int), imu=imus,
        iterations=iterations,
        initial_error=float(initial_error), final_error=float(error), converged=converged, mode="batch",
        timings_s=timings, depth_rejected=rejected, progression_scale=scale, roll_velocity_m_s=roll,
        notes=tuple(notes),
    )
    if not worse.any():
        return result
    return _segmented_if_better(inputs, initial, config, prior, classifier, result, worse, problem.batch,
                                float(np.sum(initial_cost)), float(np.sum(cost)))


def _recalibrate_unfit(inputs: FusionInputs, values: gtsam.Values, imus: tuple[fa.ImuCalibration, ...], unfit: set,
                       config: GraphConfig, problem: "_Problem") -> tuple[gtsam.Values, tuple, str | None]:
    """Calibrate the IMUs `unfit` again on the solution `values` (its joints' inverse kinematics: the rigid
    skeleton's pelvis gives the twists a meaning the guess's lone hips did not), keep those that fit now,
    and restart from the solution with those twists. Returns values, calibrations, a note (None: all fit)."""
    from pipeline.core.skeleton import inverse_kinematics

    K = inputs.n_keyframes
    root, R, L = inverse_kinematics(forward_kinematics(*read_estimate(values, range(K))))
    refit = calibrate_imus(inputs, _State(root, R, values.atVector(fa.LENGTHS_KEY)), config)
    imus = tuple(new if old.sensor in unfit else old for old, new in zip(imus, refit, strict=True))
    bound = config.calibration_max_residual_rad
    dropped = sorted(c.sensor for c in imus if c.sensor in unfit and c.residual_rad > bound)
    log.info("batch graph: IMU mountings calibrated again on the solution: %s", ", ".join(
        f"{c.sensor} residual {c.residual_rad:.2f} rad" for c in imus if c.sensor in unfit))
    kept = tuple(c for c in imus if c.sensor not in dropped)
    problem.set_imus(kept)
    restart = _initial_values(root, R, values.atVector(fa.LENGTHS_KEY), range(K), problem.progression, problem.roll)
    if problem.progression:
        restart.update(fa.PROGRESSION_KEY, values.atVector(fa.PROGRESSION_KEY))
    if problem.roll:
        restart.update(fa.ROLL_KEY, values.atVector(fa.ROLL_KEY))
    note = None
    if dropped:
        note = f"IMU {', '.join(dropped)} left out: its mounting fits neither the initial guess nor the solution"
        log.warning("batch graph: %s", note)
    return restart, kept, note


CHECK_BLOCK_COST = 4.5
"""Most that one joint's pixel pair, or its depth, adds to a keyframe's camera_costs (whitened units: half
of 3 sigma squared). Keypoints the guess followed and the solution rightly left (a left/right swap over a
few keyframes, some 20 sigma off) are the guess's outliers, not a worse fit of the solution: capped, each
weighs no more than any other 3-sigma miss, and a solution dragged off what the camera sees still shows."""


def camera_costs(batch: fa.BatchEvaluation, joints_m: np.ndarray) -> np.ndarray:
    """(K,) every keyframe's camera cost at joints (K, 7, 3): 0.5 sum of its squared whitened, robust
    reprojection and depth residuals (factors.camera_residuals, with the depth gate's weights), each
    joint's pixel pair and depth at most CHECK_BLOCK_COST."""
    r, _ = fa.camera_residuals(batch.measurement, batch.camera, np.asarray(joints_m, dtype=float), None)
    r = r.reshape(len(r), N_JOINTS, 3)
    blocks = 0.5 * np.stack([np.sum(r[..., :2] ** 2, axis=-1), r[..., 2] ** 2], axis=-1)
    return np.sum(np.minimum(blocks, CHECK_BLOCK_COST), axis=(1, 2))


def worse_stretches(cost: np.ndarray, initial_cost: np.ndarray, t_s: np.ndarray, config: GraphConfig
                    ) -> np.ndarray:
    """(K,) bool: keyframes of the stretches of check_window_s (centred on each keyframe) whose summed camera
    cost (K,) exceeds check_cost_ratio times the initial guess's plus one per keyframe (a floor, in whitened
    units, so that near-perfect fits do not count)."""
    K = len(cost)
    n = max(1, int(round(config.check_window_s / max(float(np.median(np.diff(t_s))), 1e-9))))
    box = np.ones(n)
    summed = lambda c: np.convolve(c, box, mode="same")  # noqa: E731
    centre = summed(cost) > config.check_cost_ratio * summed(initial_cost) + summed(np.ones(K))
    return np.convolve(centre.astype(float), box, mode="same") > 0  # every keyframe of such a stretch


def segment_bounds(worse: np.ndarray, seen: np.ndarray, t_s: np.ndarray, min_s: float) -> list[tuple[int, int]]:
    """[first, stop) ranges covering 0..K: cut at the start and end of every worse (K,) stretch, and in the
    middle of every gap in vision (seen (K,) False) of at least min_s; no range shorter than min_s (merged
    into the one before)."""
    K = len(worse)
    cuts = set(np.flatnonzero(np.diff(worse.astype(int))) + 1)
    starts, stops = runs(seen.astype(int))
    for a, b in zip(starts, stops):
        if not seen[a] and 0 < a and b < K and t_s[b - 1] - t_s[a] >= min_s:
            cuts.add((a + b) // 2)
    bounds = [0]
    for c in sorted(cuts):
        if t_s[c] - t_s[bounds[-1]] >= min_s:
            bounds.append(int(c))
    if len(bounds) > 1 and t_s[-1] - t_s[bounds[-1]] < min_s:
        bounds.pop()
    return list(zip(bounds, bounds[1:] + [K]))


SEGMENT_LENGTH_SIGMA_M = 1e-4
"""Length prior of a segment's solve: the segments keep the whole solve's skeleton."""


def _segmented_if_better(inputs: FusionInputs, initial, config: GraphConfig, prior, classifier,
                         whole: GraphResult, worse: np.ndarray, batch: fa.BatchEvaluation, initial_cost: float,
                         whole_cost: float) -> GraphResult:
    """The recording solved in segments (segment_bounds) when its camera cost beats the whole solution's."""
    t_s = inputs.t_s
    stretches = [f"{t_s[a]:.1f}-{t_s[b - 1]:.1f} s" for a, b in zip(*runs(worse.astype(int))) if worse[a]]
    m = batch.measurement
    seen = (m.w_uv > 0).any(axis=1) | (m.w_depth > 0).any(axis=1)
    bounds = segment_bounds(worse, seen, t_s, config.check_window_s)
    if len(bounds) < 2:
        note = (f"the graph fits the camera worse than its initial guess over {', '.join(stretches)} (cost "
                f"{whole_cost:.0f} against {initial_cost:.0f}); too short to solve in segments")
        log.warning("batch graph: %s", note)
        return replace(whole, notes=whole.notes + (note,))
    log.info("batch graph: worse than the initial guess over %s; solving again in %d segments",
             ", ".join(stretches), len(bounds))
    # one skeleton: every segment holds the whole solve's link lengths (a tight prior, then exactly)
    single = replace(config, check_cost_ratio=0.0, length_prior_sigma_m=SEGMENT_LENGTH_SIGMA_M)
    # the mountings and biases are the sensors', not a segment's: every segment takes the whole solve's
    mounted = {c.sensor: c for c in whole.imu}
    inputs = replace(inputs, imus=tuple(
        replace(imu, R_link_sensor=mounted[imu.stream.sensor].R_link_sensor,
                gyro_bias_rad_s=mounted[imu.stream.sensor].gyro_bias_rad_s)
        for imu in inputs.imus if imu.stream.sensor in mounted))
    parts = []
    for a, b in bounds:
        part_initial = _State(*(np.asarray(getattr(initial, f))[a:b] for f in ("root_m", "R_world_link")),
                              np.asarray(whole.lengths_m))
        sigma = getattr(initial, "joint_sigma_m", None)
        if sigma is not None:
            part_initial = _SigmaState(*part_initial, np.asarray(sigma)[a:b])
        parts.append(solve_batch(inputs.subset(a, b), part_initial, single, prior, classifier))
    root, R = np.concatenate([p.root_m for p in parts]), np.concatenate([p.R_world_link for p in parts])
    joints = forward_kinematics(root, R, whole.lengths_m)
    segmented_cost = float(np.sum(camera_costs(batch, joints)))
    kept = segmented_cost < whole_cost
    note = (f"the graph fitted the camera worse than its initial guess over {', '.join(stretches)} (cost "
            f"{whole_cost:.0f} against {initial_cost:.0f}); solved in {len(bounds)} segments (cost "
            f"{segmented_cost:.0f}), {'kept' if kept else 'not kept'}")
    log.warning("batch graph: %s", note)
    if not kept:
        return replace(whole, notes=whole.notes + (note,))
    return replace(
        whole, root_m=root, R_world_link=R, joints_m=joints, joint_sigma_m=None if any(
            p.joint_sigma_m is None for p in parts) else np.concatenate([p.joint_sigma_m for p in parts]),
        joint_cov_m2=None if any(p.joint_cov_m2 is None for p in parts) else np.concatenate(
            [p.joint_cov_m2 for p in parts]),
        activity=np.concatenate([p.activity for p in parts]),
        iterations=whole.iterations + sum(p.iterations for p in parts),
        final_error=float("nan"), converged=all(p.converged for p in parts),
        depth_rejected=None if whole.depth_rejected is None else np.concatenate([p.depth_rejected for p in parts]),
        segments=tuple(bounds), notes=whole.notes + (note,))


class _State(NamedTuple):
    root_m: np.ndarray
    R_world_link: np.ndarray
    lengths_m: np.ndarray


class _SigmaState(NamedTuple):
    root_m: np.ndarray
    R_world_link: np.ndarray
    lengths_m: np.ndarray
    joint_sigma_m: np.ndarray


# --- fixed lag ----------------------------------------------------------------------------------------


class LeftKeyframe(NamedTuple):
    """A keyframe as the fixed-lag smoother reports it, when it leaves the window."""

    k: int
    root_m: np.ndarray
    """(3,)"""
    R_world_link: np.ndarray
    """(6, 3, 3)"""
    joint_sigma_m: np.ndarray | None
    """(7, 3) from the smoother's marginal covariance of the keyframe and the lengths (None: not asked)."""


def _grown(a: np.ndarray, n: int) -> np.ndarray:
    """`a`, or a copy twice as long, so that it has at least n rows (the rows past the old end are 0)."""
    if len(a) >= n:
        return a
    out = np.zeros((max(n, 2 * len(a)),) + a.shape[1:], dtype=a.dtype)
    out[:len(a)] = a
    return out


CONTACT_SPAN_WINDOWS = 3
"""The fixed-lag graph weighs its contacts on this many windows of keyframes before the newest (a contact or a
break longer than that is cut there)."""


class FixedLagGraph:
    """The graph over a sliding window of config.fixed_lag_keyframes keyframes (IncrementalFixedLagSmoother),
    fed one keyframe at a time: `step(k, ...)` adds keyframe k and returns the keyframes that left the window.
    Each step runs up to config.fixed_lag_updates iSAM2 updates (the later ones relinearise what the earlier
    moved). period_s is the camera's frame period (records.frame_steps counts the intervals in it).

    A step reads nothing of a keyframe after k: its factors, contact weights, frame period, the standing
    test and the activities (classified on the window's estimate, or the inputs' labels up to k - 1) come
    from keyframes up to k, and keyframe k starts from its own guess. A contact factor joins the window only
    once its weight is settled (_contact_factors), and keyframe k's keypoints are weighed at the depth of its
    start (image_far_m). What it is given at the start, the IMU calibrations, the lengths' guess and the
    frame period, solve_fixed_lag takes from the whole recording (an online system would take them from a
    first stretch, and the camera's frame rate). The
    Koopman factor from k - 1 to k (of an order-2 prior: from k - 2 and k - 1 to k) takes the activity of
    keyframe k - 1 classified on the window's current estimate. With `sigma`, each keyframe leaving the
    window carries its joint sigmas from the smoother's joint marginal covariance of its root, rotations
    and the lengths (ISAM2.jointMarginalCovariance, propagated as the batch's _joint_sigmas does).
    The standing test reads the IMU samples up to half a frame period after keyframe k.
    """

    def __init__(self, camera: fa.Camera, config: GraphConfig, imus: tuple[fa.ImuCalibration, ...],
                 lengths_m: np.ndarray, period_s: float, prior: MotionPrior | None = None,
                 classifier: ActivityClassifier | None = None, sigma: bool = False):
        self.window = int(config.fixed_lag_keyframes)
        if self.window < 2:
            raise ValueError(f"FixedLagGraph: fixed_lag_keyframes must be at least 2, found {self.window}")
        self.camera, self.config, self.imus, self.prior, self.classifier = camera, config, imus, prior, classifier
        self.L0 = np.asarray(lengths_m, dtype=float)
        self.period_s = float(period_s)
        self.sigma = sigma
        params = gtsam.ISAM2Params()
        params.setRelinearizeThreshold(config.relinearize_threshold)
        params.relinearizeSkip = 1
        self.smoother = gtsam.IncrementalFixedLagSmoother(float(self.window - 1), params)
        self.rows = fa.WindowEvaluation(camera)
        self.koopman = config.use_koopman and prior is not None
        self.order = prior_order(prior) if self.koopman else 1
        self.progression = progression_used(config, prior)
        self.roll = False  # set at keyframe 0: whether the heel rolls' velocity is estimated
        # iSAM2 has no damping: the anchors hold the tilts as tightly as the twists (a far keyframe's tilt
        # towards the camera is barely observed, and an undamped step along it runs away).
        self.anchor_config = replace(config, rotation_anchor_tilt_sigma_rad=config.rotation_anchor_sigma_rad)
        # a contact's end (its heel roll) and a short break's are seen only after the keyframes they weigh: the
        # contact factor from j - 1 to j waits until keyframe j's weight is settled, contact_delay_s later, or
        # until keyframe j - 1 is about to leave the window
        self.contact_delay_s = ((config.contact_roll_s + config.contact_min_swing_s + self.period_s)
                                if config.contact_roll_s > 0 or config.contact_min_swing_s > 0 else 0.0)
        self.contact_next = 1  # the next keyframe j whose contact factors (from j - 1 to j) are to be added
        self.next = 0
        self.inputs: FusionInputs | None = None  # the last step's
        self.estimate: gtsam.Values | None = None
        self.root0, self.R0 = np.zeros((0, 3)), np.zeros((0, N_LINKS, 3, 3))
        self.posture = np.zeros(0, np.int8)
        self.steps = np.zeros(0, int)
        self.activity = np.zeros(0, int)
        self.timings = dict.fromkeys(("build", "update", "classify", "sigma"), 0.0)

    def step(self, k: int, inputs: FusionInputs, root_m: np.ndarray, R_world_link: np.ndarray,
             previous: tuple[np.ndarray, np.ndarray] | None = None) -> list[LeftKeyframe]:
        """Add keyframe k (the next one): its measurements from `inputs` (which holds keyframes 0 .. k at least;
        none after k is read), its guess root (3,) and rotations (6, 3, 3). Keyframe k starts from the estimate
        of k - 1, moved by the guess's step from k - 1 to k: `previous` (root, rotations) is keyframe k - 1 in
        the same guess as k's, where the guesses come in pieces (default: the guess given at k - 1). Returns
        the keyframe that left the window (none while it fills)."""
        if k != self.next:
            raise ValueError(f"FixedLagGraph.step: keyframe {self.next} comes next, found {k}")
        config, window = self.config, self.window
        t = time.perf_counter()
        self.root0, self.R0 = _grown(self.root0, k + 1), _grown(self.R0, k + 1)
        self.root0[k], self.R0[k] = root_m, R_world_link
        if k > 0:
            # Start keyframe k from the estimate of k - 1, moved as the guess moves from k - 1 to k (a start
            # from the guess itself is often a tenth of a radian off the window's rotations, and one iSAM2
            # update does not close that far from the camera)
            root_before, R_before = (self.root0[k - 1], self.R0[k - 1]) if previous is None else previous
            root_prev, R_prev, _ = read_estimate(self.estimate, [k - 1])
            root_start = root_prev[0] + self.root0[k] - root_before
            R_start = R_prev[0] @ np.swapaxes(R_before, -1, -2) @ self.R0[k]
        else:
            root_start, R_start = self.root0[k], self.R0[k]
        far = float(fa.far_sigma_scale(person_depth(self.camera, root_start), config))
        factors = keyframe_factors(inputs, k, config, self.imus, self.camera, None, self.rows, far)
        if inputs.contact_probability is not None and config.use_contact:
            factors += self._contact_factors(k, inputs)
        factors += prior_factors(self.root0, self.R0, self.L0, [k], k == 0, self.anchor_config)
        new_values = gtsam.Values()
        if k > 0:
            fa.insert_keyframe(new_values, k, root_start, R_start)
            # and hold it there, weakly: a keyframe nothing else places (out of view, no contact, no prior
            # step) would leave the smoother's system indeterminate
            factors.append(gtsam.PriorFactorPoint3(fa.root_key(k), root_start,
                                                   gtsam.noiseModel.Isotropic.Sigma(3, config.fixed_lag_root_sigma_m)))
        else:
            fa.insert_keyframe(new_values, k, self.root0[k], self.R0[k])
            new_values.insert(fa.LENGTHS_KEY, self.L0)
            if self.progression:
                new_values.insert(fa.PROGRESSION_KEY, np.ones(1))
                factors.append(fa.progression_prior(config.koopman_progression_sigma))
            self.roll = roll_used(config) and inputs.contact_probability is not None
            if self.roll:
                new_values.insert(fa.ROLL_KEY, np.zeros(2))
                factors.append(fa.roll_prior(config.contact_roll_speed_sigma_m_s))
        self.timings["build"] += time.perf_counter() - t
        self.activity = _grown(self.activity, k + 1)
        self.activity[k] = -1
        if self.koopman:
            t = time.perf_counter()
            self.posture, self.steps = _grown(self.posture, k + 1), _grown(self.steps, k + 1)
            self.posture[k] = still_posture(inputs, self.imus, config, at=k, period_s=self.period_s)[0]
            if k > 0:  # frame periods from k - 1 to k, as records.frame_steps counts them
                self.steps[k - 1] = max(1, int(np.rint((inputs.t_s[k] - inputs.t_s[k - 1]) / self.period_s)))
                factors += self._koopman_factors(k, inputs)
            self.timings["classify"] += time.perf_counter() - t
        stamps = {key: float(k) for key in fa.keyframe_keys(k)}
        stamps[fa.LENGTHS_KEY] = float(k)
        if self.progression:
            stamps[fa.PROGRESSION_KEY] = float(k)
        if self.roll:
            stamps[fa.ROLL_KEY] = float(k)
        self._update(k, factors, new_values, stamps)
        self.inputs = inputs
        self.next = k + 1
        leaving = k - window + 1
        return [self._report(leaving)] if leaving >= 0 else []

    def _update(self, k: int, factors: list, new_values: gtsam.Values, stamps: dict) -> None:
        """The smoother's updates with the factors new at keyframe k, the newest (and its variables, when
        new_values has them: the keyframe the window then drops is still in the first update's Values)."""
        t = time.perf_counter()
        window = self.window
        with self.rows.updating(max(0, k - window + (new_values.size() == 0)), k):
            self.smoother.update(_graph(factors), new_values, stamps)
        with self.rows.updating(max(0, k - window + 1), k):
            for _ in range(self.config.fixed_lag_updates - 1):
                if np.max(np.abs(self.smoother.getDelta().vector()), initial=0.0) <= self.config.relinearize_threshold:
                    break  # an update would relinearise nothing
                self.smoother.update()
        self.estimate = self.smoother.calculateEstimate()
        self.timings["update"] += time.perf_counter() - t

    def extend_imus(self, inputs: FusionInputs) -> None:
        """The IMUs' between-keyframe rotations over every keyframe of `inputs` (a stream that has grown since
        the calibration), their mounting and gyro bias as calibrated. The intervals the graph has used (those
        before keyframe `next` - 1) are kept; the later ones are integrated again on the grown streams (each
        interval from its own samples), so a block costs its own keyframes, not the stream's."""
        streams = {imu.link: imu for imu in inputs.imus}
        first = max(0, self.next - 1)
        extended = []
        for cal in self.imus:
            fixed = replace(streams[cal.link], R_link_sensor=cal.R_link_sensor, gyro_bias_rad_s=cal.gyro_bias_rad_s)
            if len(cal.covered) < first:
                raise ValueError(f"extend_imus: the IMUs cover {len(cal.covered)} intervals, {first} used")
            grown = fa.calibrate_imu(fixed, inputs.t_s[first:], None, self.config)
            extended.append(replace(cal, delta_R_link=np.concatenate([cal.delta_R_link[:first], grown.delta_R_link]),
                                    covered=np.concatenate([cal.covered[:first], grown.covered]),
                                    sigma_rad=np.concatenate([cal.sigma_rad[:first], grown.sigma_rad])))
        self.imus = tuple(extended)

    def _contact_factors(self, k: int, inputs: FusionInputs, final: bool = False) -> list:
        """The contact factors whose weights are settled with keyframe k in (all of them where `final`): those
        from j - 1 to j for keyframes j at least contact_delay_s before k (or window - 2 keyframes: a shorter
        window settles less), weighed by contact_weights on the last CONTACT_SPAN_WINDOWS windows of contact
        probabilities up to k."""
        t_s = inputs.t_s

        def settled(j: int) -> bool:
            return j <= k and (final or t_s[k] - t_s[j] >= self.contact_delay_s or k - j >= self.window - 2)

        factors = []
        if not settled(self.contact_next):
            return factors
        first = max(0, k - CONTACT_SPAN_WINDOWS * self.window)  # before every keyframe not yet settled
        weights = contact_weights(inputs.contact_probability[first:k + 1], t_s[first:k + 1], self.config)
        while settled(self.contact_next):
            factors += contact_pair_factors(weights, self.contact_next, t_s, self.config, self.rows, first)
            self.contact_next += 1
        return factors

    def _koopman_factors(self, k: int, inputs: FusionInputs) -> list:
        """The Koopman and trunk factors from k - 1 to k, on keyframe k - 1's activity classified now."""
        config, steps = self.config, self.steps
        first = max(0, k - self.window)
        ks = list(range(first, k))
        root, R, L = read_estimate(self.estimate, ks)
        code = _activities(inputs, forward_kinematics(root, R, L), inputs.t_s[first:k], self.classifier,
                           np.arange(first, k), self.posture, last=True)
        a = self.activity[k - 1] = code[0]
        factors = []
        if self.order == 1 and steps[k - 1] <= fa.MAX_KOOPMAN_STEPS:
            factors.append(fa.koopman_factor(k - 1, self.prior, a, config, self.rows, steps=steps[k - 1]))
        elif self.order == 2 and k >= 2 and max(steps[k - 1], steps[k - 2]) <= fa.MAX_KOOPMAN_STEPS:
            factors.append(fa.koopman_factor(k - 1, self.prior, a, config, self.rows, steps=steps[k - 1],
                                             previous_steps=steps[k - 2]))
        return factors + fa.trunk_factors(k - 1, inputs.t_s[k] - inputs.t_s[k - 1], a, config)

    def _report(self, k: int) -> LeftKeyframe:
        root, R, L = read_estimate(self.estimate, [k])
        sigma = None
        if self.sigma:
            t = time.perf_counter()
            keys = fa.keyframe_keys(k) + [fa.LENGTHS_KEY]
            try:
                cov = self.smoother.getISAM2().jointMarginalCovariance(keys).fullMatrix()
                sigma = joint_sigmas(joint_covariances(cov[None], R, L))[0]
            except RuntimeError as exc:  # gtsam: an indeterminate system (a keyframe barely observed)
                log.warning("fixed-lag graph: no marginal covariance of keyframe %d (%s): its sigmas are NaN", k,
                            str(exc).strip().splitlines()[0])
                sigma = np.full((N_JOINTS, 3), np.nan)
            self.timings["sigma"] += time.perf_counter() - t
        return LeftKeyframe(k, root[0], R[0], sigma)

    def finish(self) -> list[LeftKeyframe]:
        """The keyframes still in the window (the last K - 1), estimated with the contact factors not yet settled
        (the last contact_delay_s: a contact lasting to the end has not ended)."""
        last = self.next - 1
        if self.contact_next <= last and self.inputs.contact_probability is not None and self.config.use_contact:
            self._update(last, self._contact_factors(last, self.inputs, final=True), gtsam.Values(), {})
        return [self._report(k) for k in range(max(self.next - self.window + 1, 0), self.next)]

    @property
    def lengths_m(self) -> np.ndarray:
        return self.estimate.atVector(fa.LENGTHS_KEY)

    @property
    def progression_scale(self) -> float | None:
        return read_progression(self.estimate) if self.progression else None

    @property
    def roll_velocity_m_s(self) -> np.ndarray | None:
        return read_roll(self.estimate)

    def error(self) -> float:
        """The graph error of the smoother's factors (the marginalised keyframes' linear factor included)."""
        return float(self.smoother.getFactors().error(self.estimate))


def solve_fixed_lag(inputs: FusionInputs, initial, config: GraphConfig, prior: MotionPrior | None = None,
                    classifier: ActivityClassifier | None = None, calibration_guess=None,
                    sigma: bool | None = None) -> GraphResult:
    """The recording through the fixed-lag graph (FixedLagGraph), keyframe by keyframe.

    `initial` (root_m, R_world_link, lengths_m) gives each new keyframe its starting point (use the
    causal EKF, smooth=False, for an online run); `calibration_guess` (default: `initial`) the
    rotations the IMU mounting is calibrated against. Keyframe k is reported as estimated when it
    leaves the window (the last K - 1: as the final window has them). `sigma` (default
    config.fixed_lag_sigma): joint sigmas from the smoother's marginals, in GraphResult.joint_sigma_m.
    """
    start = time.perf_counter()
    K = inputs.n_keyframes
    root0, R0, L0 = (np.asarray(initial.root_m), np.asarray(initial.R_world_link), np.asarray(initial.lengths_m))
    guess = initial if calibration_guess is None else calibration_guess
    sigma = config.fixed_lag_sigma if sigma is None else sigma
    with single_threaded_blas():
        t = time.perf_counter()
        imus = calibrate_imus(inputs, guess, config)
        calibrate_s = time.perf_counter() - t
        lag = FixedLagGraph(fa.Camera(inputs.intrinsics, inputs.camera_pose, config.min_depth_m), config, imus, L0,
                            float(np.median(np.diff(inputs.t_s))), prior, classifier, sigma)
        root_out = np.empty((K, 3))
        R_out = np.empty((K, N_LINKS, 3, 3))
        sigma_out = np.empty((K, N_JOINTS, 3)) if sigma else None
        for k in range(K):
            for left in lag.step(k, inputs, root0[k], R0[k]) + (lag.finish() if k == K - 1 else []):
                root_out[left.k], R_out[left.k] = left.root_m, left.R_world_link
                if sigma:
                    sigma_out[left.k] = left.joint_sigma_m
        L = lag.lengths_m
        final_error = lag.error()
        scale = lag.progression_scale
    timings = {"calibrate": calibrate_s} | lag.timings | {"total": time.perf_counter() - start}
    log.info("fixed-lag graph: %d keyframes, window %d, in %.2f s%s", K, lag.window, timings["total"],
             "" if scale is None else f", progression scale {scale:.3f}")
    return GraphResult(
        t_s=inputs.t_s.copy(), root_m=root_out, R_world_link=R_out, lengths_m=L,
        joints_m=forward_kinematics(root_out, R_out, L), joint_sigma_m=sigma_out, activity=lag.activity[:K].copy(),
        imu=imus, iterations=K, initial_error=float("nan"), final_error=final_error, converged=True,
        mode="fixed_lag", timings_s=timings, progression_scale=scale, roll_velocity_m_s=lag.roll_velocity_m_s,
    )


def solve(inputs: FusionInputs, initial, config: GraphConfig, prior: MotionPrior | None = None,
          classifier: ActivityClassifier | None = None) -> GraphResult:
    """solve_batch or solve_fixed_lag, as config.mode says."""
    if config.mode == "fixed_lag":
        return solve_fixed_lag(inputs, initial, config, prior, classifier)
    return solve_batch(inputs, initial, config, prior, classifier)
