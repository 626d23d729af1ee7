"""The perception stage: keypoints tracked and repaired, joint depth from the Open3D stages, IMUs cleaned
and put on camera time. One function from a recording to a frozen record, and its artifact arrays.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from perception.depth import DepthHelpers, JointDepth, check_depth_scale, estimate_joint_depth
from perception.imu import ImuClean, ImuGap, clean_imu
from perception.keypoints import KeypointTrack, track_keypoints, track_single
from perception.noise import DepthNoiseModel, load_noise_model
from pipeline.core.config import PerceptionConfig
from pipeline.core.errors import InputError
from pipeline.core.records import JointTrack, Recording

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Perception:
    """Everything perception hands to fusion, per camera frame (F) and per IMU sample (N)."""

    keypoints: KeypointTrack
    depth: JointDepth
    imu: ImuClean | None
    """None for a recording without IMUs."""
    vision_world_m: np.ndarray
    """(F, 7, 3) keypoints back-projected with their joint depth, world frame; NaN where either is missing."""
    notes: tuple[str, ...] = ()
    """Warnings about the recording itself (perception.depth.check_depth_scale), for outcomes.json."""


def back_project(recording: Recording, uv_px: np.ndarray, depth_m: np.ndarray) -> np.ndarray:
    """World points (F, 7, 3) from pixels (F, 7, 2) and depths along the optical axis (F, 7)."""
    camera = recording.meta.depth_intrinsics.back_project(uv_px, depth_m)
    return recording.meta.camera_pose.to_world(camera)


def vision_sigma_m(track: KeypointTrack, depth: JointDepth, fx_px: float) -> np.ndarray:
    """(F, 7) position sigma of the back-projected joints, per axis (the RMS of the two sideways axes,
    pixel sigma x depth / fx, and depth's own); NaN where either is missing."""
    sideways = track.sigma_px * depth.depth_m / fx_px
    return np.where(depth.valid, np.sqrt((2.0 * sideways**2 + depth.sigma_m**2) / 3.0), np.nan)


def perceive(recording: Recording, config: PerceptionConfig, noise: DepthNoiseModel | None = None,
             progress: bool = False, processes: int = 1, helpers: DepthHelpers | None = None) -> Perception:
    """Run the perception stage on a loaded recording (its depth frames on `processes` processes, or
    on this one and `helpers`, started earlier: perception.depth.start_helpers)."""
    if recording.keypoints is None:
        from pipeline.core.errors import RecordingError

        raise RecordingError(recording.path, "no keypoints (keypoints/ or keypoints.csv); run a 2-D detector "
                                             "such as OpenPose on the recording first")
    if recording.keypoint_people is not None:
        track = track_keypoints(recording.depth_t_s, recording.keypoint_people, config.keypoints)
    else:
        track = track_single(recording.keypoints, config.keypoints)
    noise = noise or load_noise_model(config.depth.noise_model or None)
    depth = estimate_joint_depth(recording, config.depth, track.to_keypoints2d(), noise, progress, processes,
                                 helpers)
    vision = back_project(recording, track.uv_px, np.where(depth.valid, depth.depth_m, np.nan))
    notes = check_depth_scale(recording, depth.floor_plane, vision, config.depth.depth_scale_refuse)
    imu = None
    if recording.imu:
        vision_track = JointTrack(recording.depth_t_s, vision, np.full(len(vision), -1, np.int8))
        try:
            imu = clean_imu(recording.imu, config.imu, vision_track, recording.meta.imus,
                            recording.meta.imu_clock_offset_s,
                            vision_sigma_m(track, depth, recording.meta.depth_intrinsics.fx_px))
        except InputError as exc:
            if exc.path is not None:
                raise
            from pipeline.core.recording import IMU_FILE

            source = recording.path / IMU_FILE  # or the camera file's IMU topics
            raise type(exc)(source if source.is_file() else recording.path, exc.problem) from None
        log.info("camera-IMU clock offset %.1f ms (%s, quality %.2f)", 1e3 * imu.clock_offset_s,
                 "estimated" if imu.offset_estimated else "prior kept", imu.offset_quality)
    return Perception(track, depth, imu, vision, notes)


def perception_arrays(p: Perception) -> tuple[dict[str, np.ndarray], dict]:
    """The artifact arrays and header fields of a perception result (see pipeline.core.stages)."""
    k, d = p.keypoints, p.depth
    arrays = {
        "t_s": k.t_s, "uv_px": k.uv_px, "confidence": k.confidence, "sigma_px": k.sigma_px,
        "repaired": k.repaired, "person": k.person, "keypoint_gaps": k.gaps,
        "depth_m": d.depth_m, "surface_depth_m": d.surface_depth_m, "depth_sigma_m": d.sigma_m,
        "n_points": d.n_points, "depth_valid": d.valid, "floor_plane": d.floor_plane,
        "depth_pair_mixed": np.zeros((len(d.t_s), 3), bool) if d.pair_mixed is None else d.pair_mixed,
        "vision_world_m": p.vision_world_m,
    }
    header = {"noise_model": {"a_m": d.noise.a_m, "b": d.noise.b, "c_per_m": d.noise.c_per_m,
                              "range_m": d.noise.range_m, "source": d.noise.source},
              "notes": list(p.notes)}
    if p.imu is not None:
        i = p.imu
        arrays.update({
            "imu_t_s": i.t_s, "imu_gyro_rad_s": i.gyro_rad_s, "imu_acc_m_s2": i.acc_m_s2,
            "imu_gyro_bias_rad_s": i.gyro_bias_rad_s, "imu_bias_from_still": i.bias_from_still,
            "imu_gap_sensor": np.array([g.sensor for g in i.gaps], dtype="<U8"),
            "imu_gap_s": np.array([[g.t_start_s, g.t_stop_s] for g in i.gaps]).reshape(-1, 2),
        })
        header["imu"] = {"sensors": list(i.sensors), "clock_offset_s": i.clock_offset_s,
                         "offset_quality": i.offset_quality, "offset_estimated": i.offset_estimated,
                         "mapping": [list(p) for p in i.mapping], "time_factor": i.time_factor}
    return arrays, header


def perception_from_arrays(arrays: dict[str, np.ndarray], header: dict) -> Perception:
    """Inverse of `perception_arrays`."""
    a = arrays
    track = KeypointTrack(a["t_s"], a["uv_px"], a["confidence"], a["sigma_px"], a["repaired"], a["person"],
                          a["keypoint_gaps"])
    n = header["noise_model"]
    depth = JointDepth(a["t_s"], a["depth_m"], a["surface_depth_m"], a["depth_sigma_m"], a["n_points"],
                       a["depth_valid"], a["floor_plane"], DepthNoiseModel(
                           n["a_m"], n["b"], n["c_per_m"], tuple(n["range_m"]) if n["range_m"] else None, n["source"]),
                       a.get("depth_pair_mixed"))  # artifacts before it have none
    imu = None
    if "imu" in header:
        h = header["imu"]
        gaps = tuple(ImuGap(str(s), float(t0), float(t1)) for s, (t0, t1) in zip(a["imu_gap_sensor"], a["imu_gap_s"]))
        imu = ImuClean(tuple(h["sensors"]), a["imu_t_s"], a["imu_gyro_rad_s"], a["imu_acc_m_s2"],
                       a["imu_gyro_bias_rad_s"], a["imu_bias_from_still"], float(h["clock_offset_s"]),
                       float(h["offset_quality"]), bool(h["offset_estimated"]), gaps,
                       tuple(tuple(p) for p in h.get("mapping", ())), float(h.get("time_factor", 1.0)))
    return Perception(track, depth, imu, a["vision_world_m"], tuple(header.get("notes", ())))
