"""Foot-contact classifier: L2 logistic regression on each leg's thigh and shank IMU features.

Features of one leg at every IMU sample (both legs share the model: the link frames of both legs have
x lateral right -> left, y forward, z along the link, so the signs agree):

- per sensor (thigh, shank): the sagittal rate gyro_x, |gyro|, acc_y / g and acc_z / g (the link's
  tilt), |acc| - g (the dynamic part);
- gyro_x and |acc| - g of both sensors shifted by `lags_s` (past and future: the data is offline);
- per window in `windows_s`: the centred moving mean and standard deviation of |gyro| and |acc| - g.

Features are standardised with the training mean and scale, stored with the model. The probability
per foot becomes contacts (threshold, then phases shorter than `min_phase_s` merged into their
neighbours) and gait events: a heel strike where a contact phase starts, a toe-off where it ends, timed
where the probability crosses the threshold (interpolated between samples).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Sequence

import numpy as np

from learning.artifacts import load_artifact, save_artifact
from pipeline.core.errors import InputError
from pipeline.core.records import ACTIVITIES, FEET, Contacts, GaitEvents, ImuStream, merge_short_runs

if TYPE_CHECKING:
    from pipeline.core.config import ContactTrainingConfig

log = logging.getLogger(__name__)

KIND = "contact"
VERSION = 1
"""Format version of contact artifacts."""
GRAVITY_M_S2 = 9.81
WALKING = ACTIVITIES.index("walking")
LEG_SENSORS = {"r": ("r_thigh", "r_shank"), "l": ("l_thigh", "l_shank")}
"""The sensors whose features classify each foot (FEET order)."""


MIN_WINDOW_VALID = 0.5
"""A windowed feature needs this share of its window's samples (NaN in an IMU gap elsewhere)."""


def _moving(values: np.ndarray, width: int) -> tuple[np.ndarray, np.ndarray]:
    """Centred moving mean and standard deviation over `width` samples along axis 0 (edges: nearest), of
    the valid (finite) samples: NaN where fewer than MIN_WINDOW_VALID of the window's are, so a gap stays
    local (a running sum would carry its NaN to every later sample). Without NaN, the plain moving ones."""
    from scipy.ndimage import uniform_filter1d

    valid = np.isfinite(values)
    filled = np.where(valid, values, 0.0)
    share = uniform_filter1d(valid.astype(float), width, axis=0, mode="nearest")
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = uniform_filter1d(filled, width, axis=0, mode="nearest") / share
        square = uniform_filter1d(filled**2, width, axis=0, mode="nearest") / share
        enough = share >= MIN_WINDOW_VALID
        return np.where(enough, mean, np.nan), np.where(enough, np.sqrt(np.maximum(square - mean**2, 0.0)), np.nan)


def _shifted(values: np.ndarray, lag: int) -> np.ndarray:
    """values[i + lag] along axis 0, the edge sample repeated beyond the ends."""
    index = np.clip(np.arange(len(values)) + lag, 0, len(values) - 1)
    return values[index]


def n_features(windows_s: Sequence[float], lags_s: Sequence[float]) -> int:
    """Length of one leg's feature row (`leg_features`)."""
    per_sensor = 5 + 2 * 2 * len(windows_s) + 2 * len(lags_s)  # raw, windowed mean/std, shifted
    return 2 * per_sensor


def leg_features(thigh: ImuStream, shank: ImuStream, windows_s: Sequence[float], lags_s: Sequence[float]
                 ) -> np.ndarray:
    """Features (N, F) of one leg at the shank's samples (the thigh is interpolated onto them)."""
    t = np.asarray(shank.t_s, dtype=float)
    dt = float(np.median(np.diff(t)))
    columns, dynamic = [], []
    for stream in (thigh, shank):
        gyro, acc = np.asarray(stream.gyro_rad_s, float), np.asarray(stream.acc_m_s2, float)
        if stream is not shank and not np.array_equal(stream.t_s, t):
            gyro = np.stack([np.interp(t, stream.t_s, g) for g in gyro.T], -1)
            acc = np.stack([np.interp(t, stream.t_s, a) for a in acc.T], -1)
        rate = np.linalg.norm(gyro, axis=-1)
        shock = np.linalg.norm(acc, axis=-1) - GRAVITY_M_S2
        columns += [gyro[:, 0], rate, acc[:, 1] / GRAVITY_M_S2, acc[:, 2] / GRAVITY_M_S2, shock]
        dynamic += [gyro[:, 0], shock]
        for window in windows_s:
            width = max(int(round(window / dt)), 1)
            for value in (rate, shock):
                columns += list(_moving(value, width))
    signals = np.stack(dynamic, -1)
    for lag in lags_s:
        columns += list(_shifted(signals, int(round(lag / dt))).T)
    return np.stack(columns, -1)


