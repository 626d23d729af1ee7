"""Clinical outcomes from a skeleton trajectory (DESIGN.md "Clinical outcomes").

Everything here reads plain arrays, `t_s` (K,) and `joints_m` (K, 7, 3) in the world frame (z up), so the
same functions score an estimate and the ground truth (`truth/joints.csv` + `truth/contacts.csv`).

Definitions (the pelvis is the midpoint of the two hip joints):

- Joint angles (degrees in angles.csv), sagittal: the sagittal plane is vertical and holds the body's
  forward direction (`body_forward_xy`: direction of travel, knee bending directions and the hip axis
  r_hip -> l_hip crossed with up, smoothed). Hip flexion: angle from the trunk's downward line
  (sternum -> pelvis) to the thigh (hip -> knee), both projected onto that plane, positive with the
  thigh in front, 0 with thigh and trunk aligned (about 90 seated upright). Knee flexion: angle between
  the thigh and the shank (knee -> ankle), the knee being a hinge, 0 for a straight leg.
- Gait events: heel strike where a foot's contact starts, toe-off where it ends (contact probabilities
  thresholded, phases shorter than `min_phase_s` merged). Without contacts, from foot kinematics (Zeni
  et al. 2008): heel strike at the ankle's forward-most and toe-off at its rear-most excursion about the
  pelvis along the direction of travel, while walking.
- Steps (GAITRite convention): a footprint is the ankle's median position over the first half of its
  stance. Step time and length run from the opposite foot's previous heel strike; length is measured
  along the line of progression, the current foot's stride (its previous footprint to this one). Step
  width is the distance of the opposite footprint from that line. Stride = two steps of the same foot.
  Step and stride parameters count only steady gait: the steps inside the timed zone of a 10MWT or
  4MGS, else every walking bout without its first and last `bout_trim_steps` heel strikes and without
  steps whose stride turns more than `max_turn_deg`.
- Cadence = steps per minute while walking (GAITRite: steps / ambulation time): 60 x the number of
  steps counted / the time they span (heel strike to heel strike), i.e. 60 / their mean step time. It
  counts every step of one stretch of walking, turns included, so that a mistimed heel strike inside
  it moves only its two neighbouring steps and cancels: the steps inside the timed zone of a 10MWT or
  4MGS; in a TUG the steps of its walk (walk out, turn, walk back: from the end of standing up to the
  start of the turn-and-sit); else every walking bout without its first and last `bout_trim_steps`
  heel strikes. (Straight steps only would cut a TUG into two runs of 2-4 steps whose ends, the steps
  into and out of the turn, carry the event timing error in full.)
- 10MWT (4MGS): time over the middle 6 m (4 m) of the walk: first crossings of the timed lines by the
  pelvis' progress along the course (course metadata from recording.yaml, else the longest walking bout,
  its start as the start line); speed = distance / time.
- Sit-to-stand (kinematics): each rise of the pelvis through the middle of its seated and standing
  heights is one stand-up, each fall one sit-down. A transition starts where the first of trunk lean and
  pelvis height leaves its level before the transition by `transition_threshold` of its excursion, and
  ends where the last of them reaches its level after it likewise. The lean's level is the one it holds
  just then (median of the `smoothing_s` before the start, after the end; found back from the lean's
  half-way point), so a seated posture shifted a second earlier or a flexion held at its peak does not
  move the time; the height's level is its 2nd/98th percentile around the transition. Motion starts
  smoothly, so this marks the start a little later (and the end a little earlier) than a label of "any
  motion" would; it is the same definition on estimate and truth. With `sit_stand_source: activity`
  the changes of the activity labels are used instead.
- TUG: from the start of the first stand-up to the end of the last sit-down (seated again). Phases:
  sit-to-stand (to the end of standing up), walk out (to the start of the turn farthest from the chair),
  turn, walk back (to the start of the next turn, or to the start of sitting down), turn-and-sit (to
  seated). A turn is where the pelvis' direction of travel turns faster than `turn_rate_deg_s`. Its
  walk: from the end of standing up to the start of the turn-and-sit (of sitting down without a turn).
- 5xSTS: from the start of the first stand-up to the end of the fifth stand-up (standing fully for the
  fifth time); the clinical stopwatch convention that stops on standing after the fifth rise.

OUTCOME_DEFINITIONS says the same per outcome, for the user: outcomes.json and report.html carry it.

`clinical_outcomes` returns a JSON-ready dict; an outcome that does not apply to the test is absent, one
that applies but cannot be measured is absent and explained under "notes".
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import zlib
from dataclasses import dataclass

import numpy as np

from pipeline.core.config import OutputsConfig
from pipeline.core.records import ACTIVITIES, FEET, Contacts, GaitEvents, merge_short_runs, true_runs
from pipeline.core.signal import fill_nan, lowpass
from pipeline.core.skeleton import SIDES

log = logging.getLogger(__name__)

ANGLE_NAMES = ("r_hip_flexion", "r_knee_flexion", "l_hip_flexion", "l_knee_flexion")
"""Columns of `joint_angles`."""
TIMED_ZONES_M = {"10mwt": (2.0, 8.0), "gait4m": (1.0, 5.0)}
"""Timed zone (from, to) along the walk, from its start line, when recording.yaml has no course."""
GAIT_TESTS = ("10mwt", "gait4m", "tug", "fga", "free")
"""Tests whose outcomes include the spatio-temporal gait parameters."""
STANDS_5XSTS = 5
UP = np.array([0.0, 0.0, 1.0])
_WALKING, _STANDING_UP, _SITTING_DOWN = (ACTIVITIES.index(a) for a in ("walking", "standing_up", "sitting_down"))


# ----------------------------------------------------------------------------------------------------
# Signals


def _samples(t_s: np.ndarray, seconds: float) -> int:
    """Number of samples spanning `seconds` at the median sample interval (at least 1)."""
    dt = float(np.median(np.diff(t_s))) if len(t_s) > 1 else 1.0
    return max(int(round(seconds / dt)), 1)


def _smooth(x: np.ndarray, size: int) -> np.ndarray:
    """Centred moving average along axis 0 (edges held), NaN gaps interpolated first."""
    from scipy.ndimage import uniform_filter1d

    return uniform_filter1d(fill_nan(x), size=max(size, 1), axis=0, mode="nearest")


def pelvis_m(joints_m: np.ndarray) -> np.ndarray:
    """Midpoint of the hip joints (..., 3) of joints_m (..., 7, 3)."""
    return 0.5 * (joints_m[..., 1, :] + joints_m[..., 4, :])


def trunk_lean_rad(joints_m: np.ndarray) -> np.ndarray:
    """Angle of the trunk (pelvis -> sternum) from the vertical (...,) of joints_m (..., 7, 3), radians."""
    trunk = joints_m[..., 0, :] - pelvis_m(joints_m)
    return np.arctan2(np.linalg.norm(trunk[..., :2], axis=-1), trunk[..., 2])


def forward_xy(joints_m: np.ndarray) -> np.ndarray:
    """Unit horizontal forward direction of the pelvis (K, 2): hip axis (right -> left) crossed with up."""
    lateral = joints_m[:, 4] - joints_m[:, 1]
    forward = np.stack([lateral[:, 1], -lateral[:, 0]], -1)
    with np.errstate(invalid="ignore", divide="ignore"):
        return forward / np.linalg.norm(forward, axis=-1, keepdims=True)


def _signed_angle(a: np.ndarray, b: np.ndarray, axis: np.ndarray) -> np.ndarray:
    """Angle (K,) from a to b (K, 3) about axis (K, 3) (unit), after projecting both onto its plane."""
    a = a - np.sum(a * axis, -1, keepdims=True) * axis
    b = b - np.sum(b * axis, -1, keepdims=True) * axis
    return np.arctan2(np.sum(np.cross(a, b) * axis, -1), np.sum(a * b, -1))


def body_forward_xy(t_s: np.ndarray, joints_m: np.ndarray, config: OutputsConfig = OutputsConfig()) -> np.ndarray:
    """Unit horizontal forward direction of the body (K, 2), robust to a poorly seen hip axis.

    The smoothed sum of: the direction of travel (unit, while walking), each knee's bending direction
    (horizontal part of (thigh x shank) x up for unit thigh and shank: as long as sin of the knee angle),
    and 0.25 x the hip axis crossed with up (seen from the side, the hip axis lies along the noisy depth).
    """
    joints_m = fill_nan(joints_m)
    cue = 0.25 * np.nan_to_num(forward_xy(joints_m))
    for hip, knee, foot in (SIDES["r"], SIDES["l"]):
        thigh, shank = joints_m[:, knee] - joints_m[:, hip], joints_m[:, foot] - joints_m[:, knee]
        normal = np.cross(thigh, shank) / (np.linalg.norm(thigh, axis=-1) * np.linalg.norm(shank, axis=-1))[:, None]
        cue += np.nan_to_num(np.cross(normal, UP)[:, :2])
    walking, velocity = _walking_mask(t_s, joints_m, config)
    speed = np.linalg.norm(velocity, axis=-1, keepdims=True)
    cue += np.where(walking[:, None], velocity / np.maximum(speed, 1e-9), 0.0)
    forward = _smooth(cue, _samples(t_s, 2 * config.smoothing_s))
    with np.errstate(invalid="ignore", divide="ignore"):
        return forward / np.linalg.norm(forward, axis=-1, keepdims=True)


def joint_angles(t_s: np.ndarray, joints_m: np.ndarray, lowpass_hz: float = 0.0,
                 config: OutputsConfig = OutputsConfig()) -> np.ndarray:
    """Sagittal hip and knee flexion (K, 4) in ANGLE_NAMES order, radians (module docstring for the
    definitions); zero-phase 2nd-order Butterworth low-pass at `lowpass_hz` where > 0 and below Nyquist."""
    joints_m = np.asarray(joints_m, dtype=float)
    forward = body_forward_xy(t_s, joints_m, config)
    right = np.stack([forward[:, 1], -forward[:, 0], np.zeros(len(forward))], -1)  # forward x up
    trunk_down = pelvis_m(joints_m) - joints_m[:, 0]
    columns = []
    for hip, knee, foot in (SIDES["r"], SIDES["l"]):
        thigh = joints_m[:, knee] - joints_m[:, hip]
        shank = joints_m[:, foot] - joints_m[:, knee]
        columns.append(_signed_angle(trunk_down, thigh, right))
        cos = np.sum(thigh * shank, -1) / (np.linalg.norm(thigh, axis=-1) * np.linalg.norm(shank, axis=-1))
        columns.append(np.arccos(np.clip(cos, -1.0, 1.0)))
    return _lowpass(t_s, np.stack(columns, -1), lowpass_hz)


def _lowpass(t_s: np.ndarray, x: np.ndarray, cutoff_hz: float) -> np.ndarray:
    """pipeline.core.signal.lowpass at the samples' median rate; NaN samples stay NaN (gaps filled for the
    filter); off when cutoff_hz <= 0 or fewer than 16 samples."""
    if cutoff_hz <= 0 or len(t_s) < 16:
        return x
    rate_hz = 1.0 / float(np.median(np.diff(t_s)))
    if cutoff_hz >= 0.5 * rate_hz:
        log.warning("angle low-pass %.1f Hz is not below the Nyquist rate of %.1f Hz samples; not filtered",
                    cutoff_hz, rate_hz)
        return x
    missing = ~np.isfinite(x)
    if missing.all():
        return x
    filtered = lowpass(fill_nan(x), rate_hz, cutoff_hz)
    filtered[missing] = np.nan
    return filtered


# ----------------------------------------------------------------------------------------------------
# Gait events


def _event_record(times: list[np.ndarray], feet: list[np.ndarray], kinds: list[np.ndarray]) -> GaitEvents:
    t = np.concatenate(times) if times else np.zeros(0)
    foot = np.concatenate(feet) if feet else np.zeros(0, "<U1")
    kind = np.concatenate(kinds) if kinds else np.zeros(0, "<U11")
    order = np.lexsort((kind, t))
    return GaitEvents(t[order], foot[order].astype("<U1"), kind[order].astype("<U11"))


SAME_EVENT_S = 0.3
"""Events of one foot and kind closer than this are one event (kinematics' peaks lie at least this apart)."""


def _contact_edges(t_s: np.ndarray, p: np.ndarray, threshold: float, min_phase_s: float
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Times (E,) and heel-strike flags (E,) of the threshold crossings of one foot's P(contact) (K,), finite."""
    # a phase lasts from the crossing before its first sample to the crossing before the next phase's
    on = merge_short_runs(p >= threshold, lambda a, b: t_s[b - 1] - t_s[a - 1], min_phase_s)
    k = np.flatnonzero(on[1:] != on[:-1])
    p0, p1 = p[k], p[k + 1]
    with np.errstate(invalid="ignore", divide="ignore"):
        w = np.where(np.abs(p1 - p0) > 1e-12, (threshold - p0) / (p1 - p0), 0.5)
    w = np.where((w >= 0) & (w <= 1), w, 0.5)
    if np.all((p == 0) | (p == 1)):
        w = np.full(len(k), 0.5)
    return t_s[k] + w * (t_s[k + 1] - t_s[k]), on[k + 1]


def events_from_contacts(t_s: np.ndarray, contact: np.ndarray, threshold: float = 0.5,
                         min_phase_s: float = 0.1) -> GaitEvents:
    """Heel strikes (contact starts) and toe-offs (contact ends) from contact flags or probabilities.

    contact: (K, 2) right, left, bool or P(contact) at t_s (K,), NaN where unknown (an IMU gap). Each
    edge is placed where the probability crosses `threshold`, linearly interpolated between the two
    samples (the midpoint for flags); phases shorter than `min_phase_s` are merged into their neighbours
    first. Each stretch of known values is read alone: none is found across or inside an unknown one.
    """
    t_s = np.asarray(t_s, dtype=float)
    p = np.asarray(contact, dtype=float)
    times, feet, kinds = [], [], []
    for f, foot in enumerate(FEET):
        for a, b in true_runs(np.isfinite(p[:, f])):
            t, strike = _contact_edges(t_s[a:b], p[a:b, f], threshold, min_phase_s)
            times.append(t)
            feet.append(np.full(len(t), foot))
            kinds.append(np.where(strike, "heel_strike", "toe_off"))
    return _event_record(times, feet, kinds)


def contact_gaps(t_s: np.ndarray, contact: np.ndarray) -> list[tuple[str, float, float]]:
    """(foot, t_first_s, t_last_s) of every stretch of keyframes t_s (K,) whose contact (K, 2) is unknown (NaN)."""
    contact = np.asarray(contact, dtype=float)
    return [(foot, float(t_s[a]), float(t_s[b - 1])) for f, foot in enumerate(FEET)
            for a, b in true_runs(~np.isfinite(contact[:, f]))]


def _walking_mask(t_s: np.ndarray, joints_m: np.ndarray, config: OutputsConfig) -> tuple[np.ndarray, np.ndarray]:
    """Where the smoothed pelvis moves faster than walk_speed_min_m_s (K, ...), and its velocity (K, ..., 2),
    of joints_m (K, ..., 7, 3)."""
    pelvis = _smooth(pelvis_m(joints_m)[..., :2], _samples(t_s, config.smoothing_s))
    velocity = np.gradient(pelvis, t_s, axis=0)
    return np.linalg.norm(velocity, axis=-1) > config.walk_speed_min_m_s, velocity


def events_from_kinematics(t_s: np.ndarray, joints_m: np.ndarray, config: OutputsConfig = OutputsConfig()
                           ) -> GaitEvents:
    """Heel strikes and toe-offs from foot kinematics alone (Zeni et al. 2008), while walking.

    Heel strike at a forward peak, toe-off at a rear peak of the ankle's position relative to the pelvis
    along the direction of travel (peaks of prominence >= event_prominence_m, >= SAME_EVENT_S apart).
    """
    from scipy.signal import find_peaks

    t_s = np.asarray(t_s, dtype=float)
    joints_m = fill_nan(joints_m)
    walking, velocity = _walking_mask(t_s, joints_m, config)
    direction = _smooth(velocity, _samples(t_s, 2 * config.smoothing_s))
    with np.errstate(invalid="ignore", divide="ignore"):
        direction /= np.linalg.norm(direction, axis=-1, keepdims=True)
    pelvis = pelvis_m(joints_m)[:, :2]
    distance = _samples(t_s, SAME_EVENT_S)
    times, feet, kinds = [], [], []
    for foot, (_, _, ankle) in zip(FEET, (SIDES["r"], SIDES["l"])):
        rel = np.sum((joints_m[:, ankle, :2] - pelvis) * direction, -1)
        rel = np.where(np.isfinite(rel), rel, 0.0)
        for sign, kind in ((1.0, "heel_strike"), (-1.0, "toe_off")):
            peaks, _ = find_peaks(sign * rel, prominence=config.event_prominence_m, distance=distance)
            peaks = peaks[walking[peaks]]
            times.append(t_s[peaks])
            feet.append(np.full(len(peaks), foot))
            kinds.append(np.full(len(peaks), kind))
    return _event_record(times, feet, kinds)


def contacts_at(t_s: np.ndarray, contact: np.ndarray | Contacts) -> np.ndarray:
    """Contact flags or probabilities (K, 2) at t_s from an array on t_s or a Contacts record."""
    if isinstance(contact, Contacts):
        flags = contact.contact.astype(float)
        if len(contact.t_s) == len(t_s) and np.allclose(contact.t_s, t_s):
            return flags
        return np.stack([np.interp(t_s, contact.t_s, flags[:, f]) for f in range(2)], -1)
    contact = np.asarray(contact, dtype=float)
    if contact.shape != (len(t_s), 2):
        raise ValueError(f"contact {contact.shape}; expected ({len(t_s)}, 2) at the keyframes")
    return contact


def gait_events(t_s: np.ndarray, joints_m: np.ndarray, contact: np.ndarray | Contacts | None = None,
                config: OutputsConfig = OutputsConfig()) -> tuple[GaitEvents, str]:
    """Gait events from contacts when given, else from kinematics; returns them and their source. Where a
    foot's contact is unknown (contact_gaps: an IMU gap), that foot's events come from kinematics, from
    the last keyframe with a contact before to the first after, unless a contact event of the same kind
    lies within SAME_EVENT_S."""
    if contact is None:
        return events_from_kinematics(t_s, joints_m, config), "kinematics"
    t_s = np.asarray(t_s, dtype=float)
    contact = contacts_at(t_s, contact)
    events = events_from_contacts(t_s, contact, config.contact_threshold, config.min_phase_s)
    gaps = contact_gaps(t_s, contact)
    if not gaps:
        return events, "contacts"
    kinematic = events_from_kinematics(t_s, joints_m, config)
    keep = np.zeros(len(kinematic.t_s), bool)
    for foot, t0, t1 in gaps:
        k0, k1 = np.searchsorted(t_s, t0), np.searchsorted(t_s, t1)
        lo, hi = t_s[max(k0 - 1, 0)], t_s[min(k1 + 1, len(t_s) - 1)]
        keep |= (kinematic.foot == foot) & (kinematic.t_s > lo) & (kinematic.t_s < hi)
    for i in np.flatnonzero(keep):
        same = (events.foot == kinematic.foot[i]) & (events.kind == kinematic.kind[i])
        keep[i] = not np.any(np.abs(events.t_s[same] - kinematic.t_s[i]) < SAME_EVENT_S)
    merged = _event_record([events.t_s, kinematic.t_s[keep]], [events.foot, kinematic.foot[keep]],
                           [events.kind, kinematic.kind[keep]])
    return merged, "contacts, kinematics in IMU gaps"


# ----------------------------------------------------------------------------------------------------
# Steps


@dataclass(frozen=True)
class Steps:
    """Heel strikes in time order with their footprints, and the step/stride quantities ending at each."""

    t_s: np.ndarray
    """(S,) heel-strike times."""
    foot: np.ndarray
    """(S,) 'r' or 'l'."""
    footprint_m: np.ndarray
    """(S, 2) horizontal footprint position."""
    step_time_s: np.ndarray
    """(S,) from the opposite foot's previous heel strike; NaN where that is no step."""
    step_length_m: np.ndarray
    """(S,) along the line of progression (the current foot's stride); NaN without a stride."""
    step_width_m: np.ndarray
    """(S,) of the opposite footprint from the line of progression."""
    stride_time_s: np.ndarray
    stride_length_m: np.ndarray
    turn_rad: np.ndarray
    """(S,) change of the stride direction from the previous heel strike's stride."""


def steps_from_events(t_s: np.ndarray, joints_m: np.ndarray, events: GaitEvents, max_step_time_s: float = 2.0
                      ) -> Steps:
    """Footprints and GAITRite step/stride parameters at every heel strike (module docstring)."""
    t_s = np.asarray(t_s, dtype=float)
    hs = np.flatnonzero(events.kind == "heel_strike")
    t_hs, foot = events.t_s[hs], events.foot[hs]
    prints = np.full((len(hs), 2), np.nan)
    for i, (t0, f) in enumerate(zip(t_hs, foot)):
        later = (events.foot == f) & (events.kind == "toe_off") & (events.t_s > t0)
        t_to = events.t_s[later][0] if later.any() else t0 + 0.4
        ankle = SIDES[f][2]
        window = (t_s >= t0) & (t_s <= t0 + 0.5 * min(t_to - t0, max_step_time_s))
        if not window.any():
            window = np.arange(len(t_s)) == min(np.searchsorted(t_s, t0), len(t_s) - 1)
        prints[i] = np.nanmedian(joints_m[window, ankle, :2], axis=0) if np.isfinite(
            joints_m[window, ankle, :2]).any() else np.nan
    n = len(hs)
    nan = np.full(n, np.nan)
    step_time, step_len, width, stride_time, stride_len, turn = (nan.copy() for _ in range(6))
    if n >= 2:
        dt = np.diff(t_hs)
        ok = (foot[1:] != foot[:-1]) & (dt <= max_step_time_s)
        step_time[1:] = np.where(ok, dt, np.nan)
    if n >= 3:
        stride_ok = np.isfinite(step_time[2:]) & np.isfinite(step_time[1:-1])
        stride = prints[2:] - prints[:-2]
        length = np.linalg.norm(stride, axis=-1)
        with np.errstate(invalid="ignore", divide="ignore"):
            u = stride / length[:, None]
        step = prints[2:] - prints[1:-1]
        back = prints[1:-1] - prints[:-2]
        step_len[2:] = np.where(stride_ok, np.sum(step * u, -1), np.nan)
        width[2:] = np.where(stride_ok, np.abs(u[:, 0] * back[:, 1] - u[:, 1] * back[:, 0]), np.nan)
        stride_time[2:] = np.where(stride_ok, t_hs[2:] - t_hs[:-2], np.nan)
        stride_len[2:] = np.where(stride_ok, length, np.nan)
        angle = np.arctan2(u[:, 1], u[:, 0])
        turn[3:] = np.abs((np.diff(angle) + np.pi) % (2 * np.pi) - np.pi)
        turn[3:] = np.where(stride_ok[1:] & stride_ok[:-1], turn[3:], np.nan)
    return Steps(t_hs, foot, prints, step_time, step_len, width, stride_time, stride_len, turn)


def _steps_within(steps: Steps, window: tuple[float, float]) -> np.ndarray:
    """Which heel strikes (S,) end a step that starts and ends inside the window (t_start_s, t_end_s)."""
    lo, hi = window
    prev = np.concatenate([[np.nan], steps.t_s[:-1]])
    return (steps.t_s <= hi) & (prev >= lo) & np.isfinite(steps.step_time_s)


def _bout_steps(steps: Steps, trim: int) -> np.ndarray:
    """Which heel strikes (S,) end a step of a walking bout (a run of steps) without its first and last
    `trim` heel strikes."""
    keep = np.zeros(len(steps.t_s), bool)
    for start, stop in true_runs(np.isfinite(steps.step_time_s)):
        first, last = start - 1, stop - 1  # heel-strike indices of the bout
        lo, hi = first + trim, last - trim
        if hi > lo:
            keep[lo + 1:hi + 1] = True
    return keep


def _steady(steps: Steps, window: tuple[float, float] | None, config: OutputsConfig) -> np.ndarray:
    """Which heel strikes (S,) end a steady step: inside the timed window, or inside a walking bout
    without its first and last bout_trim_steps and without turning strides."""
    if window is not None:
        return _steps_within(steps, window)
    turning = np.nan_to_num(steps.turn_rad, nan=0.0) > np.deg2rad(config.max_turn_deg)
    return _bout_steps(steps, config.bout_trim_steps) & ~turning


def _span(t_s: np.ndarray, steps: Steps, keep: np.ndarray) -> dict:
    """Times and keyframes of the steps `keep` (S,): from the first one's start to the last heel strike."""
    first, last = steps.t_s[np.flatnonzero(keep)[0] - 1], steps.t_s[keep][-1]
    return {"t_start_s": round(float(first), 4), "t_end_s": round(float(last), 4),
            "frames": [int(np.searchsorted(t_s, first)), int(min(np.searchsorted(t_s, last), len(t_s) - 1))]}


def _summary(values: np.ndarray, unit: str, foot: np.ndarray | None = None, digits: int = 4) -> dict | None:
    ok = np.isfinite(values)
    if not ok.any():
        return None
    out = {"value": round(float(np.mean(values[ok])), digits), "unit": unit,
           "sd": round(float(np.std(values[ok])), digits), "n": int(ok.sum())}
    if foot is not None:
        for f, side in (("r", "right"), ("l", "left")):
            sel = ok & (foot == f)
            if sel.any():
                out[side] = round(float(np.mean(values[sel])), digits)
    return out


def gait_parameters(t_s: np.ndarray, steps: Steps, window: tuple[float, float] | None,
                    config: OutputsConfig = OutputsConfig(), walk: tuple[float, float] | None = None) -> dict:
    """Cadence (steps/min) over the steps of the walk, step and stride time (s) and length (m), step
    width (m) over steady steps (module docstring); each with its n, the heel-strike times and the
    keyframes used, the others also with mean ("value") and sd. window: the timed zone (t_start_s,
    t_end_s) of a 10MWT / 4MGS; walk: the walk of a TUG (t_start_s, t_end_s), for the cadence."""
    keep = _steady(steps, window, config)
    if keep.sum() < 2:
        return {}
    counted = window if walk is None else walk
    counted = _bout_steps(steps, config.bout_trim_steps) if counted is None else _steps_within(steps, counted)
    out = {}
    if counted.sum() >= 2:
        out["cadence"] = {"value": round(60.0 / float(np.mean(steps.step_time_s[counted])), 3), "unit": "steps/min",
                          "n": int(counted.sum()), **_span(t_s, steps, counted),
                          **bootstrap_interval(steps.step_time_s[counted], lambda x: 60.0 / np.mean(x, axis=-1),
                                               config, "cadence", 3)}
    foot = steps.foot[keep]
    for name, values, unit in (("step_time", steps.step_time_s[keep], "s"),
                               ("step_length", steps.step_length_m[keep], "m"),
                               ("stride_time", steps.stride_time_s[keep], "s"),
                               ("stride_length", steps.stride_length_m[keep], "m"),
                               ("step_width", steps.step_width_m[keep], "m")):
        summary = _summary(values, unit, foot)
        if summary is not None:
            out[name] = {**summary, **_span(t_s, steps, keep),
                         **bootstrap_interval(values, lambda x: np.mean(x, axis=-1), config, name, 4)}
    return out


# ----------------------------------------------------------------------------------------------------
# 95% intervals

MIN_BOOTSTRAP_STEPS = 3
"""Fewer steps than this get no bootstrap interval."""
BOOTSTRAP_METHOD = ("bootstrap over the steps used ({ci_bootstrap} resamples with replacement, seeded): value +- "
                    "t(0.975, n - 1) x the resampled statistic's sd x sqrt(n / (n - 1)); none under "
                    + str(MIN_BOOTSTRAP_STEPS) + " steps")
SAMPLED_METHOD = ("skeletons sampled from the joints' uncertainty ({ci_samples} of them, seeded: each keyframe's "
                  "joints Gaussian with the graph's marginal covariance, else independently with their sigmas, "
                  "times {ci_sigma_scale:g}; over time correlated over {ci_correlation_s:g} s), the outcome "
                  "measured on each: the value minus (median - 2.5th percentile) to the value plus (97.5th "
                  "percentile - median) of the sampled values")
_QUANTISED = (", each side and 1.96 sigma of the keyframe quantisation of the outcome's two event times "
              "(variance 2 dt^2 / 12) added in quadrature")


def bootstrap_interval(values: np.ndarray, statistic, config: OutputsConfig, name: str, digits: int) -> dict:
    """{"ci95": [lo, hi] | None, "ci95_method", and "ci95_note" when None}: the 95% interval of
    statistic(values) (a function of (..., n) arrays, along the last axis) by a seeded bootstrap over the
    finite values (S,) (BOOTSTRAP_METHOD; the t quantile and sqrt(n / (n - 1)) keep a few steps honest)."""
    from scipy import stats

    ok = np.asarray(values, dtype=float)
    ok = ok[np.isfinite(ok)]
    out: dict = {"ci95": None, "ci95_method": "bootstrap over steps"}
    if len(ok) < MIN_BOOTSTRAP_STEPS:
        out["ci95_note"] = f"{len(ok)} step(s): the bootstrap needs at least {MIN_BOOTSTRAP_STEPS}"
        return out
    rng = np.random.default_rng([config.ci_seed, _stream(name)])
    resampled = statistic(ok[rng.integers(0, len(ok), (config.ci_bootstrap, len(ok)))])
    n = len(ok)
    half = float(stats.t.ppf(0.975, n - 1) * np.std(resampled) * np.sqrt(n / (n - 1)))
    value = float(statistic(ok))
    out["ci95"] = [round(value - half, digits), round(value + half, digits)]
    return out


def _stream(name: str) -> int:
    """A fixed seed stream per outcome name, so one outcome's draws do not depend on the others'."""
    return zlib.crc32(name.encode())


SAMPLE_BATCH_DRAWS = 2_000_000
"""Random draws per batch of sampled_skeletons (each batch holds a few arrays of 8 bytes per draw)."""


def sampled_skeletons(t_s: np.ndarray, joints_m: np.ndarray, joint_sigma_m: np.ndarray,
                      config: OutputsConfig, joint_cov_m2: np.ndarray | None = None):
    """config.ci_samples skeletons in batches (K, B, 7, 3), time first: joints_m plus Gaussian errors with
    each keyframe's joint covariance joint_cov_m2 (K, 21, 21) (joint-major; the graph's marginals, which
    correlate the joints), else independent ones of sigma joint_sigma_m (K, 7, 3), times ci_sigma_scale;
    over time each a moving average over ci_correlation_s of white noise (unit variance); seeded. The
    draws come in the same order whatever the batch size, so the skeletons do not depend on it."""
    rng = np.random.default_rng([config.ci_seed, _stream("skeletons")])
    K = len(t_s)
    n = _samples(t_s, config.ci_correlation_s) if config.ci_correlation_s > 0 else 1
    if joint_cov_m2 is not None:
        cov = np.nan_to_num(np.asarray(joint_cov_m2, dtype=float), nan=0.0)
        scale = np.sqrt(np.clip(np.diagonal(cov, 0, 1, 2), 1e-18, None))  # Cholesky of the correlations
        corr = cov / scale[:, :, None] / scale[:, None, :] + 1e-9 * np.eye(cov.shape[-1])
        factor = np.linalg.cholesky(corr) * scale[:, :, None]
    else:
        factor = np.nan_to_num(np.asarray(joint_sigma_m, dtype=float), nan=0.0).reshape(K, -1)[:, :, None] \
            * np.eye(3 * joints_m.shape[1])
    factor = factor * config.ci_sigma_scale
    per_batch = max(1, SAMPLE_BATCH_DRAWS // ((K + n) * factor.shape[-1]))
    for first in range(0, config.ci_samples, per_batch):
        B = min(per_batch, config.ci_samples - first)
        summed = np.cumsum(rng.standard_normal((B, K + n, factor.shape[-1])), axis=1)
        white = (summed[:, n:] - summed[:, :-n]) / np.sqrt(n)
        errors = np.einsum("kij,bkj->kbi", factor, white).reshape((K, B) + joints_m.shape[1:])
        yield joints_m[:, None] + errors


def _event_outcomes(t_s: np.ndarray, skeletons_m: np.ndarray, activity: np.ndarray, test: str, course: dict,
                    names, config: OutputsConfig) -> dict[str, np.ndarray]:
    """The event-timed outcomes `names` (dotted) of the skeletons (K, S, 7, 3): name -> (S,) values, NaN
    where not measured. The signals are computed for all skeletons at once, the events of each in turn."""
    S = skeletons_m.shape[1]
    values = {name: np.full(S, np.nan) for name in names}
    if "gait_speed" in values:
        values["gait_speed"] = gait_speeds(t_s, skeletons_m, activity, test, course, config)
    if test in ("tug", "5xsts"):
        filled = fill_nan(skeletons_m)
        heading, walking = travel_heading_rad(t_s, filled, config) if test == "tug" else (None, None)
        for s, (transitions, _) in enumerate(_sit_stand_transitions(t_s, filled, activity, config)):
            with contextlib.suppress(_Absent):
                if test == "tug":
                    tug = timed_up_and_go(t_s, np.ascontiguousarray(filled[:, s]), transitions, config,
                                          (heading[:, s], walking[:, s]))
                    found = {"tug_time": tug["value"]} | {f"tug_time.phases.{k}": v["value"]
                                                         for k, v in tug.get("phases", {}).items()}
                else:
                    found = {"five_times_sit_to_stand_time": five_times_sit_to_stand(t_s, transitions)["value"]}
                for name, value in found.items():
                    if name in values:
                        values[name][s] = value
    return values


def event_intervals(out: dict, t_s: np.ndarray, joints_m: np.ndarray, joint_sigma_m: np.ndarray | None,
                    activity: np.ndarray, test: str, course: dict, config: OutputsConfig,
                    joint_cov_m2: np.ndarray | None = None) -> None:
    """Add ci95 (and ci95_method, ci95_note) to the event-timed outcomes of `out` (clinical_outcomes'
    dict): SAMPLED_METHOD; the TUG and 5xSTS times (transitions and turns fall on keyframes) with the
    keyframe quantisation in quadrature. None, with the reason, without joint sigmas or where the
    outcome is measured on fewer than half of the sampled skeletons."""
    targets = {}
    for name in ("gait_speed", "tug_time", "five_times_sit_to_stand_time"):
        if name in out:
            targets[name] = out[name]
            targets |= {f"{name}.phases.{k}": v for k, v in out[name].get("phases", {}).items()}
    if not targets:
        return
    if joint_sigma_m is None:
        for entry in targets.values():
            entry.update(ci95=None, ci95_method="sampled skeletons", ci95_note="no joint sigmas for this estimate")
        return
    batches = [_event_outcomes(t_s, skeletons, activity, test, course, targets, config)
               for skeletons in sampled_skeletons(t_s, joints_m, joint_sigma_m, config, joint_cov_m2)]
    dt = float(np.median(np.diff(t_s)))
    for name, entry in targets.items():
        x = np.concatenate([values[name] for values in batches])
        ok = np.isfinite(x)
        entry["ci95_method"] = "sampled skeletons" + ("" if name == "gait_speed" else " + keyframe quantisation")
        if ok.sum() < max(2, config.ci_samples / 2):
            entry.update(ci95=None, ci95_note=f"measured on only {int(ok.sum())} of {config.ci_samples} sampled "
                                              f"skeletons")
            continue
        # the sampled values' 2.5-97.5% spread about their median, moved onto the value: robust to the few
        # samples whose turn or transition the detection places elsewhere (an sd would blow up on them)
        lo, mid, hi = np.percentile(x[ok], [2.5, 50.0, 97.5])
        quantised = 0.0 if name == "gait_speed" else 1.96 ** 2 * 2.0 * dt ** 2 / 12.0
        below, above = np.sqrt((mid - lo) ** 2 + quantised), np.sqrt((hi - mid) ** 2 + quantised)
        entry["ci95"] = [round(entry["value"] - below, 4), round(entry["value"] + above, 4)]
        if not ok.all():
            entry["ci95_note"] = f"measured on {int(ok.sum())} of {config.ci_samples} sampled skeletons"


# ----------------------------------------------------------------------------------------------------
# Timed walk


def _course_line(test: str, course: dict, t_s: np.ndarray, joints_m: np.ndarray, activity: np.ndarray,
                 config: OutputsConfig, notes: list[str]) -> tuple[np.ndarray, np.ndarray, tuple[float, float], str]:
    """Start point (2,), unit direction (2,), timed zone (m from the start) and where they came from."""
    keys = ("start_xy_m", "direction_deg", "timed_from_m", "timed_to_m")
    if all(k in course for k in keys):
        angle = np.deg2rad(float(course["direction_deg"]))
        return (np.asarray(course["start_xy_m"], dtype=float), np.array([np.cos(angle), np.sin(angle)]),
                (float(course["timed_from_m"]), float(course["timed_to_m"])), "recording course")
    moving, _ = _walking_mask(t_s, joints_m, config)
    runs = true_runs(moving)
    if not len(runs):
        raise _Absent("no walking found (the pelvis never moves faster than "
                      f"{config.walk_speed_min_m_s} m/s)")
    start, stop = runs[np.argmax(runs[:, 1] - runs[:, 0])]
    labelled = activity[start:stop]
    if np.any(labelled >= 0) and np.mean(labelled[labelled >= 0] == _WALKING) < 0.5:
        notes.append("the longest walking bout is mostly not labelled walking")
    pelvis = fill_nan(pelvis_m(joints_m)[:, :2])
    a, b = pelvis[max(start - 1, 0)], pelvis[stop - 1]
    direction = (b - a) / max(np.linalg.norm(b - a), 1e-9)
    return a, direction, TIMED_ZONES_M[test], "detected walk (start of the longest walking bout)"


class _Absent(Exception):
    """An applicable outcome that cannot be measured on this trajectory; the text goes to "notes"."""


def _first_crossings(t_s: np.ndarray, x: np.ndarray, level: float, after: np.ndarray
                     ) -> tuple[np.ndarray, np.ndarray]:
    """Times (S,) of the first upward crossings of `level` by the columns of x (K, S), each at or after
    its sample `after` (S,) (interpolated), and the samples reached (S,); NaN and -1 where none."""
    above = (x >= level) & (np.arange(len(x))[:, None] >= after)
    found = above.any(axis=0)
    k = np.where(found, np.argmax(above, axis=0), -1)
    a, b, columns = np.maximum(k - 1, 0), np.maximum(k, 0), np.arange(x.shape[1])
    with np.errstate(invalid="ignore", divide="ignore"):  # the columns without a crossing are NaN below
        w = (level - x[a, columns]) / (x[b, columns] - x[a, columns])
        t = np.where(k == 0, t_s[0], t_s[a] + w * (t_s[b] - t_s[a]))
    return np.where(found, t, np.nan), k


def _zone_crossings(t_s: np.ndarray, skeletons_m: np.ndarray, start: np.ndarray, direction: np.ndarray,
                    zone: tuple[float, float], config: OutputsConfig) -> tuple[np.ndarray, ...]:
    """Where the pelvis of each skeleton (K, S, 7, 3) enters and leaves the timed zone along its course
    (start (S, 2), unit direction (S, 2)): entry times, samples, exit times, samples (S,) (NaN / -1
    where not crossed), and the progress (K, S) (averaged over crossing_window_s)."""
    rel = fill_nan(pelvis_m(skeletons_m)[..., :2]) - start
    progress = _smooth(rel[..., 0] * direction[:, 0] + rel[..., 1] * direction[:, 1],
                       _samples(t_s, config.crossing_window_s))
    enter_t, enter_k = _first_crossings(t_s, progress, zone[0], np.zeros(progress.shape[1], int))
    leave_t, leave_k = _first_crossings(t_s, progress, zone[1], enter_k)
    leave_t, leave_k = np.where(enter_k >= 0, leave_t, np.nan), np.where(enter_k >= 0, leave_k, -1)
    return enter_t, enter_k, leave_t, leave_k, progress


def gait_speeds(t_s: np.ndarray, skeletons_m: np.ndarray, activity: np.ndarray, test: str, course: dict,
                config: OutputsConfig = OutputsConfig()) -> np.ndarray:
    """timed_walk's gait speed (m/s, rounded as there) of each skeleton (K, S, 7, 3), at once (S,); NaN
    where not measured."""
    S = skeletons_m.shape[1]
    if all(k in course for k in ("start_xy_m", "direction_deg", "timed_from_m", "timed_to_m")):
        start, direction, zone, _ = _course_line(test, course, t_s, skeletons_m[:, 0], activity, config, [])
        start, direction = np.broadcast_to(start, (S, 2)), np.broadcast_to(direction, (S, 2))
    else:  # each skeleton's own walk
        start, direction, zone = np.full((S, 2), np.nan), np.full((S, 2), np.nan), TIMED_ZONES_M[test]
        for s in range(S):
            with contextlib.suppress(_Absent):
                start[s], direction[s], zone, _ = _course_line(test, course, t_s, skeletons_m[:, s], activity,
                                                               config, [])
    enter_t, _, leave_t, _, _ = _zone_crossings(t_s, skeletons_m, start, direction, zone, config)
    return np.array([round((zone[1] - zone[0]) / (float(b) - float(a)), 4) for a, b in zip(enter_t, leave_t)])


def timed_walk(t_s: np.ndarray, joints_m: np.ndarray, activity: np.ndarray, test: str, course: dict,
               config: OutputsConfig = OutputsConfig(), notes: list[str] | None = None) -> dict:
    """Gait speed over the timed zone of a 10MWT / 4MGS: time (s) between the pelvis' first crossings of
    the two timed lines (progress along the course averaged over crossing_window_s), speed (m/s)."""
    notes = [] if notes is None else notes
    start, direction, (lo, hi), source = _course_line(test, course, t_s, joints_m, activity, config, notes)
    enter_t, enter_k, leave_t, leave_k, progress = _zone_crossings(t_s, joints_m[:, None], start[None],
                                                                   direction[None], (lo, hi), config)
    if leave_k[0] < 0:
        raise _Absent(f"the pelvis does not cross the timed zone {lo:g}-{hi:g} m (it reaches "
                      f"{np.nanmax(progress):.2f} m along the course)")
    enter, leave = (float(enter_t[0]), int(enter_k[0])), (float(leave_t[0]), int(leave_k[0]))
    time_s = leave[0] - enter[0]
    return {"value": round((hi - lo) / time_s, 4), "unit": "m/s", "time_s": round(time_s, 4),
            "distance_m": hi - lo, "zone_m": [lo, hi], "t_start_s": round(enter[0], 4),
            "t_end_s": round(leave[0], 4), "frames": [enter[1], leave[1]], "course": source}


# ----------------------------------------------------------------------------------------------------
# Sit-to-stand


@dataclass(frozen=True)
class Transition:
    """One stand-up or sit-down."""

    kind: str
    """'stand_up' or 'sit_down'."""
    t_start_s: float
    t_end_s: float
    k_start: int
    k_end: int

    def as_dict(self) -> dict:
        return {"t_start_s": round(self.t_start_s, 4), "t_end_s": round(self.t_end_s, 4),
                "frames": [self.k_start, self.k_end]}


def _transitions_from_activity(t_s: np.ndarray, activity: np.ndarray) -> list[Transition]:
    out = []
    for code, kind in ((_STANDING_UP, "stand_up"), (_SITTING_DOWN, "sit_down")):
        for start, stop in true_runs(activity == code):
            end = min(stop, len(t_s) - 1)
            out.append(Transition(kind, float(t_s[start]), float(t_s[end]), int(start), int(end)))
    return sorted(out, key=lambda tr: tr.t_start_s)


def _last_within(x: np.ndarray, lo: int, hi: int, level: float, below: bool) -> int:
    """Last index in [lo, hi] where x is at or below (above) level; lo if none."""
    hit = np.flatnonzero(x[lo:hi + 1] <= level if below else x[lo:hi + 1] >= level)
    return lo + int(hit[-1]) if len(hit) else lo


def _first_within(x: np.ndarray, lo: int, hi: int, level: float, below: bool) -> int:
    """First index in [lo, hi] where x is at or below (above) level; hi if none."""
    hit = np.flatnonzero(x[lo:hi + 1] <= level if below else x[lo:hi + 1] >= level)
    return lo + int(hit[0]) if len(hit) else hi


def _running_medians(x: np.ndarray, size: int) -> tuple[np.ndarray, np.ndarray]:
    """Medians of x (K, ...) along axis 0 over the `size` samples before each sample and over the `size`
    samples after it (both ending / starting at the sample; shorter at the ends)."""
    K = len(x)
    pad = np.full((size - 1,) + x.shape[1:], np.nan)
    windows = np.lib.stride_tricks.sliding_window_view(np.concatenate([pad, x, pad]), size, axis=0)
    before, after = windows[:K], windows[size - 1:]
    if not np.isfinite(x).all():
        return np.nanmedian(before, axis=-1), np.nanmedian(after, axis=-1)
    # only the windows that reach into the padding need nanmedian (slow); the others hold no NaN
    short = min(size - 1, K)
    out_before, out_after = np.median(before, axis=-1), np.median(after, axis=-1)
    out_before[:short], out_after[K - short:] = (np.nanmedian(before[:short], axis=-1),
                                                 np.nanmedian(after[K - short:], axis=-1))
    return out_before, out_after


def _departure(x: np.ndarray, level: np.ndarray, lo: int, hi: int, peak: float, f: float, backward: bool
               ) -> int:
    """Where x stands within f of its excursion to `peak` from its local level: with backward, the last
    such index in [lo, hi], else the first. The level is taken next to each index rather than once for
    the whole window, so a shift of seated posture seconds before a transition does not move it."""
    near = x[lo:hi + 1] - level[lo:hi + 1] <= f * (peak - level[lo:hi + 1])
    hit = np.flatnonzero(near)
    if not len(hit):
        return lo if backward else hi
    return lo + int(hit[-1] if backward else hit[0])


def _transitions_from_kinematics(t_s: np.ndarray, skeletons_m: np.ndarray, config: OutputsConfig
                                 ) -> list[list[Transition]]:
    """Stand-ups and sit-downs from pelvis height and trunk lean (module docstring) of each skeleton
    (K, S, 7, 3, no NaN): the smoothed signals of all at once, the transitions of each in turn."""
    size = _samples(t_s, config.smoothing_s)
    height = _smooth(pelvis_m(skeletons_m)[..., 2], size)
    lean = _smooth(trunk_lean_rad(skeletons_m), size)
    lean_before, lean_after = _running_medians(lean, size)
    return [_transitions_of(t_s, height[:, s], lean[:, s], lean_before[:, s], lean_after[:, s], size, config)
            for s in range(skeletons_m.shape[1])]


def _transitions_of(t_s: np.ndarray, height: np.ndarray, lean: np.ndarray, lean_before: np.ndarray,
                    lean_after: np.ndarray, size: int, config: OutputsConfig) -> list[Transition]:
    """One skeleton's transitions from its smoothed pelvis height and trunk lean (K,) and the lean's
    running medians before and after each keyframe over `size` keyframes."""
    low, high = np.percentile(height, [5, 95])
    if high - low < config.min_sit_stand_m:
        return []
    mid, band = 0.5 * (low + high), 0.1 * (high - low)
    # standing, with hysteresis: inside the band the previous state holds (forward fill)
    known = np.where(height > mid + band, 1, np.where(height < mid - band, 0, -1))
    known[0] = known[0] if known[0] >= 0 else int(height[0] > mid)
    last = np.maximum.accumulate(np.where(known >= 0, np.arange(len(known)), 0))
    state = known[last].astype(bool)
    crossings = np.flatnonzero(state[1:] != state[:-1]) + 1
    reach = _samples(t_s, config.max_transition_s)
    f = config.transition_threshold
    out = []
    for i, c in enumerate(crossings):
        rising = bool(state[c])
        lo = (crossings[i - 1] + c) // 2 if i > 0 else max(c - reach, 0)
        hi = (c + crossings[i + 1]) // 2 if i + 1 < len(crossings) else min(c + reach, len(t_s) - 1)
        # the trunk's flexion peak: before the rise of a stand-up, after the fall of a sit-down
        peak = (lo + int(np.argmax(lean[lo:c + 1]))) if rising else (c + int(np.argmax(lean[c:hi + 1])))
        # from the lean's half-way point back to where it leaves the level it holds over the `size` samples
        # before (forward to where it reaches the level it holds over the `size` samples after)
        top = lean[peak]
        before, after = lean_after[lo], lean_before[hi]  # medians of lean[lo:lo + size], lean[hi + 1 - size:hi + 1]
        half_up = _last_within(lean, lo, peak, 0.5 * (before + top), below=True)
        half_down = _first_within(lean, peak, hi, 0.5 * (after + top), below=True)
        lean_start = _departure(lean, lean_before, lo, half_up, top, f, backward=True)
        lean_end = _departure(lean, lean_after, half_down, hi, top, f, backward=False)
        h_lo, h_hi = np.percentile(height[lo:hi + 1], [2, 98])
        h_thr = f * (h_hi - h_lo)
        if rising:
            h_start = _last_within(height, lo, c, h_lo + h_thr, below=True)
            h_end = _first_within(height, c, hi, h_hi - h_thr, below=False)
        else:
            h_start = _last_within(height, lo, c, h_hi - h_thr, below=False)
            h_end = _first_within(height, c, hi, h_lo + h_thr, below=True)
        k0, k1 = int(min(lean_start, h_start)), int(max(lean_end, h_end))
        out.append(Transition("stand_up" if rising else "sit_down", float(t_s[k0]), float(t_s[k1]), k0, k1))
    return out


def sit_stand_transitions(t_s: np.ndarray, joints_m: np.ndarray, activity: np.ndarray | None,
                          config: OutputsConfig = OutputsConfig()) -> tuple[list[Transition], str]:
    """Stand-ups and sit-downs in time order, and their source ('kinematics' or 'activity labels')."""
    return _sit_stand_transitions(t_s, fill_nan(joints_m)[:, None], activity, config)[0]


def _sit_stand_transitions(t_s: np.ndarray, skeletons_m: np.ndarray, activity: np.ndarray | None,
                           config: OutputsConfig) -> list[tuple[list[Transition], str]]:
    """sit_stand_transitions of each skeleton (K, S, 7, 3, no NaN)."""
    if config.sit_stand_source == "activity":
        if activity is not None and np.any(np.isin(activity, (_STANDING_UP, _SITTING_DOWN))):
            labelled = _transitions_from_activity(t_s, np.asarray(activity)), "activity labels"
            return [labelled] * skeletons_m.shape[1]
        log.warning("no standing_up/sitting_down labels; sit-to-stand timing from kinematics")
    return [(found, "kinematics") for found in _transitions_from_kinematics(t_s, skeletons_m, config)]


def five_times_sit_to_stand(t_s: np.ndarray, transitions: list[Transition]) -> dict:
    """Start of the first stand-up to the end of the fifth (s), with every stand-up used."""
    stands = [tr for tr in transitions if tr.kind == "stand_up"]
    if len(stands) < STANDS_5XSTS:
        raise _Absent(f"{len(stands)} stand-ups found; the 5xSTS needs {STANDS_5XSTS}")
    first, fifth = stands[0], stands[STANDS_5XSTS - 1]
    return {"value": round(fifth.t_end_s - first.t_start_s, 4), "unit": "s",
            "t_start_s": round(first.t_start_s, 4), "t_end_s": round(fifth.t_end_s, 4),
            "frames": [first.k_start, fifth.k_end], "stands": [s.as_dict() for s in stands[:STANDS_5XSTS]],
            "convention": "start of the first stand-up to the end of the fifth (standing fully)"}


def travel_heading_rad(t_s: np.ndarray, joints_m: np.ndarray, config: OutputsConfig = OutputsConfig()
                       ) -> tuple[np.ndarray, np.ndarray]:
    """Unwrapped direction of travel of the smoothed pelvis (K, ...), radians, held where it stands, and
    where it walks (K, ...) bool, of joints_m (K, ..., 7, 3) (one skeleton, or several at once). (The hip
    axis is a poor heading seen from the side: it lies along depth.)"""
    walking, velocity = _walking_mask(t_s, joints_m, config)
    velocity = _smooth(velocity, _samples(t_s, 2 * config.smoothing_s))
    heading = np.where(walking, np.arctan2(velocity[..., 1], velocity[..., 0]), np.nan)
    flat_heading, flat_walking = heading.reshape(len(t_s), -1), walking.reshape(len(t_s), -1)
    out = np.zeros(flat_heading.shape)
    for c in np.flatnonzero(flat_walking.any(axis=0)):
        k = np.flatnonzero(flat_walking[:, c])
        out[:, c] = np.interp(np.arange(len(t_s)), k, np.unwrap(flat_heading[k, c]))
    return out.reshape(heading.shape), walking


def _turns(t_s: np.ndarray, travel: tuple[np.ndarray, np.ndarray], lo: int, hi: int, config: OutputsConfig
           ) -> np.ndarray:
    """(T, 2) [start, stop) keyframes in [lo, hi) where the direction of travel (travel_heading_rad's
    heading and walking (K,)) turns faster than turn_rate_deg_s, gaps shorter than 0.5 s closed, turns
    shorter than 0.2 s dropped."""
    heading, walking = travel
    rate = np.gradient(heading, t_s)
    turning = walking & (np.abs(rate) > np.deg2rad(config.turn_rate_deg_s))
    turning[:lo], turning[hi:] = False, False
    gap = _samples(t_s, 0.5)
    runs = true_runs(turning)
    for a, b in zip(runs[:-1], runs[1:]):
        if b[0] - a[1] < gap:
            turning[a[1]:b[0]] = True
    runs = true_runs(turning)
    return runs[(t_s[np.minimum(runs[:, 1], len(t_s) - 1)] - t_s[runs[:, 0]]) >= 0.2] if len(runs) else runs


def timed_up_and_go(t_s: np.ndarray, joints_m: np.ndarray, transitions: list[Transition],
                    config: OutputsConfig = OutputsConfig(), travel: tuple[np.ndarray, np.ndarray] | None = None
                    ) -> dict:
    """TUG time (s) from the first stand-up's start to the last sit-down's end, its five phases and its
    walk (the steps of the cadence). travel: travel_heading_rad of joints_m where computed already."""
    ups = [tr for tr in transitions if tr.kind == "stand_up"]
    downs = [tr for tr in transitions if tr.kind == "sit_down"]
    if not ups or not downs or downs[-1].t_start_s <= ups[0].t_end_s:
        raise _Absent(f"needs a stand-up followed by a sit-down; found {len(ups)} stand-ups and "
                      f"{len(downs)} sit-downs")
    up, down = ups[0], downs[-1]
    out = {"value": round(down.t_end_s - up.t_start_s, 4), "unit": "s", "t_start_s": round(up.t_start_s, 4),
           "t_end_s": round(down.t_end_s, 4), "frames": [up.k_start, down.k_end]}
    pelvis = fill_nan(pelvis_m(joints_m)[:, :2])
    chair = pelvis[up.k_start]
    travel = travel_heading_rad(t_s, fill_nan(joints_m), config) if travel is None else travel
    turns = _turns(t_s, travel, up.k_end, down.k_start, config)
    k_back = down.k_start  # the start of the turn-and-sit: the end of the walk
    if len(turns):
        distance = np.linalg.norm(pelvis - chair, axis=-1)
        far = int(np.argmax([distance[a:b].max() for a, b in turns]))
        turn = turns[far]
        later = turns[far + 1:]
        k_back = int(later[0, 0]) if len(later) else k_back
        bounds = [up.k_start, up.k_end, int(turn[0]), int(min(turn[1], len(t_s) - 1)), k_back, down.k_end]
        names = ("sit_to_stand", "walk_out", "turn", "walk_back", "turn_and_sit")
        out["phases"] = {name: {"value": round(float(t_s[b] - t_s[a]), 4), "unit": "s",
                                "t_start_s": round(float(t_s[a]), 4), "t_end_s": round(float(t_s[b]), 4),
                                "frames": [a, b]}
                         for name, a, b in zip(names, bounds[:-1], bounds[1:])}
    else:
        out["phases_note"] = "no turn found between standing up and sitting down"
    out["walk"] = {"t_start_s": round(up.t_end_s, 4), "t_end_s": round(float(t_s[k_back]), 4),
                   "frames": [up.k_end, k_back],
                   "definition": "walk out, turn and walk back: from the end of standing up to the start of the "
                                 "turn-and-sit (of sitting down without a turn)"}
    return out


# ----------------------------------------------------------------------------------------------------
# Definitions (written beside the values in outcomes.json and report.html)

_STEADY = ("over the steady steps: those that start and end inside the gait speed's timed zone (10MWT, 4MGS), "
           "else every walking bout (a run of steps) without its first and last {bout_trim_steps} heel "
           "strikes and without steps whose stride turns more than {max_turn_deg:g} deg from the previous "
           "stride. A step runs from a heel strike to the next one, of the other foot, at most "
           "{max_step_time_s:g} s later. sd and n beside the mean; right and left: the steps ending on that foot")
_STEP_SOURCE = ("heel strikes and toe-offs (events.csv) and the ankles (joints.csv); t_start_s-t_end_s: the "
                "first step's start to the last heel strike used, frames: their keyframes")
_TRANSITIONS = {
    "kinematics": ("Stand-ups and sit-downs from kinematics: each rise (fall) of the pelvis height (midpoint of "
                   "the hips, moving-averaged over {smoothing_s:g} s) through the middle of its 5th-95th "
                   "percentile range, with a band of 10% of that range, is one stand-up (sit-down), if the "
                   "range is at least {min_sit_stand_m:g} m; it starts where the first of trunk lean (pelvis "
                   "-> sternum from the vertical) and pelvis height leaves its level before by "
                   "{transition_threshold:g} of its excursion, and ends where the last reaches its level after "
                   "likewise."),
    "activity": ("Stand-ups and sit-downs: the runs of the activity labels standing_up and sitting_down (from "
                 "kinematics where there are none)."),
}
_TRANSITION_SOURCE = "; source: kinematics or activity labels"
_TURN = ("A turn: while walking, the direction of travel of the pelvis (smoothed) changes faster than "
         "{turn_rate_deg_s:g} deg/s (gaps under 0.5 s closed, turns under 0.2 s dropped).")
_PHASE_SOURCE = "t_start_s-t_end_s of the phase, frames: their keyframes"

OUTCOME_DEFINITIONS: dict[str, dict[str, str]] = {
    "gait_speed": {
        "interval": SAMPLED_METHOD,
        "unit": "m/s",
        "definition": "Length of the timed zone / the time between the pelvis' first crossings of its two "
                      "lines. The pelvis (midpoint of the hips) is followed along the course, its progress "
                      "moving-averaged over {crossing_window_s:g} s; each crossing is interpolated between "
                      "keyframes. Timed zone: recording.yaml's course (timed_from_m-timed_to_m from start_xy_m "
                      "along direction_deg), else {zone_from_m:g}-{zone_to_m:g} m from the start of the longest "
                      "walking bout (the smoothed pelvis faster than {walk_speed_min_m_s:g} m/s), towards its end.",
        "source": "the pelvis (joints.csv); t_start_s-t_end_s: the two crossings, frames: their keyframes, "
                  "time_s: the time, zone_m: the zone, course: where the zone came from"},
    "tug_time": {
        "interval": SAMPLED_METHOD + _QUANTISED,
        "unit": "s",
        "definition": "From the start of the first stand-up to the end of the last sit-down (seated again). "
                      "{transitions}",
        "source": "t_start_s-t_end_s: the first stand-up's start and the last sit-down's end, frames: their "
                  "keyframes; walk: the steps of the cadence" + _TRANSITION_SOURCE},
    "tug_time.phases.sit_to_stand": {
        "interval": SAMPLED_METHOD + _QUANTISED,
        "unit": "s", "definition": "The first stand-up, from its start to its end.", "source": _PHASE_SOURCE},
    "tug_time.phases.walk_out": {
        "interval": SAMPLED_METHOD + _QUANTISED,
        "unit": "s",
        "definition": "From the end of standing up to the start of the turn farthest from the chair (the "
                      "pelvis where standing up starts). " + _TURN,
        "source": _PHASE_SOURCE},
    "tug_time.phases.turn": {
        "interval": SAMPLED_METHOD + _QUANTISED,
        "unit": "s", "definition": "That turn, from its start to its end.", "source": _PHASE_SOURCE},
    "tug_time.phases.walk_back": {
        "interval": SAMPLED_METHOD + _QUANTISED,
        "unit": "s",
        "definition": "From the end of that turn to the start of the next turn, else to the start of the last "
                      "sit-down.",
        "source": _PHASE_SOURCE},
    "tug_time.phases.turn_and_sit": {
        "interval": SAMPLED_METHOD + _QUANTISED,
        "unit": "s", "definition": "From the end of the walk back to the end of the last sit-down (seated).",
        "source": _PHASE_SOURCE},
    "five_times_sit_to_stand_time": {
        "interval": SAMPLED_METHOD + _QUANTISED,
        "unit": "s",
        "definition": "From the start of the first stand-up to the end of the fifth (standing fully for the "
                      "fifth time). {transitions}",
        "source": "t_start_s-t_end_s: the first stand-up's start and the fifth's end, frames: their keyframes; "
                  "stands: the five stand-ups" + _TRANSITION_SOURCE},
    "cadence": {
        "interval": BOOTSTRAP_METHOD,
        "unit": "steps/min",
        "definition": "60 / the mean step time of the steps counted, turns included: the steps that start and "
                      "end inside the gait speed's timed zone (10MWT, 4MGS); in a TUG the steps of its walk "
                      "(from the end of standing up to the start of the turn-and-sit, or of sitting down "
                      "without a turn); else every walking bout without its first and last {bout_trim_steps} "
                      "heel strikes. A step runs from a heel strike to the next one, of the other foot, at "
                      "most {max_step_time_s:g} s later. n: the steps counted.",
        "source": _STEP_SOURCE},
    "step_time": {
        "interval": BOOTSTRAP_METHOD,
        "unit": "s",
        "definition": "Mean time from the other foot's previous heel strike to a heel strike, " + _STEADY + ".",
        "source": _STEP_SOURCE},
    "step_length": {
        "interval": BOOTSTRAP_METHOD,
        "unit": "m",
        "definition": "Mean distance from the other foot's previous footprint to this foot's footprint, along "
                      "this foot's stride (its previous footprint to this one), " + _STEADY + ". A footprint "
                      "is the ankle's median horizontal position over the first half of its stance (heel "
                      "strike to toe-off).",
        "source": _STEP_SOURCE},
    "stride_time": {
        "interval": BOOTSTRAP_METHOD,
        "unit": "s",
        "definition": "Mean time between two heel strikes of the same foot (two consecutive steps), "
                      + _STEADY + ".",
        "source": _STEP_SOURCE},
    "stride_length": {
        "interval": BOOTSTRAP_METHOD,
        "unit": "m",
        "definition": "Mean horizontal distance between two consecutive footprints of the same foot (the "
                      "ankle's median position over the first half of each stance), " + _STEADY + ".",
        "source": _STEP_SOURCE},
    "step_width": {
        "interval": BOOTSTRAP_METHOD,
        "unit": "m",
        "definition": "Mean distance of the other foot's previous footprint from the line of this foot's "
                      "stride, " + _STEADY + ".",
        "source": _STEP_SOURCE},
    "events": {
        "unit": "count",
        "definition": "Heel strikes and toe-offs in events.csv. With contacts (the IMU contact classifier): a "
                      "heel strike where a foot's contact probability rises through {contact_threshold:g}, a "
                      "toe-off where it falls through it, interpolated between keyframes, phases under "
                      "{min_phase_s:g} s merged. Without, and for a foot in an IMU gap, from foot kinematics "
                      "(Zeni et al. 2008): heel strike at the ankle's forward-most, toe-off at its rear-most "
                      "excursion about the pelvis along the direction of travel, while walking (peaks of at "
                      "least {event_prominence_m:g} m).",
        "source": "source: contacts, kinematics, or contacts with kinematics in IMU gaps"},
}
"""Every outcome outcomes.json can hold (dotted: nested inside another) -> its unit, what the code computes
(a template of OutputsConfig's fields), where its times and frames come from, and how its 95% interval
(ci95) is had: outcome_definitions."""


def outcome_entry(outcomes: dict | None, name: str):
    """The entry of a dotted outcome name ('tug_time.phases.turn') in outcomes, None where absent."""
    entry = outcomes
    for part in name.split("."):
        entry = entry.get(part) if isinstance(entry, dict) else None
    return entry


def outcome_entries(outcomes: dict) -> dict:
    """Every outcome entry of OUTCOME_DEFINITIONS with a value, by dotted name (phases included)."""
    found = {name: outcome_entry(outcomes, name) for name in OUTCOME_DEFINITIONS}
    return {name: e for name, e in found.items() if isinstance(e, dict) and "value" in e}


def outcome_names(test: str) -> tuple[str, ...]:
    """The outcomes (OUTCOME_DEFINITIONS keys) that clinical_outcomes computes for `test`, where measurable."""
    names = ("gait_speed",) if test in TIMED_ZONES_M else ()
    names += {"tug": ("tug_time", *(k for k in OUTCOME_DEFINITIONS if k.startswith("tug_time.phases."))),
              "5xsts": ("five_times_sit_to_stand_time",)}.get(test, ())
    if test in GAIT_TESTS:
        names += ("cadence", "step_time", "step_length", "stride_time", "stride_length", "step_width", "events")
    return names


def outcome_definitions(test: str, config: OutputsConfig = OutputsConfig()) -> dict[str, dict[str, str]]:
    """OUTCOME_DEFINITIONS of the outcomes of `test`, their texts filled in with `config`'s values."""
    zone = TIMED_ZONES_M.get(test, (float("nan"), float("nan")))
    values = {**dataclasses.asdict(config), "zone_from_m": zone[0], "zone_to_m": zone[1]}
    values["transitions"] = _TRANSITIONS[config.sit_stand_source].format(**values)
    return {name: {key: text.format(**values) for key, text in OUTCOME_DEFINITIONS[name].items()}
            for name in outcome_names(test)}


# ----------------------------------------------------------------------------------------------------
# All outcomes


def clinical_outcomes(t_s: np.ndarray, joints_m: np.ndarray, activity: np.ndarray | None, test: str,
                      course: dict | None = None, contact: np.ndarray | Contacts | None = None,
                      config: OutputsConfig = OutputsConfig(), joint_sigma_m: np.ndarray | None = None,
                      joint_cov_m2: np.ndarray | None = None) -> dict:
    """The clinical outcomes of one recording of `test` (DESIGN.md), as a JSON-ready dict.

    t_s (K,), joints_m (K, 7, 3) world frame z up, activity (K,) codes into ACTIVITIES (-1 unknown) or
    None, course: recording.yaml's course (may be empty), contact: (K, 2) P(contact) / flags on t_s or a
    Contacts record, None to use foot kinematics. Keys present only where the outcome applies to the test:
    gait_speed (10mwt, gait4m), tug_time (tug), five_times_sit_to_stand_time (5xsts), and the gait
    parameters cadence, step_time, step_length, stride_time, stride_length, step_width (walking tests);
    each a dict with "value", "unit" and the times ("t_start_s", "t_end_s") and keyframes ("frames") it
    used, and its 95% interval "ci95" [lo, hi] with "ci95_method" (null with "ci95_note" where there is
    none): the step-based ones by a bootstrap over the steps (bootstrap_interval), the event-timed ones
    from skeletons sampled from joint_sigma_m (K, 7, 3), or the joints' covariances joint_cov_m2 (K, 21, 21)
    where given (event_intervals; none without either).
    Also: "test", "events" (source and counts) and "notes" (why an applicable outcome is absent).
    """
    t_s = np.asarray(t_s, dtype=float)
    joints_m = np.asarray(joints_m, dtype=float)
    if joints_m.shape != (len(t_s), 7, 3) or len(t_s) < 2:
        raise ValueError(f"joints_m {joints_m.shape} with {len(t_s)} times; expected (K, 7, 3), K >= 2")
    activity = np.full(len(t_s), -1) if activity is None else np.asarray(activity)
    course = course or {}
    notes: list[str] = []
    out: dict = {"test": test}
    window = None
    if test in TIMED_ZONES_M:
        try:
            out["gait_speed"] = timed_walk(t_s, joints_m, activity, test, course, config, notes)
            window = (out["gait_speed"]["t_start_s"], out["gait_speed"]["t_end_s"])
        except _Absent as exc:
            notes.append(f"gait_speed: {exc}")
    if test in ("tug", "5xsts"):
        transitions, source = sit_stand_transitions(t_s, joints_m, activity, config)
        try:
            if test == "tug":
                out["tug_time"] = timed_up_and_go(t_s, joints_m, transitions, config)
                out["tug_time"]["source"] = source
            else:
                out["five_times_sit_to_stand_time"] = five_times_sit_to_stand(t_s, transitions)
                out["five_times_sit_to_stand_time"]["source"] = source
        except _Absent as exc:
            notes.append(f"{'tug_time' if test == 'tug' else 'five_times_sit_to_stand_time'}: {exc}")
    if test in GAIT_TESTS:
        events, source = gait_events(t_s, joints_m, contact, config)
        if contact is not None:
            notes += [f"gait events: no IMU contact probability for the {'right' if foot == 'r' else 'left'} foot "
                      f"over {t0:.2f}-{t1:.2f} s (an IMU gap); its events there come from foot kinematics"
                      for foot, t0, t1 in contact_gaps(t_s, contacts_at(t_s, contact))]
        steps = steps_from_events(t_s, joints_m, events, config.max_step_time_s)
        walk = out.get("tug_time", {}).get("walk")
        walk_s = None if walk is None else (walk["t_start_s"], walk["t_end_s"])
        params = gait_parameters(t_s, steps, window, config, walk_s)
        if not params:
            notes.append("gait parameters: fewer than 2 steady steps")
        out.update(params)
        out["events"] = {"source": source, "heel_strikes": int(np.sum(events.kind == "heel_strike")),
                         "toe_offs": int(np.sum(events.kind == "toe_off"))}
    event_intervals(out, t_s, joints_m, joint_sigma_m, activity, test, course, config, joint_cov_m2)
    out["notes"] = notes
    for note in notes:
        log.warning("%s: %s", test, note)
    return out


def truth_outcomes(recording, config: OutputsConfig = OutputsConfig()) -> dict | None:
    """clinical_outcomes of a recording's truth (joints, activity and contacts); None without truth."""
    if recording.truth is None:
        return None
    return outcomes_of_truth(recording.truth, recording.meta.test, recording.meta.course, config)


def outcomes_of_truth(truth, test: str, course, config: OutputsConfig = OutputsConfig()) -> dict:
    """clinical_outcomes of a recording's truth (records.Truth: joints, activity and contacts)."""
    j = truth.joints
    return clinical_outcomes(j.t_s, j.joints_world_m, j.activity, test, course, truth.contacts, config)
