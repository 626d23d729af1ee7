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
5. `clean_imu`: all of it, the clock shifted to camera time.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy.ndimage import correlate1d

from pipeline.config import ImuStageConfig
from pipeline.errors import InputError
from pipeline.records import (
    GRAVITY_M_S2,
    SENSOR_LINK,
    ImuPlacement,
    ImuStream,
    JointTrack,
    _Frozen,
    imu_units_problem,
)
from pipeline.skeleton import LINKS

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
    for gap in gaps:
        log.warning("IMU %s: no samples for %.3f s (t_imu %.3f-%.3f s), kept as a gap", gap.sensor,
                    gap.duration_s, gap.t_start_s, gap.t_stop_s)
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


def estimate_clock_offset(imu: UniformImu, bias: GyroBias, vision: JointTrack, links: Sequence[int],
                          config: ImuStageConfig, prior_offset_s: float = 0.0,
                          vision_sigma_m: np.ndarray | None = None) -> ClockOffset:
    """Camera-IMU clock offset from vision joints (F, 7, 3) over camera time and each sensor's link
    (skeleton.LINKS index, one per sensor); falls back to prior_offset_s, flagged, where untrustworthy.

    With `vision_sigma_m` (F, 7), each joint's position sigma per axis, every frame weighs
    1 / (noise^2 + model_sigma_rad_s^2), noise the sigma of vision's angular speed there
    (link_speed_noise): far from the camera vision's speed is mostly noise and barely counts. Without
    it every frame weighs the same. The overlap is the weights' effective number of frames.

    Raises InputError where a sensor's gyro moves ~57 times faster than its link (deg/s, not rad/s).
    """
    t_camera = np.asarray(vision.t_s, dtype=float)
    joints = np.asarray(vision.joints_world_m, dtype=float)
    if joints.shape != (len(t_camera), 7, 3) or len(t_camera) < 3 or np.any(np.diff(t_camera) <= 0):
        raise InputError(None, f"vision joints {joints.shape} at {len(t_camera)} times; expected (F, 7, 3), "
                               "F >= 3, at strictly increasing times")
    if vision_sigma_m is not None and np.shape(vision_sigma_m) != (len(t_camera), 7):
        raise InputError(None, f"vision joint sigmas {np.shape(vision_sigma_m)}; expected ({len(t_camera)}, 7)")
    max_steps = int(np.floor(config.max_lag_s * imu.rate_hz + 1e-9))
    lags = np.arange(-max_steps, max_steps + 1) / imu.rate_hz
    camera_dt = float(np.median(np.diff(t_camera)))
    n_sensors = len(imu.sensors)
    curves = np.full((n_sensors, len(lags)), np.nan)
    pairs = np.zeros(n_sensors)
    sensor_offset, sensor_quality = np.full(n_sensors, np.nan), np.full(n_sensors, np.nan)
    reasons = []
    for k, sensor in enumerate(imu.sensors):
        speed_imu, known, spread = _lagged_gyro_speed(imu, k, bias.bias_rad_s[k], t_camera, lags,
                                                      config.smoothing_s)
        if spread < config.min_signal_rad_s:
            reasons.append(f"{sensor} barely moves (angular speed std {spread:.3f} rad/s)")
            continue
        speed_vision = link_angular_speed(t_camera, joints, links[k], config.smoothing_s)
        weight = np.ones(len(t_camera))
        if vision_sigma_m is not None:
            noise = link_speed_noise(t_camera, joints, np.asarray(vision_sigma_m, float), links[k],
                                     config.smoothing_s)
            weight = 1.0 / (noise**2 + config.model_sigma_rad_s**2)
        mask = known & np.isfinite(speed_vision)[None, :] & (weight > 0)[None, :]
        curve, count = _normalised_xcorr(speed_imu, np.nan_to_num(speed_vision), mask, weight)
        if count.min() * camera_dt < config.min_overlap_s or not np.any(np.isfinite(curve)):
            reasons.append(f"{sensor} overlaps vision for {count.min() * camera_dt:.1f} s only")
            continue
        curves[k], pairs[k] = curve, count.min()
        sensor_offset[k], sensor_quality[k], _ = _parabolic_peak(curve, lags)
        _check_gyro_gain(sensor, speed_imu, speed_vision, mask, curve)
    if reasons:
        log.info("clock offset: %s", "; ".join(reasons))
    used = pairs > 0
    offset, quality, reason = prior_offset_s, 0.0, "; ".join(reasons)
    if used.any():
        combined = np.sum(np.nan_to_num(curves[used]) * pairs[used, None], axis=0) / pairs[used].sum()
        peak, quality, inside = _parabolic_peak(combined, lags)
        quality = max(quality, 0.0)
        if not inside:
            reason = f"correlation peaks at the edge of the +-{config.max_lag_s:g} s search range"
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
# the whole stage


def clean_imu(streams: Sequence[ImuStream], config: ImuStageConfig, vision: JointTrack | None = None,
              placements: Sequence[ImuPlacement] = (), prior_offset_s: float = 0.0,
              vision_sigma_m: np.ndarray | None = None) -> ImuClean:
    """Check, resample, estimate the gyro bias and (with a vision estimate of the joints, and optionally
    their position sigmas (F, 7)) the clock offset; the result is on camera time. Sensors go on the
    links of `placements` where given, else on their usual ones (records.SENSOR_LINK). Without vision,
    or where the estimate is not trusted, `prior_offset_s` (e.g. RecordingMeta.imu_clock_offset_s) is
    applied and the result flagged."""
    check_imu_units(streams)
    placed = {p.sensor: p.link for p in placements}
    unknown = [s.sensor for s in streams if s.sensor not in placed and s.sensor not in SENSOR_LINK]
    if unknown:
        raise InputError(None, f"IMU {unknown[0]}: no placement and not one of {', '.join(SENSOR_LINK)}")
    imu = resample(streams, config)
    bias = estimate_gyro_bias(imu, config)
    if vision is None:
        log.warning("no vision estimate of the joints: camera-IMU clock offset kept at %.4f s", prior_offset_s)
        offset = ClockOffset.prior(prior_offset_s, "no vision estimate of the joints")
    else:
        links = [placed.get(s, SENSOR_LINK.get(s)) for s in imu.sensors]
        offset = estimate_clock_offset(imu, bias, vision, links, config, prior_offset_s, vision_sigma_m)
    return ImuClean(
        sensors=imu.sensors, t_s=imu.t_s + offset.offset_s, gyro_rad_s=imu.gyro_rad_s, acc_m_s2=imu.acc_m_s2,
        gyro_bias_rad_s=bias.bias_rad_s, bias_from_still=bias.from_still, clock_offset_s=offset.offset_s,
        offset_quality=offset.quality, offset_estimated=offset.estimated,
        gaps=tuple(g.shifted(offset.offset_s) for g in imu.gaps),
    )
