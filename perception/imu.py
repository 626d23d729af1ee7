"""IMU cleaning: units, one uniform clock with the gaps kept, gyro bias from still periods, and the
camera-IMU clock offset from vision.

1. `check_imu_units`: shapes, time order, and the units (rad/s, m/s^2 with gravity) of every stream,
   whatever reader made it (imu.csv is checked at load too; ROS bags and other sources are not).
2. `resample`: every sensor onto one uniform clock at `rate_hz` (the IMU's clock). NaN samples are
   dropped; wherever consecutive samples lie more than `max_gap_s` apart the clock holds NaN and the
   stretch is reported as an `ImuGap`, never interpolated across.
3. `estimate_gyro_bias`: still windows (low gyro variance, accelerometer magnitude near g and steady);
   the bias is the mean gyro over them. Without `min_still_s` of stillness the bias is unknown: zero,
   flagged.
4. `estimate_clock_offset`: t_camera = t_imu + offset (RecordingMeta.imu_clock_offset_s, the simulator's
   truth/imu.yaml). For every sensor the angular speed of its link's direction seen by vision (3-D
   joints over camera time, any estimate) is compared with the gyro's angular speed (bias removed),
   both through the same zero-phase Gaussian low-pass, by normalised cross-correlation over lags in
   steps of one IMU sample within +-max_lag_s; the sensors' curves are averaged by overlap, and the
   peak refined by a parabola. A gyro sample at t_i is taken as the mean rate over [t_i, t_i + 1/rate]
   (R_{i+1} = R_i Exp(w_i dt): the simulator's convention and gtsam's integration), so it is compared
   with vision at t_i + 0.5/rate. The gyro also sees the twist about the link, which vision cannot, but
   leg segments turn mostly about axes across them. Where vision comes with its joints' position
   sigmas (the perception stage's pixel and depth sigmas), every frame weighs 1 / (noise^2 + model^2),
   noise the sigma of vision's angular speed there: a 10MWT walking away is timed by its first metres,
   where vision is precise, not drowned by the noise far away. An offset is trusted only with moving sensors,
   enough overlap, a peak inside the search range and a peak correlation of at least min_quality;
   otherwise the prior offset is kept and the result flagged (standing still has no timing in it).
5. Plausible mistakes (DESIGN.md "Errors and data safety"). Sample times in ms, us or ns (the median
   interval against 1 / rate_hz) are converted to seconds. An IMU on another clock (Unix epoch time,
   another device's) is aligned on the motion first: `coarse_clock_offset` correlates as step 4 at
   every lag one camera frame apart, then step 4 refines around it; it is refused where the motion
   does not align. `check_mapping` scores the labels against swapped left/right shanks, thighs or
   legs and thigh/shank swaps on one side (the same correlations, each sensor against the link a
   labelling puts it on) and warns where a swap fits clearly better (config.fix_mapping applies it).
6. `clean_imu`: all of it, the clock shifted to camera time.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy.ndimage import correlate1d

from pipeline.core.config import ImuStageConfig
from pipeline.core.errors import InputError
from pipeline.core.records import (
    GRAVITY_M_S2,
    SENSOR_LINK,
    ImuPlacement,
    ImuStream,
    JointTrack,
    _Frozen,
    imu_units_problem,
)
from pipeline.core.skeleton import LINKS

log = logging.getLogger(__name__)

DEG_GAIN_RANGE = (15.0, 200.0)
"""Gyro angular speed this many times vision's (57.3 expected) means the gyro is in deg/s."""
MIN_KERNEL_MASS = 0.6
"""A smoothed value needs this share of its Gaussian kernel's weight on valid samples."""


@dataclass(frozen=True)
class ImuGap:
    """A stretch without samples of one sensor: from its last sample before to its first after."""

    sensor: str
    t_start_s: float
    t_stop_s: float

    @property
    def duration_s(self) -> float:
        return self.t_stop_s - self.t_start_s

    def shifted(self, offset_s: float) -> ImuGap:
        return ImuGap(self.sensor, self.t_start_s + offset_s, self.t_stop_s + offset_s)


@dataclass(frozen=True)
class UniformImu(_Frozen):
    """All sensors on one uniform clock (the IMU's), NaN in gaps."""

    sensors: tuple[str, ...]
    t_s: np.ndarray
    """(N,) uniform, IMU clock."""
    gyro_rad_s: np.ndarray
    """(S, N, 3) sensor frame; NaN in gaps."""
    acc_m_s2: np.ndarray
    """(S, N, 3) sensor frame, gravity included; NaN in gaps."""
    gaps: tuple[ImuGap, ...]
    """Gaps on the IMU clock, in sensor then time order."""

    @property
    def valid(self) -> np.ndarray:
        """(S, N) bool: a sample is there."""
        return np.all(np.isfinite(self.gyro_rad_s), axis=-1)

    @property
    def rate_hz(self) -> float:
        return float(1.0 / (self.t_s[1] - self.t_s[0])) if len(self.t_s) > 1 else float("nan")


@dataclass(frozen=True)
class GyroBias(_Frozen):
    """Gyro bias per sensor, from its still periods."""

    bias_rad_s: np.ndarray
    """(S, 3) sensor frame; zero where unknown."""
    from_still: np.ndarray
    """(S,) bool: estimated from still periods (False: unknown, bias set to zero)."""
    still_s: np.ndarray
    """(S,) seconds of stillness the estimate averages."""


@dataclass(frozen=True)
class ClockOffset(_Frozen):
    """Camera-IMU clock offset, t_camera = t_imu + offset_s."""

    offset_s: float
    """The estimate where `estimated`, else the prior it fell back to."""
    quality: float
    """Peak normalised cross-correlation of the sensors' average curve (0 where not computed)."""
    estimated: bool
    """True when the estimate passed every check; False: offset_s is the prior."""
    reason: str
    """Why the estimate was not trusted ('' when it was)."""
    sensor_offset_s: np.ndarray
    """(S,) each sensor's own estimate; NaN where the sensor lacks signal or overlap."""
    sensor_quality: np.ndarray
    """(S,) each sensor's peak correlation; NaN where not computed."""
    lags_s: np.ndarray
    """(L,) the lags searched."""
    ncc: np.ndarray
    """(S, L) normalised cross-correlation per sensor and lag; NaN for sensors left out."""

    @classmethod
    def prior(cls, offset_s: float, reason: str) -> ClockOffset:
        """Not estimated: the prior offset, and why."""
        return cls(offset_s=float(offset_s), quality=0.0, estimated=False, reason=reason,
                   sensor_offset_s=np.zeros(0), sensor_quality=np.zeros(0), lags_s=np.zeros(0),
                   ncc=np.zeros((0, 0)))