def foot_features(streams: Sequence[ImuStream], windows_s: Sequence[float], lags_s: Sequence[float],
                  source: str | Path | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(t_s (N,), features (N, 2, F)) for the right and left feet, on the right shank's clock.

    The left leg's features are interpolated onto that clock where its sensors sample at other times.
    Raises InputError (naming `source`) when a leg sensor is missing.
    """
    by_name = {s.sensor: s for s in streams}
    missing = [name for pair in LEG_SENSORS.values() for name in pair if name not in by_name]
    if missing:
        raise InputError(source, f"contact classifier needs IMUs {', '.join(sum(LEG_SENSORS.values(), ()))}; "
                                 f"missing {', '.join(missing)}")
    t = np.asarray(by_name[LEG_SENSORS["r"][1]].t_s, dtype=float)
    feet = []
    for foot in FEET:
        thigh, shank = (by_name[name] for name in LEG_SENSORS[foot])
        f = leg_features(thigh, shank, windows_s, lags_s)
        if not np.array_equal(shank.t_s, t):
            f = np.stack([np.interp(t, shank.t_s, column) for column in f.T], -1)
        feet.append(f)
    return t, np.stack(feet, axis=1)


@dataclass(frozen=True)
class ContactModel:
    """Logistic regression P(contact) = sigmoid(w . (f - mean) / scale + b), shared by both feet."""

    weights: np.ndarray
    """(F,) on standardised features."""
    bias: float
    feature_mean: np.ndarray
    """(F,)"""
    feature_scale: np.ndarray
    """(F,)"""
    windows_s: tuple[float, ...]
    lags_s: tuple[float, ...]
    threshold: float
    min_phase_s: float
    config_hash: str

    def __post_init__(self):
        for array in (self.weights, self.feature_mean, self.feature_scale):
            array.flags.writeable = False

    def probability_of(self, features: np.ndarray) -> np.ndarray:
        """P(contact) of raw feature rows (..., F) -> (...)."""
        z = ((features - self.feature_mean) / self.feature_scale) @ self.weights + self.bias
        return _sigmoid(z)

    def probability(self, streams: Sequence[ImuStream], clock_offset_s: float = 0.0,
                    source: str | Path | None = None) -> tuple[np.ndarray, np.ndarray]:
        """(t_s (N,), P (N, 2)): contact probability of the right and left foot at the IMU samples, with
        times on the camera clock (t_camera = t_imu + clock_offset_s)."""
        t, features = foot_features(streams, self.windows_s, self.lags_s, source)
        return t + clock_offset_s, self.probability_of(features)

    def probability_at(self, streams: Sequence[ImuStream], t_query: np.ndarray, clock_offset_s: float = 0.0,
                       source: str | Path | None = None) -> np.ndarray:
        """P(contact) (Q, 2) at camera times t_query (Q,), e.g. the keyframes: linear between IMU samples."""
        t, p = self.probability(streams, clock_offset_s, source)
        return np.stack([np.interp(t_query, t, p[:, f]) for f in range(len(FEET))], -1)

    def contacts(self, t_s: np.ndarray, probability: np.ndarray) -> Contacts:
        """Contacts (T, 2) from probabilities (T, 2): thresholded, short phases merged."""
        dt = float(np.median(np.diff(t_s)))
        min_len = max(int(round(self.min_phase_s / dt)), 1)
        flags = np.stack([merge_short_runs(p > self.threshold, lambda a, b: b - a, min_len)
                          for p in np.asarray(probability).T], -1)
        return Contacts(np.asarray(t_s, dtype=float), flags)

    def events(self, t_s: np.ndarray, probability: np.ndarray) -> GaitEvents:
        """Heel strikes and toe-offs, timed at the threshold crossing of the probability; none next to a
        NaN probability (an IMU gap: the edge's time is unknown)."""
        t_s, probability = np.asarray(t_s, dtype=float), np.asarray(probability, dtype=float)
        flags = self.contacts(t_s, probability).contact
        known = np.isfinite(probability)
        times, feet, kinds = [], [], []
        for f, foot in enumerate(FEET):
            edges = np.flatnonzero(np.diff(flags[:, f].astype(np.int8)))  # change between i and i + 1
            edges = edges[known[edges, f] & known[edges + 1, f]]
            p0, p1 = probability[edges, f], probability[edges + 1, f]
            w = np.clip((self.threshold - p0) / np.where(p1 != p0, p1 - p0, 1.0), 0.0, 1.0)
            times.append(t_s[edges] + w * (t_s[edges + 1] - t_s[edges]))
            feet.append(np.full(len(edges), foot))
            kinds.append(np.where(flags[edges + 1, f], "heel_strike", "toe_off"))
        t = np.concatenate(times)
        order = np.argsort(t, kind="stable")
        return GaitEvents(t[order], np.concatenate(feet)[order].astype("<U1"),
                          np.concatenate(kinds)[order].astype("<U11"))

    def save(self, path: str | Path) -> Path:
        arrays = {"weights": self.weights, "bias": np.float64(self.bias), "feature_mean": self.feature_mean,
                  "feature_scale": self.feature_scale}
        return save_artifact(path, KIND, VERSION, self.config_hash, arrays, windows_s=list(self.windows_s),
                             lags_s=list(self.lags_s), threshold=self.threshold, min_phase_s=self.min_phase_s,
                             feet=list(FEET))

    @classmethod
    def load(cls, path: str | Path) -> "ContactModel":
        from learning.artifacts import ArtifactError

        a = load_artifact(path, KIND, VERSION)
        windows, lags = a.field("windows_s", list), a.field("lags_s", list)
        if not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in windows + lags):
            raise ArtifactError(a.path, f"windows_s {windows} and lags_s {lags} must hold numbers (seconds)")
        model = cls(a["weights"].astype(float), float(a["bias"]), a["feature_mean"].astype(float),
                    a["feature_scale"].astype(float), tuple(map(float, windows)), tuple(map(float, lags)),
                    a.field("threshold", float), a.field("min_phase_s", float), a.field("config_hash", str))
        n = n_features(model.windows_s, model.lags_s)
        if not (model.weights.shape == model.feature_mean.shape == model.feature_scale.shape == (n,)):
            raise ArtifactError(a.path, f"weights of shape {model.weights.shape}; expected ({n},) for its windows "
                                        f"and lags")
        return model


def _sigmoid(z: np.ndarray) -> np.ndarray:
    return 0.5 * (1.0 + np.tanh(0.5 * z))


def fit_contact(features: np.ndarray, labels: np.ndarray, config: "ContactTrainingConfig", config_hash: str
                ) -> ContactModel:
    """Logistic regression of labels (N,) bool on feature rows (N, F): mean log-loss + l2/2 |w|^2, L-BFGS."""
    from scipy.optimize import minimize

    features, labels = np.asarray(features, float), np.asarray(labels, bool)
    if len(features) > config.max_samples:
        keep = np.sort(np.random.default_rng(config.seed).choice(len(features), config.max_samples, replace=False))
        features, labels = features[keep], labels[keep]
    if labels.all() or not labels.any():
        raise ValueError("fit_contact: the training labels hold one class only")
    mean = features.mean(axis=0)
    scale = features.std(axis=0)
    scale = np.where(scale > 1e-12, scale, 1.0)
    X = (features - mean) / scale
    y = labels.astype(float)
    n, F = X.shape

    def loss(theta: np.ndarray) -> tuple[float, np.ndarray]:
        w, b = theta[:F], theta[F]
        z = X @ w + b
        # log(1 + e^z) - y z, stably
        value = np.mean(np.logaddexp(0.0, z) - y * z) + 0.5 * config.l2 * w @ w
        r = (_sigmoid(z) - y) / n
        return value, np.concatenate([X.T @ r + config.l2 * w, [r.sum()]])

    result = minimize(loss, np.zeros(F + 1), jac=True, method="L-BFGS-B", options={"maxiter": 2000})
    if not result.success:
        log.warning("contact fit: L-BFGS stopped early (%s)", result.message)
    w, b = result.x[:F], float(result.x[F])
    return ContactModel(w, b, mean, scale, tuple(config.windows_s), tuple(config.lags_s), config.threshold,
                        config.min_phase_s, config_hash)


# --------------------------------------------------------------------------------------------------
# evaluation


@dataclass(frozen=True)
class EventTiming:
    """Detected gait events matched to the true ones (same foot and kind, nearest within a tolerance)."""

    errors_s: np.ndarray
    """(E,) detected - true time of every matched true event."""
    true_events: int
    detected_events: int

    @property
    def matched(self) -> int:
        return len(self.errors_s)

    def median_abs_frames(self, rate_hz: float = 30.0) -> float:
        return float(np.median(np.abs(self.errors_s)) * rate_hz) if self.matched else float("nan")


def match_events(detected: GaitEvents, truth: GaitEvents, tolerance_s: float = 0.2) -> EventTiming:
    """Each true event's nearest detected event of the same foot and kind, if within `tolerance_s`."""
    errors = []
    for foot in FEET:
        for kind in ("heel_strike", "toe_off"):
            d = np.asarray(detected.t_s)[(detected.foot == foot) & (detected.kind == kind)]
            t = np.asarray(truth.t_s)[(truth.foot == foot) & (truth.kind == kind)]
            if len(d) == 0 or len(t) == 0:
                continue
            nearest = d[np.argmin(np.abs(d[None, :] - t[:, None]), axis=1)]
            error = nearest - t
            errors.append(error[np.abs(error) <= tolerance_s])
    return EventTiming(np.concatenate(errors) if errors else np.zeros(0), len(truth.t_s), len(detected.t_s))


@dataclass(frozen=True)
class ContactCase:
    """One recording to evaluate on: its IMU streams and the true contacts and events (camera clock)."""

    streams: tuple[ImuStream, ...]
    clock_offset_s: float
    """t_camera = t_imu + clock_offset_s."""
    truth: Contacts
    """True contacts on the truth clock (any rate at or above the keyframe rate)."""
    activity: np.ndarray
    """(T,) activity codes on truth.t_s."""
    events: GaitEvents


@dataclass(frozen=True)
class ContactEvaluation:
    """Per-frame accuracy of the thresholded, merged contacts, and gait-event timing."""

    accuracy_imu: float
    """Over all IMU samples (both feet)."""
    accuracy_keyframe: float
    """Over all keyframes (both feet), the contact of the nearest IMU sample."""
    accuracy_walking_keyframe: float
    """Over the keyframes labelled walking."""
    timing: EventTiming
    keyframe_rate_hz: float

    def to_dict(self) -> dict:
        return {"accuracy_imu": self.accuracy_imu, "accuracy_keyframe": self.accuracy_keyframe,
                "accuracy_walking_keyframe": self.accuracy_walking_keyframe,
                "events_true": self.timing.true_events, "events_detected": self.timing.detected_events,
                "events_matched": self.timing.matched,
                "median_abs_event_error_frames": self.timing.median_abs_frames(self.keyframe_rate_hz),
                "mean_event_error_frames": float(np.mean(self.timing.errors_s) * self.keyframe_rate_hz)
                if self.timing.matched else float("nan")}


def _nearest(t_s: np.ndarray, values: np.ndarray, t_query: np.ndarray) -> np.ndarray:
    """values (T, ...) at the sample of t_s (T,) nearest to each t_query (Q,)."""
    right = np.clip(np.searchsorted(t_s, t_query), 1, len(t_s) - 1)
    left = right - 1
    pick = np.where(np.abs(t_query - t_s[left]) <= np.abs(t_s[right] - t_query), left, right)
    return values[pick]


def contact_labels(truth: Contacts, t_s: np.ndarray) -> np.ndarray:
    """True contacts (Q, 2) at times t_s (Q,) on the truth clock (nearest truth sample)."""
    return _nearest(np.asarray(truth.t_s, float), np.asarray(truth.contact, bool), np.asarray(t_s, float))


def evaluate_contact(model: ContactModel, cases: Sequence[ContactCase], keyframe_rate_hz: float = 30.0,
                     tolerance_s: float = 0.2) -> ContactEvaluation:
    """Accuracy at the IMU and keyframe rates and event timing, pooled over `cases`."""
    hits = np.zeros((3, 2))  # rows: imu, keyframe, walking keyframe; columns: correct, total
    detected, true, errors = 0, 0, []
    for case in cases:
        t, p = model.probability(case.streams, case.clock_offset_s)
        flags = model.contacts(t, p).contact
        inside = (t >= case.truth.t_s[0]) & (t <= case.truth.t_s[-1])
        right = flags[inside] == contact_labels(case.truth, t[inside])
        frames = case.truth.t_s[0] + np.arange(int((case.truth.t_s[-1] - case.truth.t_s[0]) * keyframe_rate_hz) + 1) \
            / keyframe_rate_hz
        frames = frames[(frames >= t[0]) & (frames <= t[-1])]
        at_frames = _nearest(t, flags, frames) == contact_labels(case.truth, frames)
        walking = _nearest(np.asarray(case.truth.t_s, float), np.asarray(case.activity), frames) == WALKING
        for row, ok in enumerate((right, at_frames, at_frames[walking])):
            hits[row] += (ok.sum(), ok.size)
        timing = match_events(model.events(t, p), case.events, tolerance_s)
        detected, true = detected + timing.detected_events, true + timing.true_events
        errors.append(timing.errors_s)
    accuracy = hits[:, 0] / np.maximum(hits[:, 1], 1)
    timing = EventTiming(np.concatenate(errors) if errors else np.zeros(0), true, detected)
    return ContactEvaluation(*map(float, accuracy), timing, keyframe_rate_hz)
