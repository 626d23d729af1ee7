"""Drive the simulated sensors from any motion CSV (a user's mocap, or a previous simulation's truth).

The joints are resampled to the dense clock with cubic splines, low-pass filtered (zero-phase
Butterworth, so mocap or markerless noise is not differentiated into the IMUs), the link frames recovered by the
skeleton's inverse kinematics (twist from the pelvis' lateral axis), contacts inferred from the feet,
and the camera placed behind the start looking along the walking direction, or 3 m in front of the
person when the motion hardly travels, unless a rig says otherwise.
"""

from __future__ import annotations

import logging

import numpy as np
from scipy.interpolate import CubicSpline

from pipeline.core import skeleton
from pipeline.core.config import DepthCameraConfig, ReplayConfig
from pipeline.core.errors import InputError
from pipeline.core.records import CameraPose, GaitEvents, JointTrack
from pipeline.core.signal import lowpass
from pipeline.simulator import DENSE_RATE_HZ
from pipeline.simulator.body import BodyMotion, BodyShape, Scene, look_at_pose
from pipeline.simulator.motion import body_shape_for
from pipeline.simulator.clinical import ClinicalMotion

log = logging.getLogger(__name__)

TRAVEL_M = 1.0
"""Below this pelvis travel from the start the motion counts as stationary (camera in front, not behind)."""
WALKWAY_CLEARANCE_M = 1.0
"""The default camera stands at least this far (horizontally) from every pelvis position."""
PATH_MARGIN = 0.04
"""Joints stay this fraction of the image size inside its border (the body's surface reaches beyond them)."""
NEAREST_DEPTH_M = 0.5
"""The D435 measures no depth nearer than about this."""
VIEW_CHECK_RATE_HZ = 30.0
"""The view of a placement is checked on the joints at this rate."""
DISTANCE_STEP_M = 0.25
"""Each placement is tried at distances this far apart, nearest first."""
ANKLE_HEIGHT_M = 0.07
"""The ankle joint's height above the floor when the foot is flat."""


def _fill_gaps(source, t: np.ndarray, joints: np.ndarray) -> np.ndarray:
    """Linear interpolation over missing samples; a joint missing everywhere is an error."""
    out = joints.copy()
    for j in range(skeleton.N_JOINTS):
        ok = np.all(np.isfinite(joints[:, j]), axis=-1)
        if ok.sum() < 2:
            raise InputError(source, f"joint {skeleton.JOINTS[j]} has fewer than 2 valid samples")
        for k in range(3):
            out[~ok, j, k] = np.interp(t[~ok], t[ok], joints[ok, j, k])
    return out


def replay_motion(track: JointTrack, camera: DepthCameraConfig, source="motion CSV",
                  camera_pose: CameraPose | None = None,
                  replay: ReplayConfig = ReplayConfig()) -> tuple[ClinicalMotion, BodyShape]:
    """The dense body motion for a joint track, with a camera placement and an empty room."""
    t_in = track.t_s - track.t_s[0]
    if t_in[-1] < 0.5:
        raise InputError(source, f"the motion lasts {t_in[-1]:.2f} s; at least 0.5 s is needed")
    joints_in = _fill_gaps(source, t_in, track.joints_world_m)
    t = np.arange(0.0, t_in[-1] + 1e-9, 1.0 / DENSE_RATE_HZ)
    joints = lowpass(CubicSpline(t_in, joints_in, axis=0)(t), DENSE_RATE_HZ, replay.lowpass_hz)
    _, R, lengths = skeleton.inverse_kinematics(joints)
    joints = skeleton.forward_kinematics(joints[:, 0], R, lengths)  # rigid links, as a skeleton must be
    lateral = joints[:, 4] - joints[:, 1]
    heading = np.arctan2(-lateral[:, 0], lateral[:, 1])
    forward = np.stack([np.cos(heading), np.sin(heading), np.zeros_like(heading)], -1)
    stature = float(lengths[1] + lengths[2]) / 0.491  # thigh + shank over stature (DESIGN.md)
    ankle_floor = float(np.min(joints[:, [3, 6], 2]))
    toes = joints[:, [3, 6]] + 0.11 * stature * forward[:, None, :]
    toes[..., 2] = np.maximum(joints[:, [3, 6], 2] - ankle_floor, 0.0) + 0.035
    speed = np.linalg.norm(np.gradient(joints[:, [3, 6]], t, axis=0), axis=-1)
    contact = (speed < 0.25) & (joints[:, [3, 6], 2] < ankle_floor + 0.05)
    activity = np.interp(t, t_in, np.arange(len(t_in))).round().astype(int)
    activity = track.activity[activity].astype(np.int8)
    body = BodyMotion(t + track.t_s[0], joints, R, toes, activity, contact, lengths)
    if camera_pose is None:
        camera_pose = default_camera_pose(joints, heading, camera)
    events = GaitEvents(np.zeros(0), np.zeros(0, "<U1"), np.zeros(0, "<U11"))
    return ClinicalMotion(body, events, Scene(()), camera_pose, {}), body_shape_for(stature)