@dataclass(frozen=True)
class ImuClean(_Frozen):
    """The perception stage's IMU output: uniform clock in camera time, bias and offset, gaps."""

    sensors: tuple[str, ...]
    t_s: np.ndarray
    """(N,) uniform, camera time (t_imu + clock_offset_s)."""
    gyro_rad_s: np.ndarray
    """(S, N, 3) as measured (bias not removed); NaN in gaps."""
    acc_m_s2: np.ndarray
    """(S, N, 3) as measured; NaN in gaps."""
    gyro_bias_rad_s: np.ndarray
    """(S, 3) estimated gyro bias, zero where unknown."""
    bias_from_still: np.ndarray
    """(S,) bool: the bias came from still periods."""
    clock_offset_s: float
    """t_camera = t_imu + clock_offset_s, as applied to t_s."""
    offset_quality: float
    """Peak normalised cross-correlation behind the offset (0 where not estimated)."""
    offset_estimated: bool
    """The offset was estimated and trusted (False: the prior was kept)."""
    gaps: tuple[ImuGap, ...]
    """Gaps in camera time."""
    mapping: tuple[tuple[str, str], ...] = ()
    """The relabelling applied (label in the recording, the sensor it really is): config.mapping, then
    what the mapping check found where config.fix_mapping; () for none."""
    time_factor: float = 1.0
    """The recording's sample times were divided by this to get seconds (1e3: they were in ms)."""

    @property
    def valid(self) -> np.ndarray:
        """(S, N) bool: a sample is there."""
        return np.all(np.isfinite(self.gyro_rad_s), axis=-1)

    @property
    def gyro_unbiased_rad_s(self) -> np.ndarray:
        """(S, N, 3) gyro with the estimated bias removed."""
        return self.gyro_rad_s - self.gyro_bias_rad_s[:, None, :]

    def stream(self, sensor: str) -> ImuStream:
        """One sensor as an ImuStream in camera time (bias not removed, NaN in gaps)."""
        k = self.sensors.index(sensor)
        return ImuStream(sensor, self.t_s.copy(), self.gyro_rad_s[k].copy(), self.acc_m_s2[k].copy())


# --------------------------------------------------------------------------------------------------
# units


def check_imu_units(streams: Sequence[ImuStream]) -> None:
    """Refuse streams that are malformed or not in rad/s and m/s^2 (gravity included): one InputError
    naming the sensor. NaN samples are allowed (they become gaps) but not NaN times."""
    if not streams:
        raise InputError(None, "no IMU streams; expected at least one of the leg sensors")
    names = [s.sensor for s in streams]
    if len(set(names)) != len(names):
        raise InputError(None, f"IMU sensors {names} are not distinct")
    for s in streams:
        t, gyro, acc = (np.asarray(a, dtype=float) for a in (s.t_s, s.gyro_rad_s, s.acc_m_s2))
        if t.ndim != 1 or gyro.shape != (len(t), 3) or acc.shape != (len(t), 3):
            raise InputError(None, f"IMU {s.sensor}: t_s {t.shape}, gyro {gyro.shape}, acc {acc.shape}; "
                                   "expected (N,), (N, 3), (N, 3)")
        if not np.all(np.isfinite(t)) or np.any(np.diff(t) <= 0):
            raise InputError(None, f"IMU {s.sensor}: sample times are not finite and strictly increasing")
        good = np.all(np.isfinite(gyro), axis=1) & np.all(np.isfinite(acc), axis=1)
        if good.sum() < 2:
            raise InputError(None, f"IMU {s.sensor}: fewer than 2 samples without NaN")
        problem = imu_units_problem(f"IMU {s.sensor}", gyro[good], acc[good])
        if problem is not None:
            raise InputError(None, problem)


# --------------------------------------------------------------------------------------------------
# uniform clock


def _sensor_gaps(sensor: str, t_good: np.ndarray, t_first: float, t_last: float, max_gap_s: float
                 ) -> list[ImuGap]:
    """Gaps of one sensor with samples at t_good, on a clock spanning [t_first, t_last]."""
    edges = np.concatenate([[t_first], t_good, [t_last]])
    starts = np.flatnonzero(np.diff(edges) > max_gap_s)
    return [ImuGap(sensor, float(edges[k]), float(edges[k + 1])) for k in starts]


def resample(streams: Sequence[ImuStream], config: ImuStageConfig) -> UniformImu:
    """All streams on one uniform clock at rate_hz spanning all of them (linear interpolation), NaN
    wherever the nearest samples on either side lie more than max_gap_s apart or beyond a sensor's
    ends; those stretches are returned as gaps."""
    good = [np.all(np.isfinite(s.gyro_rad_s), axis=1) & np.all(np.isfinite(s.acc_m_s2), axis=1) for s in streams]
    t_good = [np.asarray(s.t_s, dtype=float)[g] for s, g in zip(streams, good, strict=True)]
    t_first, t_last = min(t[0] for t in t_good), max(t[-1] for t in t_good)
    n = int(np.floor((t_last - t_first) * config.rate_hz + 1e-9)) + 1
    t = t_first + np.arange(n) / config.rate_hz
    gyro, acc = np.full((len(streams), n, 3), np.nan), np.full((len(streams), n, 3), np.nan)
    gaps: list[ImuGap] = []
    for k, (s, g, ts) in enumerate(zip(streams, good, t_good, strict=True)):
        after = np.clip(np.searchsorted(ts, t, side="right"), 1, len(ts) - 1)
        before = after - 1
        on_sample = np.isclose(t, ts[before], rtol=0.0, atol=1e-9) | np.isclose(t, ts[after], rtol=0.0, atol=1e-9)
        inside = (t >= ts[0]) & (t <= ts[-1])
        keep = inside & ((ts[after] - ts[before] <= config.max_gap_s) | on_sample)
        for axis in range(3):
            gyro[k, keep, axis] = np.interp(t[keep], ts, s.gyro_rad_s[g, axis])
            acc[k, keep, axis] = np.interp(t[keep], ts, s.acc_m_s2[g, axis])
        gaps += _sensor_gaps(s.sensor, ts, t_first, t_last, config.max_gap_s)
        if abs(np.median(np.diff(ts)) * config.rate_hz - 1.0) > 0.1:
            log.info("IMU %s: median rate %.1f Hz resampled to %.1f Hz", s.sensor, 1.0 / np.median(np.diff(ts)),
                     config.rate_hz)
    _log_gaps(gaps)
    return UniformImu(sensors=tuple(s.sensor for s in streams), t_s=t, gyro_rad_s=gyro, acc_m_s2=acc,
                      gaps=tuple(gaps))


# --------------------------------------------------------------------------------------------------
# gyro bias


def _window_sums(values: np.ndarray, width: int) -> np.ndarray:
    """Sums over every window of `width` consecutive rows: (N, ...) -> (N - width + 1, ...)."""
    cumulative = np.concatenate([np.zeros((1,) + values.shape[1:]), np.cumsum(values, axis=0)])
    return cumulative[width:] - cumulative[:-width]


def still_samples(gyro_rad_s: np.ndarray, acc_m_s2: np.ndarray, rate_hz: float, config: ImuStageConfig
                  ) -> np.ndarray:
    """(N,) bool: samples inside a still window, from one sensor's gyro and acc (N, 3) (NaN = missing).

    A window of still_window_s is still when it has no missing sample; the gyro's RMS deviation over
    all axes is below still_gyro_std_rad_s and its mean below still_gyro_max_rad_s (a slow, steady
    turn has a low variance too); the accelerometer's mean magnitude lies within still_acc_tol_m_s2 of
    gravity and its RMS deviation over all axes is below still_acc_std_m_s2 (so the sensor does not tilt).
    Still stretches shorter than still_min_run_s are dropped: they are mostly motion dying away slowly.
    """
    n = len(gyro_rad_s)
    width = max(int(round(config.still_window_s * rate_hz)), 2)
    if n < width:
        return np.zeros(n, dtype=bool)
    valid = np.all(np.isfinite(gyro_rad_s), axis=1) & np.all(np.isfinite(acc_m_s2), axis=1)
    complete = _window_sums(valid.astype(float), width) == width

    def mean_and_variance(values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        values = np.where(valid[:, None], values, 0.0)
        mean = _window_sums(values, width) / width
        return mean, np.sum(_window_sums(values**2, width) / width - mean**2, axis=1)

    gyro_mean, gyro_var = mean_and_variance(gyro_rad_s)
    acc_mean, acc_var = mean_and_variance(acc_m_s2)
    still_window = (complete & (gyro_var < config.still_gyro_std_rad_s**2)
                    & (np.linalg.norm(gyro_mean, axis=1) < config.still_gyro_max_rad_s)
                    & (np.abs(np.linalg.norm(acc_mean, axis=1) - GRAVITY_M_S2) < config.still_acc_tol_m_s2)
                    & (acc_var < config.still_acc_std_m_s2**2))
    covered = np.convolve(still_window.astype(float), np.ones(width))[:n] > 0  # window k: samples k..k+width-1
    runs = _runs(covered)
    short = runs[runs[:, 1] - runs[:, 0] < config.still_min_run_s * rate_hz]
    for first, stop in short:
        covered[first:stop] = False
    return covered


def _runs(flags: np.ndarray) -> np.ndarray:
    """(R, 2) [first, stop) of the runs of True in flags (N,)."""
    edges = np.diff(np.concatenate([[0], flags.astype(np.int8), [0]]))
    return np.stack([np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)], axis=-1)


def estimate_gyro_bias(imu: UniformImu, config: ImuStageConfig) -> GyroBias:
    """Per sensor the mean gyro over its still samples; with less than min_still_s of them, zero and
    flagged unknown."""
    n_sensors = len(imu.sensors)
    bias, from_still, still_s = np.zeros((n_sensors, 3)), np.zeros(n_sensors, dtype=bool), np.zeros(n_sensors)
    for k, sensor in enumerate(imu.sensors):
        still = still_samples(imu.gyro_rad_s[k], imu.acc_m_s2[k], imu.rate_hz, config)
        still_s[k] = still.sum() / imu.rate_hz
        if still_s[k] >= config.min_still_s:
            bias[k], from_still[k] = imu.gyro_rad_s[k, still].mean(axis=0), True
            log.info("IMU %s: gyro bias %s rad/s from %.1f s still", sensor, np.round(bias[k], 5), still_s[k])
        else:
            log.warning("IMU %s: only %.1f s still (need %.1f s); gyro bias unknown, taken as zero",
                        sensor, still_s[k], config.min_still_s)
    return GyroBias(bias_rad_s=bias, from_still=from_still, still_s=still_s)


# --------------------------------------------------------------------------------------------------
# clock offset