def default_camera_pose(joints: np.ndarray, heading: np.ndarray, camera: DepthCameraConfig) -> CameraPose:
    """A camera that sees every joint of the whole motion, standing outside the walkway.

    Tried in this order, each at the nearest distance that keeps all joints inside the depth image
    (PATH_MARGIN of the image as margin) and no farther than the full-fill depth
    (`camera.fill_falloff_start_m`): behind the start looking along the walk (the clinical set-up), in
    front of its far end looking back, beside the middle of the path looking across it; for motion that
    hardly travels, in front of the person (3 m preferred). When none works, one warning gives the reason
    and the placement that sees most of the joints is used.
    """
    from pipeline.simulator.depth_camera import depth_intrinsics

    intrinsics = depth_intrinsics(camera)
    points = joints[::max(1, int(DENSE_RATE_HZ // VIEW_CHECK_RATE_HZ))].reshape(-1, 3)
    pelvis = 0.5 * (joints[:, 1, :2] + joints[:, 4, :2])
    height = float(np.min(joints[:, [3, 6], 2])) - ANKLE_HEIGHT_M + camera.height_m
    far = int(np.argmax(np.linalg.norm(pelvis - pelvis[0], axis=-1)))
    span = float(np.linalg.norm(pelvis[far] - pelvis[0]))
    centre = 0.5 * (pelvis.min(axis=0) + pelvis.max(axis=0))
    if span < TRAVEL_M:
        facing = np.array([np.cos(heading[0]), np.sin(heading[0])])
        candidates = [("in front of the person", pelvis[0], facing, 3.0)]
    else:
        along = (pelvis[far] - pelvis[0]) / span
        across = np.array([-along[1], along[0]])
        candidates = [("behind the start", pelvis[0], -along, 1.2), ("beyond the far end", pelvis[far], along, 1.2),
                      ("beside the path", centre, across, 2.0), ("beside the path", centre, -across, 2.0)]
    best = None
    for name, anchor, out, nearest in candidates:
        for distance in np.arange(nearest, camera.fill_falloff_start_m + 1e-9, DISTANCE_STEP_M):
            position = anchor + distance * out
            look = centre - position if span >= TRAVEL_M else -out
            yaw = float(np.arctan2(look[1], look[0]))
            pose = look_at_pose(np.array([position[0], position[1], height]), yaw, camera.pitch_deg)
            seen = _in_view(pose, intrinsics, camera, points)
            clear = float(np.min(np.linalg.norm(pelvis - position, axis=-1))) >= WALKWAY_CLEARANCE_M
            if seen.all() and clear:
                log.info("replay: camera %.2f m %s, whole path in view", distance, name)
                return pose
            score = (clear, float(seen.mean()))
            if best is None or score > best[0]:
                best = (score, name, pose)
    (clear, share), name, pose = best
    extent = np.ptp(pelvis, axis=0)
    fov_deg = float(np.rad2deg(2 * np.arctan(0.5 * camera.width_px / camera.fx_px)))
    log.warning("replay: no camera placement keeps the whole path (%.1f x %.1f m) in view: the %.0f deg field of "
                "view does not cover it within %.1f m of depth%s; the camera %s sees %.0f%% of the joints",
                extent[0], extent[1], fov_deg, camera.fill_falloff_start_m,
                "" if clear else f" from outside the walkway (>= {WALKWAY_CLEARANCE_M} m from the path)",
                name, 100 * share)
    return pose


def _in_view(pose: CameraPose, intrinsics, camera: DepthCameraConfig, points: np.ndarray) -> np.ndarray:
    """Which world points (N, 3) fall inside the depth image (with margin) within the full-fill depth."""
    p = pose.to_camera(points)
    z = p[:, 2]
    ahead = z > NEAREST_DEPTH_M
    uv = intrinsics.project(np.where(ahead[:, None], p, 1.0))
    margin_u, margin_v = PATH_MARGIN * intrinsics.width_px, PATH_MARGIN * intrinsics.height_px
    return (ahead & (z <= camera.fill_falloff_start_m)
            & (uv[:, 0] >= margin_u) & (uv[:, 0] <= intrinsics.width_px - margin_u)
            & (uv[:, 1] >= margin_v) & (uv[:, 1] <= intrinsics.height_px - margin_v))