def _gaussian_kernels(sigma_samples: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Offsets k and the Gaussian weights g(k), g(k) k, g(k) k^2 (truncated at 4 sigma)."""
    half = max(int(np.ceil(4.0 * sigma_samples)), 1)
    k = np.arange(-half, half + 1, dtype=float)
    g = np.exp(-0.5 * (k / max(sigma_samples, 1e-9)) ** 2)
    return k, g, g * k, g * k**2


def smooth(values: np.ndarray, valid: np.ndarray, sigma_samples: float) -> np.ndarray:
    """Zero-phase Gaussian low-pass along axis 0 of (T, C) values, ignoring invalid rows (T,); NaN
    where less than MIN_KERNEL_MASS of the kernel lies on valid rows."""
    _, g, _, _ = _gaussian_kernels(sigma_samples)
    weight = valid.astype(float)
    mass = correlate1d(weight, g, mode="constant")
    total = correlate1d(np.where(valid[:, None], values, 0.0), g, axis=0, mode="constant")
    return np.where((mass >= MIN_KERNEL_MASS * g.sum())[:, None], total / np.maximum(mass, 1e-12)[:, None], np.nan)


def smooth_derivative(values: np.ndarray, valid: np.ndarray, sigma_samples: float, dt_s: float) -> np.ndarray:
    """Time derivative (T, C) of (T, C) values by Gaussian-weighted local linear fits, ignoring invalid
    rows: with every row valid, the derivative of the `smooth` output, so both share one filter."""
    k, g, gk, gk2 = _gaussian_kernels(sigma_samples)
    weight = valid.astype(float)
    y = np.where(valid[:, None], values, 0.0)
    # correlate1d: out[i] = sum_k w[k] x[i + k], so the moments are about row i
    s0, s1, s2 = (correlate1d(weight, w, mode="constant") for w in (g, gk, gk2))
    y0, y1 = (correlate1d(y, w, axis=0, mode="constant") for w in (g, gk))
    det = s0 * s2 - s1**2
    ok = (s0 >= MIN_KERNEL_MASS * g.sum()) & (det > 1e-9 * np.maximum(s0, 1e-12) ** 2)
    slope = (s0[:, None] * y1 - s1[:, None] * y0) / np.where(ok, det, 1.0)[:, None]
    return np.where(ok[:, None], slope / dt_s, np.nan)


def link_angular_speed(t_s: np.ndarray, joints_m: np.ndarray, link: int, smoothing_s: float) -> np.ndarray:
    """(F,) angular speed (rad/s) of link `link`'s direction, from joints (F, 7, 3) at times (F,), any
    fixed frame; NaN where a joint is missing. The direction is low-passed as the gyro is (smooth)."""
    parent, child = LINKS[link]
    vector = joints_m[:, child] - joints_m[:, parent]
    with np.errstate(invalid="ignore", divide="ignore"):
        direction = vector / np.linalg.norm(vector, axis=-1, keepdims=True)
    valid = np.all(np.isfinite(direction), axis=-1)
    dt = float(np.median(np.diff(t_s)))
    u = smooth(direction, valid, smoothing_s / dt)
    du = smooth_derivative(direction, valid, smoothing_s / dt, dt)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.linalg.norm(np.cross(u, du), axis=-1) / np.sum(u * u, axis=-1)


def link_speed_noise(t_s: np.ndarray, joints_m: np.ndarray, sigma_m: np.ndarray, link: int, smoothing_s: float
                     ) -> np.ndarray:
    """(F,) standard deviation (rad/s) of the noise in `link_angular_speed`, from each joint's position
    sigma (F, 7) (metres per axis; NaN or inf: unknown): the link direction's sigma per frame,
    (sigma_parent^2 + sigma_child^2) / length^2, through the local linear fit's weights (frames where
    the link is seen but a sigma unknown make it inf)."""
    parent, child = LINKS[link]
    seen = np.all(np.isfinite(joints_m[:, [parent, child]]), axis=(1, 2))
    length = np.median(np.linalg.norm(joints_m[seen, child] - joints_m[seen, parent], axis=-1)) if seen.any() else 1.0
    variance = (sigma_m[:, parent] ** 2 + sigma_m[:, child] ** 2) / length**2
    unknown = seen & ~np.isfinite(variance)
    dt = float(np.median(np.diff(t_s)))
    _, _, gk, gk2 = _gaussian_kernels(smoothing_s / dt)
    # the slope of a weighted linear fit is sum g_k k y_k / sum g_k k^2: its variance sums (g_k k)^2 sigma_k^2
    spread = correlate1d(seen.astype(float), gk2, mode="constant")
    total = correlate1d(np.where(seen & ~unknown, variance, 0.0), gk**2, mode="constant")
    ok = (spread > 0) & (correlate1d(unknown.astype(float), gk**2, mode="constant") == 0)
    return np.where(ok, np.sqrt(total) / np.where(ok, spread, 1.0) / dt, np.inf)


def _normalised_xcorr(x: np.ndarray, y: np.ndarray, mask: np.ndarray, weight: np.ndarray
                      ) -> tuple[np.ndarray, np.ndarray]:
    """Weighted Pearson correlation per row of x (L, F) with y (F,) over mask (L, F), frame weights (F,);
    returns (L,) and the effective number of pairs (L,), (sum w)^2 / sum w^2 (the count for equal weights)."""
    w = np.where(mask, weight[None, :], 0.0)
    total = w.sum(axis=1)
    safe = np.maximum(total, 1e-300)
    x_mean = np.sum(w * np.where(mask, x, 0.0), axis=1) / safe
    y_mean = np.sum(w * y[None, :], axis=1) / safe
    dx, dy = np.where(mask, x - x_mean[:, None], 0.0), np.where(mask, y[None, :] - y_mean[:, None], 0.0)
    denominator = np.sqrt(np.sum(w * dx**2, axis=1) * np.sum(w * dy**2, axis=1))
    with np.errstate(invalid="ignore", divide="ignore"):
        effective = np.where(total > 0, total**2 / np.sum(w**2, axis=1), 0.0)
        ncc = np.where((mask.sum(axis=1) > 2) & (denominator > 0), np.sum(w * dx * dy, axis=1) / denominator,
                       np.nan)
    return ncc, effective


def _parabolic_peak(curve: np.ndarray, lags_s: np.ndarray) -> tuple[float, float, bool]:
    """Lag and value of the maximum of a sampled curve (L,), refined by a parabola through the peak
    and its neighbours; False where the maximum lies on the edge of the range."""
    k = int(np.nanargmax(curve))
    if k == 0 or k == len(curve) - 1 or not np.all(np.isfinite(curve[k - 1:k + 2])):
        return float(lags_s[k]), float(curve[k]), False
    left, centre, right = curve[k - 1:k + 2]
    curvature = left - 2.0 * centre + right
    shift = 0.5 * (left - right) / curvature if curvature < 0 else 0.0
    step = lags_s[1] - lags_s[0]
    return float(lags_s[k] + shift * step), float(centre - 0.25 * (left - right) * shift), True


def _lagged_gyro_speed(imu: UniformImu, k: int, bias_rad_s: np.ndarray, t_camera_s: np.ndarray,
                       lags_s: np.ndarray, smoothing_s: float) -> tuple[np.ndarray, np.ndarray, float]:
    """Sensor k's low-passed angular speed (bias removed) at t_camera - lag for every lag and camera
    frame: values (L, F), known (L, F), and its standard deviation over the recording (rad/s).

    A gyro sample at t_i is the mean rate over [t_i, t_i + 1/rate], so it belongs to t_i + 0.5/rate.
    """
    rate = imu.rate_hz
    gyro = smooth(imu.gyro_rad_s[k] - bias_rad_s, imu.valid[k], smoothing_s * rate)
    speed = np.linalg.norm(gyro, axis=-1)  # NaN where the smoothing lacked samples
    known = np.isfinite(speed)
    if known.sum() < 2:
        return np.zeros((len(lags_s), len(t_camera_s))), np.zeros((len(lags_s), len(t_camera_s)), bool), 0.0
    t_rate = imu.t_s + 0.5 / rate
    at = t_camera_s[None, :] - lags_s[:, None]  # IMU-clock times matching each camera frame, per lag
    after = np.clip(np.searchsorted(t_rate, at), 1, len(t_rate) - 1)
    inside = known[after - 1] & known[after] & (at >= t_rate[0]) & (at <= t_rate[-1])
    return np.interp(at, t_rate[known], speed[known]), inside, float(np.std(speed[known]))


def _vision_arrays(vision: JointTrack, vision_sigma_m: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    """Camera times (F,) and joints (F, 7, 3) of a vision estimate, checked (and its sigmas' shape)."""
    t_camera = np.asarray(vision.t_s, dtype=float)
    joints = np.asarray(vision.joints_world_m, dtype=float)
    if joints.shape != (len(t_camera), 7, 3) or len(t_camera) < 3 or np.any(np.diff(t_camera) <= 0):
        raise InputError(None, f"vision joints {joints.shape} at {len(t_camera)} times; expected (F, 7, 3), "
                               "F >= 3, at strictly increasing times")
    if vision_sigma_m is not None and np.shape(vision_sigma_m) != (len(t_camera), 7):
        raise InputError(None, f"vision joint sigmas {np.shape(vision_sigma_m)}; expected ({len(t_camera)}, 7)")
    return t_camera, joints


def _link_curves(imu: UniformImu, bias: GyroBias, vision: JointTrack, vision_sigma_m: np.ndarray | None,
                 pairs: Sequence[tuple[int, int]], lags_s: np.ndarray, config: ImuStageConfig,
                 check_gain: bool = False, partial_overlap: bool = False
                 ) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """Normalised cross-correlation (P, L) over lags_s of sensor k's angular speed with link j's seen by
    vision, for every (k, j) in `pairs`, their effective overlaps in frames (P,) (0: left out) and why
    pairs were left out. A pair needs min_overlap_s at every lag, or with `partial_overlap` at some
    (the others are NaN). `check_gain` refuses a gyro in deg/s (_check_gyro_gain)."""
    t_camera, joints = _vision_arrays(vision, vision_sigma_m)
    camera_dt = float(np.median(np.diff(t_camera)))
    curves, overlap, reasons = np.full((len(pairs), len(lags_s)), np.nan), np.zeros(len(pairs)), []
    gyro: dict[int, tuple] = {}
    seen: dict[int, tuple[np.ndarray, np.ndarray]] = {}
    for p, (k, link) in enumerate(pairs):
        sensor = imu.sensors[k]
        if k not in gyro:
            gyro[k] = _lagged_gyro_speed(imu, k, bias.bias_rad_s[k], t_camera, lags_s, config.smoothing_s)
            if gyro[k][2] < config.min_signal_rad_s:
                reasons.append(f"{sensor} barely moves (angular speed std {gyro[k][2]:.3f} rad/s)")
        speed_imu, known, spread = gyro[k]
        if spread < config.min_signal_rad_s:
            continue
        if link not in seen:
            weight = np.ones(len(t_camera))
            if vision_sigma_m is not None:
                noise = link_speed_noise(t_camera, joints, np.asarray(vision_sigma_m, float), link, config.smoothing_s)
                weight = 1.0 / (noise**2 + config.model_sigma_rad_s**2)
            seen[link] = (link_angular_speed(t_camera, joints, link, config.smoothing_s), weight)
        speed_vision, weight = seen[link]
        mask = known & np.isfinite(speed_vision)[None, :] & (weight > 0)[None, :]
        curve, count = _normalised_xcorr(speed_imu, np.nan_to_num(speed_vision), mask, weight)
        enough = count * camera_dt >= config.min_overlap_s
        if partial_overlap:
            curve = np.where(enough, curve, np.nan)
        if not (enough.any() if partial_overlap else enough.all()) or not np.any(np.isfinite(curve)):
            reasons.append(f"{sensor} overlaps vision for {count.max() if partial_overlap else count.min():.0f} "
                           f"frames only ({config.min_overlap_s:g} s needed)")
            continue
        curves[p], overlap[p] = curve, (np.median(count[enough]) if partial_overlap else count.min())
        if check_gain:
            _check_gyro_gain(sensor, speed_imu, speed_vision, mask, curve)
    return curves, overlap, reasons


def _combine(curves: np.ndarray, overlap: np.ndarray) -> np.ndarray:
    """The sensors' curves (S, L) averaged by their overlaps (S,) or (S, L), NaN lags left out; NaN where
    no sensor has a value."""
    w = np.where(np.isfinite(curves), overlap[:, None] if overlap.ndim == 1 else overlap, 0.0)
    total = w.sum(axis=0)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(total > 0, np.sum(w * np.nan_to_num(curves), axis=0) / total, np.nan)


def fine_lags(rate_hz: float, max_lag_s: float, centre_s: float = 0.0) -> np.ndarray:
    """Lags (L,) in steps of one IMU sample within centre_s +- max_lag_s."""
    steps = int(np.floor(max_lag_s * rate_hz + 1e-9))
    return centre_s + np.arange(-steps, steps + 1) / rate_hz


def estimate_clock_offset(imu: UniformImu, bias: GyroBias, vision: JointTrack, links: Sequence[int],
                          config: ImuStageConfig, prior_offset_s: float = 0.0,
                          vision_sigma_m: np.ndarray | None = None, centre_s: float = 0.0) -> ClockOffset:
    """Camera-IMU clock offset from vision joints (F, 7, 3) over camera time and each sensor's link
    (skeleton.LINKS index, one per sensor), searched within centre_s +- max_lag_s; falls back to
    prior_offset_s, flagged, where untrustworthy.

    With `vision_sigma_m` (F, 7), each joint's position sigma per axis, every frame weighs
    1 / (noise^2 + model_sigma_rad_s^2), noise the sigma of vision's angular speed there
    (link_speed_noise): far from the camera vision's speed is mostly noise and barely counts. Without
    it every frame weighs the same. The overlap is the weights' effective number of frames.

    Raises InputError where a sensor's gyro moves ~57 times faster than its link (deg/s, not rad/s).
    """
    lags = fine_lags(imu.rate_hz, config.max_lag_s, centre_s)
    curves, pairs, reasons = _link_curves(imu, bias, vision, vision_sigma_m, list(enumerate(links)), lags, config,
                                          check_gain=True)
    sensor_offset, sensor_quality = np.full(len(imu.sensors), np.nan), np.full(len(imu.sensors), np.nan)
    for k in np.flatnonzero(pairs > 0):
        sensor_offset[k], sensor_quality[k], _ = _parabolic_peak(curves[k], lags)
    if reasons:
        log.info("clock offset: %s", "; ".join(reasons))
    used = pairs > 0
    offset, quality, reason = prior_offset_s, 0.0, "; ".join(reasons)
    if used.any():
        peak, quality, inside = _parabolic_peak(_combine(curves[used], pairs[used]), lags)
        quality = max(quality, 0.0)
        if not inside:
            reason = f"correlation peaks at the edge of the {centre_s:+g} +- {config.max_lag_s:g} s search range"
        elif quality < config.min_quality:
            reason = f"peak correlation {quality:.2f} below min_quality {config.min_quality:g}"
        else:
            offset, reason = peak, ""
    if reason:
        log.warning("camera-IMU clock offset not estimated (%s); keeping %.4f s", reason, prior_offset_s)
    else:
        per_sensor = ", ".join(f"{s} {o:+.4f}" for s, o in zip(imu.sensors, sensor_offset, strict=True)
                               if np.isfinite(o))
        log.info("camera-IMU clock offset %.4f s (quality %.2f; per sensor %s)", offset, quality, per_sensor)
    return ClockOffset(offset_s=float(offset), quality=float(quality), estimated=not reason, reason=reason,
                       sensor_offset_s=sensor_offset, sensor_quality=sensor_quality, lags_s=lags, ncc=curves)


def _check_gyro_gain(sensor: str, speed_imu: np.ndarray, speed_vision: np.ndarray, mask: np.ndarray,
                     curve: np.ndarray) -> None:
    """Refuse a gyro whose angular speed is ~57 times its link's (at the best lag): deg/s, not rad/s."""
    best = int(np.nanargmax(curve))
    m = mask[best]
    x, y = speed_imu[best, m], speed_vision[m]
    gain = float(np.cov(x, y)[0, 1] / np.var(y, ddof=1)) if m.sum() > 2 and np.var(y) > 0 else np.nan
    if DEG_GAIN_RANGE[0] <= gain <= DEG_GAIN_RANGE[1]:
        raise InputError(None, f"IMU {sensor}: gyro angular speed is {gain:.0f} times its link's seen by "
                               "vision; the gyro looks like deg/s, expected rad/s")


# --------------------------------------------------------------------------------------------------
# another clock: time units and a coarse offset


TIME_UNITS = ((1.0, "seconds"), (1e3, "milliseconds"), (1e6, "microseconds"), (1e9, "nanoseconds"))
"""Units of IMU sample times: the factor to seconds and the name."""
EPOCH_S = 1e8
"""IMU and camera clocks this far apart (over 3 years): one of them counts from the Unix epoch."""


def time_unit(streams: Sequence[ImuStream], rate_hz: float) -> tuple[float, str]:
    """The unit of the streams' sample times, from their median sample interval: seconds unless it is
    about 1e3, 1e6 or 1e9 times 1 / rate_hz (within a factor of 5)."""
    interval = float(np.median([np.median(np.diff(s.t_s)) for s in streams if len(s.t_s) > 1]))
    ratio = interval * rate_hz
    factor, name = min(TIME_UNITS, key=lambda u: abs(np.log10(ratio / u[0])))
    return (factor, name) if abs(np.log10(ratio / factor)) < np.log10(5.0) else (1.0, "seconds")


def to_seconds(streams: Sequence[ImuStream], rate_hz: float) -> tuple[tuple[ImuStream, ...], float]:
    """Streams whose sample times are in ms, us or ns (`time_unit`) converted to seconds, with one
    warning; and the factor applied (1: already seconds)."""
    factor, name = time_unit(streams, rate_hz)
    if factor == 1.0:
        return tuple(streams), factor
    interval = float(np.median([np.median(np.diff(s.t_s)) for s in streams if len(s.t_s) > 1]))
    log.warning("IMU sample times look like %s (median sample interval %.4g, expected %.4g s at %g Hz); "
                "divided by %g", name, interval, 1.0 / rate_hz, rate_hz, factor)
    return tuple(ImuStream(s.sensor, np.asarray(s.t_s, float) / factor, s.gyro_rad_s, s.acc_m_s2)
                 for s in streams), factor


COARSE_APART_S = 0.5
COARSE_MARGIN = 0.1
"""The coarse offset is ambiguous where a lag more than COARSE_APART_S from the best correlates within
COARSE_MARGIN as well (walking repeats every stride)."""
COARSE_CELLS = 4_000_000
"""Lags x frames evaluated at once by the coarse offset search (bounds its memory)."""


def clocks_disagree(imu_t_s: np.ndarray, camera_t_s: np.ndarray, offset_s: float) -> bool:
    """True where the IMU's span, shifted by offset_s, overlaps the camera's for less than half the
    shorter of the two: the IMU is on another clock."""
    first, last = imu_t_s[0] + offset_s, imu_t_s[-1] + offset_s
    overlap = min(last, camera_t_s[-1]) - max(first, camera_t_s[0])
    return overlap < 0.5 * min(last - first, camera_t_s[-1] - camera_t_s[0])


def coarse_clock_offset(imu: UniformImu, bias: GyroBias, vision: JointTrack, links: Sequence[int],
                        config: ImuStageConfig, vision_sigma_m: np.ndarray | None = None) -> ClockOffset:
    """The camera-IMU clock offset of an IMU on another clock, from the motion alone: the sensors'
    angular speeds against their links' (as `estimate_clock_offset`) at every lag, one camera frame
    apart, that leaves min_overlap_s of overlap. Not refined by a parabola: `estimate_clock_offset`
    around it does that. Flagged (estimated False) where no lag reaches min_quality."""
    t_camera, _ = _vision_arrays(vision, vision_sigma_m)
    step = float(np.median(np.diff(t_camera)))
    first = t_camera[0] - imu.t_s[-1] + config.min_overlap_s
    last = t_camera[-1] - imu.t_s[0] - config.min_overlap_s
    if last < first:
        return ClockOffset.prior(0.0, f"the IMU's {imu.t_s[-1] - imu.t_s[0]:.1f} s and the camera's "
                                      f"{t_camera[-1] - t_camera[0]:.1f} s cannot overlap for "
                                      f"{config.min_overlap_s:g} s")
    lags = first + np.arange(int(np.floor((last - first) / step)) + 1) * step
    per_chunk = max(COARSE_CELLS // len(t_camera), 1)
    curves, overlap = np.full((len(links), len(lags)), np.nan), np.zeros((len(links), len(lags)))
    for start in range(0, len(lags), per_chunk):
        chunk = slice(start, start + per_chunk)
        c, o, _ = _link_curves(imu, bias, vision, vision_sigma_m, list(enumerate(links)), lags[chunk], config,
                               partial_overlap=True)
        curves[:, chunk], overlap[:, chunk] = c, o[:, None]
    combined = _combine(curves, overlap)
    if not np.any(np.isfinite(combined)):
        return ClockOffset.prior(0.0, "no sensor moves while vision sees its link")
    best = int(np.nanargmax(combined))
    quality = float(combined[best])
    far = np.where(np.abs(lags - lags[best]) > COARSE_APART_S, combined, np.nan)
    second = int(np.nanargmax(far)) if np.any(np.isfinite(far)) else best
    reason = ""
    if quality < config.min_quality:
        reason = f"best correlation {quality:.2f} (at offset {lags[best]:.3f} s) below min_quality {config.min_quality:g}"
    elif second != best and combined[second] > quality - COARSE_MARGIN:
        reason = (f"ambiguous: correlation {quality:.2f} at offset {lags[best]:.3f} s and {combined[second]:.2f} at "
                  f"{lags[second]:.3f} s (a repetitive motion)")
    return ClockOffset(offset_s=float(lags[best]), quality=quality, estimated=not reason, reason=reason,
                       sensor_offset_s=np.full(len(links), np.nan), sensor_quality=np.full(len(links), np.nan),
                       lags_s=lags, ncc=curves)


def _describe_clock_gap(imu_t_s: np.ndarray, camera_t_s: np.ndarray, prior_offset_s: float) -> str:
    """'IMU sample times a-b s, camera frames c-d s (... apart: ...)' for the messages about another clock."""
    apart = float(np.median(camera_t_s) - np.median(imu_t_s + prior_offset_s))
    kind = "one clock counts from the Unix epoch" if abs(apart) > EPOCH_S else "another clock"
    return (f"IMU sample times {imu_t_s[0] + prior_offset_s:.3f}-{imu_t_s[-1] + prior_offset_s:.3f} s and camera "
            f"frames {camera_t_s[0]:.3f}-{camera_t_s[-1]:.3f} s barely overlap ({abs(apart):.4g} s apart: {kind})")


# --------------------------------------------------------------------------------------------------
# sensor labels


Mapping = tuple[tuple[str, str], ...]
"""A relabelling of the IMU streams: pairs (label in the recording, the sensor it really is)."""

MAPPING_CANDIDATES: tuple[tuple[str, Mapping], ...] = (
    ("r_shank and l_shank look swapped", (("r_shank", "l_shank"), ("l_shank", "r_shank"))),
    ("r_thigh and l_thigh look swapped", (("r_thigh", "l_thigh"), ("l_thigh", "r_thigh"))),
    ("the left and right legs look swapped (r_thigh and l_thigh, r_shank and l_shank)",
     (("r_thigh", "l_thigh"), ("l_thigh", "r_thigh"), ("r_shank", "l_shank"), ("l_shank", "r_shank"))),
    ("r_thigh and r_shank look swapped", (("r_thigh", "r_shank"), ("r_shank", "r_thigh"))),
    ("l_thigh and l_shank look swapped", (("l_thigh", "l_shank"), ("l_shank", "l_thigh"))),
)
"""The plausible labelling mistakes the mapping check scores against the labels as given."""


@dataclass(frozen=True)
class MappingCheck:
    """The IMU labels against vision: the labels' correlation and the best plausible alternative's."""

    labelled_quality: float
    """Peak correlation of the sensors' angular speeds with their labelled links' (0 where not computed)."""
    mapping: Mapping
    """The best alternative ((): none computed)."""
    description: str
    """What the alternative says, e.g. 'r_shank and l_shank look swapped'."""
    quality: float
    """Its peak correlation."""
    moved_labelled: float
    """Correlation, at each labelling's own peak lag, of the sensors the alternative relabels: as labelled..."""
    moved_alternative: float
    """...and relabelled."""
    suggested: bool
    """The alternative beats the labels by mapping_margin and reaches min_quality."""


def mapping_text(mapping: Mapping) -> str:
    """'[[r_shank, l_shank], [l_shank, r_shank]]': the YAML of perception.imu.mapping."""
    return "[" + ", ".join(f"[{a}, {b}]" for a, b in mapping) + "]"


def relabel(streams: Sequence[ImuStream], mapping: Mapping) -> tuple[ImuStream, ...]:
    """Streams with each label that `mapping` names replaced by the sensor it really is, in the order
    of the labels (a permutation of them: pipeline.core.config checks it). InputError where a mapping names
    a sensor the recording lacks."""
    rename = dict(mapping)
    names = [s.sensor for s in streams]
    missing = sorted(set(rename) - set(names))
    if missing:
        raise InputError(None, f"perception.imu.mapping relabels {', '.join(missing)}, which the recording "
                               f"does not have (sensors: {', '.join(names)})")
    renamed = {rename.get(s.sensor, s.sensor): s for s in streams}
    return tuple(ImuStream(name, renamed[name].t_s, renamed[name].gyro_rad_s, renamed[name].acc_m_s2)
                 for name in names)


def compose(first: Mapping, then: Mapping) -> Mapping:
    """The relabelling `first` followed by `then`, as one (labels that end where they began left out)."""
    a, b = dict(first), dict(then)
    labels = list(dict.fromkeys([*a, *b]))
    return tuple((label, b.get(a.get(label, label), a.get(label, label))) for label in labels
                 if b.get(a.get(label, label), a.get(label, label)) != label)


def _relabel_uniform(imu: UniformImu, bias: GyroBias, mapping: Mapping) -> tuple[UniformImu, GyroBias]:
    """`relabel` for resampled streams and their biases: the sensors keep their order, each now holding
    the data of the label `mapping` turns into it."""
    rename = dict(mapping)
    order = [{rename.get(s, s): k for k, s in enumerate(imu.sensors)}[s] for s in imu.sensors]
    gaps = sorted((ImuGap(rename.get(g.sensor, g.sensor), g.t_start_s, g.t_stop_s) for g in imu.gaps),
                  key=lambda g: (imu.sensors.index(g.sensor), g.t_start_s))
    return (UniformImu(imu.sensors, imu.t_s, imu.gyro_rad_s[order], imu.acc_m_s2[order], tuple(gaps)),
            GyroBias(bias.bias_rad_s[order], bias.from_still[order], bias.still_s[order]))


def check_mapping(imu: UniformImu, bias: GyroBias, vision: JointTrack, link_of: dict[str, int],
                  config: ImuStageConfig, vision_sigma_m: np.ndarray | None = None, centre_s: float = 0.0
                  ) -> MappingCheck:
    """Score the IMU labels against the plausible mistakes (MAPPING_CANDIDATES among the sensors
    present): for each labelling, the combined peak correlation (as `estimate_clock_offset`, within
    centre_s +- max_lag_s) of every sensor's angular speed with the vision angular speed of the link
    its labelling puts it on (`link_of`: sensor -> skeleton.LINKS index)."""
    names = imu.sensors
    candidates = [(text, m) for text, m in MAPPING_CANDIDATES if all(a in names for a, _ in m)]
    none = MappingCheck(0.0, (), "", 0.0, float("nan"), float("nan"), False)
    if not candidates:
        return none
    lags = fine_lags(imu.rate_hz, config.max_lag_s, centre_s)
    pairs = sorted({(k, link_of[dict(m).get(s, s)]) for _, m in [("", ())] + candidates for k, s in enumerate(names)})
    curves, overlap, _ = _link_curves(imu, bias, vision, vision_sigma_m, pairs, lags, config)
    index = {pair: p for p, pair in enumerate(pairs)}

    def score(mapping: Mapping) -> tuple[float, np.ndarray]:
        rows = [index[(k, link_of[dict(mapping).get(s, s)])] for k, s in enumerate(names)]
        rows = [p for p in rows if overlap[p] > 0]
        if not rows:
            return 0.0, np.full(len(names), np.nan)
        combined = _combine(curves[rows], overlap[rows])
        if not np.any(np.isfinite(combined)):
            return 0.0, np.full(len(names), np.nan)
        best = int(np.nanargmax(combined))
        at_peak = np.array([curves[index[(k, link_of[dict(mapping).get(s, s)])], best] for k, s in enumerate(names)])
        return float(combined[best]), at_peak

    labelled, labelled_at_peak = score(())
    scored = [(score(m), text, m) for text, m in candidates]
    (quality, at_peak), text, mapping = max(scored, key=lambda item: item[0][0])
    moved = [names.index(a) for a, _ in mapping]

    def mean(values: np.ndarray) -> float:
        return float(np.mean(values[np.isfinite(values)])) if np.any(np.isfinite(values)) else float("nan")

    suggested = quality >= config.min_quality and quality - labelled >= config.mapping_margin
    return MappingCheck(labelled, mapping, text, quality, mean(labelled_at_peak[moved]), mean(at_peak[moved]),
                        bool(suggested))


# --------------------------------------------------------------------------------------------------
# the whole stage


def _log_gaps(gaps: Sequence[ImuGap]) -> None:
    """One warning per sensor with gaps (a count, the total and the longest where there are several)."""
    for sensor in dict.fromkeys(g.sensor for g in gaps):
        mine = [g for g in gaps if g.sensor == sensor]
        longest = max(mine, key=lambda g: g.duration_s)
        if len(mine) == 1:
            log.warning("IMU %s: no samples for %.3f s (t_imu %.3f-%.3f s), kept as a gap", sensor,
                        longest.duration_s, longest.t_start_s, longest.t_stop_s)
        else:
            log.warning("IMU %s: %d gaps without samples, %.3f s in all, the longest %.3f s (t_imu %.3f-%.3f s), "
                        "kept as gaps", sensor, len(mine), sum(g.duration_s for g in mine), longest.duration_s,
                        longest.t_start_s, longest.t_stop_s)


def clean_imu(streams: Sequence[ImuStream], config: ImuStageConfig, vision: JointTrack | None = None,
              placements: Sequence[ImuPlacement] = (), prior_offset_s: float = 0.0,
              vision_sigma_m: np.ndarray | None = None) -> ImuClean:
    """Check, relabel (config.mapping), put the sample times in seconds, resample, estimate the gyro
    bias and (with a vision estimate of the joints, and optionally their position sigmas (F, 7)) the
    clock offset and check the labels; the result is on camera time. Sensors go on the links of
    `placements` where given, else on their usual ones (records.SENSOR_LINK). Without vision, or
    where the estimate is not trusted, `prior_offset_s` (e.g. RecordingMeta.imu_clock_offset_s) is
    applied and the result flagged.

    An IMU on another clock (its span, with the prior, overlaps the camera's for less than half) is
    aligned on the motion first (`coarse_clock_offset`), or refused (InputError) where that fails.
    Labels that fit vision clearly worse than a plausible mistake's (`check_mapping`) are warned
    about, or relabelled with config.fix_mapping.
    """
    check_imu_units(streams)
    placed = {p.sensor: p.link for p in placements}
    unknown = [s.sensor for s in streams if s.sensor not in placed and s.sensor not in SENSOR_LINK]
    if unknown:
        raise InputError(None, f"IMU {unknown[0]}: no placement and not one of {', '.join(SENSOR_LINK)}")
    mapping = tuple(config.mapping)
    if mapping:
        streams = relabel(streams, mapping)
        log.warning("IMU labels relabelled by perception.imu.mapping %s", mapping_text(mapping))
    streams, time_factor = to_seconds(streams, config.rate_hz)
    imu = resample(streams, config)
    bias = estimate_gyro_bias(imu, config)
    link_of = {s: placed.get(s, SENSOR_LINK.get(s)) for s in imu.sensors}
    centre = 0.0
    if vision is None:
        log.warning("no vision estimate of the joints: camera-IMU clock offset kept at %.4f s", prior_offset_s)
        offset = ClockOffset.prior(prior_offset_s, "no vision estimate of the joints")
    else:
        t_camera = np.asarray(vision.t_s, dtype=float)
        if len(t_camera) > 2 and clocks_disagree(imu.t_s, t_camera, prior_offset_s):
            gap = _describe_clock_gap(imu.t_s, t_camera, prior_offset_s)
            coarse = coarse_clock_offset(imu, bias, vision, [link_of[s] for s in imu.sensors], config, vision_sigma_m)
            if not coarse.estimated:
                raise InputError(None, f"{gap}, and the motion does not align them ({coarse.reason}); set "
                                       "imu_clock_offset_s in recording.yaml (t_camera = t_imu + offset)")
            log.warning("%s; aligned on the motion at offset %.3f s (correlation %.2f), refined below", gap,
                        coarse.offset_s, coarse.quality)
            centre = prior_offset_s = coarse.offset_s
        check = check_mapping(imu, bias, vision, link_of, config, vision_sigma_m, centre)
        if check.suggested:
            advice = ("relabelled (perception.imu.fix_mapping)" if config.fix_mapping else
                      "re-run with --fix-imu-mapping to relabel them, or set perception.imu.mapping to "
                      f"{mapping_text(check.mapping)}")
            log.warning("IMU labels: %s (correlation with vision's link rates %.2f as labelled, %.2f relabelled; "
                        "all sensors %.2f against %.2f); %s", check.description, check.moved_labelled,
                        check.moved_alternative, check.labelled_quality, check.quality, advice)
            if config.fix_mapping:
                imu, bias = _relabel_uniform(imu, bias, check.mapping)
                mapping = compose(mapping, check.mapping)
        offset = estimate_clock_offset(imu, bias, vision, [link_of[s] for s in imu.sensors], config, prior_offset_s,
                                       vision_sigma_m, centre)
    return ImuClean(
        sensors=imu.sensors, t_s=imu.t_s + offset.offset_s, gyro_rad_s=imu.gyro_rad_s, acc_m_s2=imu.acc_m_s2,
        gyro_bias_rad_s=bias.bias_rad_s, bias_from_still=bias.from_still, clock_offset_s=offset.offset_s,
        offset_quality=offset.quality, offset_estimated=offset.estimated,
        gaps=tuple(g.shifted(offset.offset_s) for g in imu.gaps), mapping=mapping, time_factor=time_factor,
    )
