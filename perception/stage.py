"""The perception stage: keypoints tracked and repaired, joint depth from the Open3D stages, IMUs cleaned
and put on camera time. One function from a recording to a frozen record, and its artifact arrays.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from perception.camera_pose import floor_disagreement, measure_camera_pose, pose_angles
from perception.depth import (
    FLOOR_POSE_HEIGHT_M,
    FLOOR_POSE_TILT_DEG,
    DepthHelpers,
    JointDepth,
    check_depth_scale,
    check_depth_units,
    estimate_joint_depth,
    fit_floor,
)
from perception.imu import ImuClean, ImuGap, clean_imu
from perception.keypoints import KeypointTrack, track_keypoints, track_single
from perception.noise import DepthNoiseModel, load_noise_model
from pipeline.core.config import DetectorConfig, PerceptionConfig
from pipeline.core.errors import InputError
from pipeline.core.recording import with_camera_pose
from pipeline.core.records import CameraPose, JointTrack, Recording
from pipeline.core.skeleton import N_JOINTS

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
    """Warnings about the recording itself (perception.depth.check_depth_scale, the floor against a given
    camera_to_world), for outcomes.json."""
    camera_pose: CameraPose | None = None
    """The camera_to_world the world frame follows (given in recording.yaml or measured); None: the
    recording's own (artifacts written before it was stored)."""
    camera_pose_info: dict | None = None
    """What outcomes.json reports of it: source (given | measured), height_m, pitch_deg, roll_deg, yaw_deg,
    and how it was measured or how far the floor is from it."""


def back_project(recording: Recording, uv_px: np.ndarray, depth_m: np.ndarray) -> np.ndarray:
    """World points (F, 7, 3) from pixels (F, 7, 2) and depths along the optical axis (F, 7)."""
    camera = recording.meta.depth_intrinsics.back_project(uv_px, depth_m)
    return recording.meta.camera_pose.to_world(camera)


def resolve_camera_pose(recording: Recording, mode: str, floor_plane: np.ndarray, joints_camera_m: np.ndarray
                        ) -> tuple[CameraPose, dict, tuple[str, ...]]:
    """The camera pose to use, what outcomes.json says of it, and a note where a given pose disagrees with
    the floor (4,) by more than FLOOR_POSE_TILT_DEG or FLOOR_POSE_HEIGHT_M. `mode` 'given' takes
    recording.yaml's camera_to_world where there is one; 'measured' (or no camera_to_world) measures it
    (perception.camera_pose) from the floor and the joints (F, 7, 3, camera frame)."""
    from pipeline.core.recording import META_FILE

    given, floor_ok = recording.meta.camera_pose, bool(np.all(np.isfinite(floor_plane)))
    notes: list[str] = []
    info: dict = {}
    if given is not None and floor_ok:
        tilt_deg, off_m = floor_disagreement(floor_plane, given)
        info["floor_vs_given"] = {"tilt_deg": round(tilt_deg, 3), "height_off_m": round(off_m, 4)}
        if tilt_deg > FLOOR_POSE_TILT_DEG or abs(off_m) > FLOOR_POSE_HEIGHT_M:
            note = (f"the floor disagrees with camera_to_world by {tilt_deg:.1f} deg and {100 * off_m:+.1f} cm of "
                    f"camera height (more than {FLOOR_POSE_TILT_DEG:g} deg or {100 * FLOOR_POSE_HEIGHT_M:g} cm): "
                    + ("check camera_to_world, or run with --camera-pose measured" if mode == "given"
                       else "the measured pose is used"))
            log.warning("%s: %s", recording.path / META_FILE, note)
            notes.append(note)
    if given is not None and mode == "given":
        return given, {"source": "given", **_rounded(pose_angles(given)), **info}, tuple(notes)
    require_floor(recording, mode, floor_plane)
    measured = measure_camera_pose(floor_plane, recording.depth_t_s, joints_camera_m)
    info = {"source": "measured", **_rounded(pose_angles(measured.pose)), "yaw_from": measured.yaw_from,
            "travel_m": round(measured.travel_m, 3), "origin": "floor below the camera", **info}
    return measured.pose, info, tuple(notes)


def measures_pose(recording: Recording, mode: str) -> bool:
    """Whether resolve_camera_pose measures the pose (no camera_to_world, or `mode` 'measured')."""
    return recording.meta.camera_pose is None or mode == "measured"


def require_floor(recording: Recording, mode: str, floor_plane: np.ndarray) -> None:
    """InputError naming recording.yaml where the pose is to be measured and the floor (4,) was not found."""
    from pipeline.core.recording import META_FILE

    if measures_pose(recording, mode) and not np.all(np.isfinite(floor_plane)):
        why = "has no camera_to_world" if recording.meta.camera_pose is None else "camera_to_world is to be measured"
        raise InputError(recording.path / META_FILE, f"{why}, and no floor plane was found in the first frames "
                                                     "of the depth images to measure it from; add camera_to_world")


def _rounded(values: dict) -> dict:
    return {k: round(v, 4) for k, v in values.items()}


def vision_sigma_m(track: KeypointTrack, depth: JointDepth, fx_px: float) -> np.ndarray:
    """(F, 7) position sigma of the back-projected joints, per axis (the RMS of the two sideways axes,
    pixel sigma x depth / fx, and depth's own); NaN where either is missing."""
    sideways = track.sigma_px * depth.depth_m / fx_px
    return np.where(depth.valid, np.sqrt((2.0 * sideways**2 + depth.sigma_m**2) / 3.0), np.nan)


NO_KEYPOINTS = ("no keypoints (keypoints/ or keypoints.csv) and no images to detect them on (color/NNNNNN.png, a "
                "colour or left infrared stream in the camera file, or a ROS bag's perception.ros.image topic): "
                "record colour or IR, or supply keypoints")


def colour_frames(recording: Recording) -> tuple[object, np.ndarray, tuple] | None:
    """Where the keypoint stage finds a recording's colour frames: (source path, frame numbers (F,), the
    colour PNGs or () for the camera file's stream); None where it has none. RecordingError where color/
    does not hold one image per depth frame."""
    from perception.detector import COLOR_DIR, color_frames
    from pipeline.core.errors import RecordingError

    if recording.camera is not None:
        if not getattr(recording.camera, "has_color", False):
            return None
        return recording.camera.source, np.arange(recording.n_frames), ()
    indices, files = color_frames(recording.path)
    if not files:
        return None
    depth = np.array([int(p.stem) for p in recording.depth_files], dtype=int)
    if not np.array_equal(indices, depth):
        lacking, extra = np.setdiff1d(depth, indices), np.setdiff1d(indices, depth)
        found = (f"no image for depth frame {lacking[0]}" if len(lacking) else
                 f"image {extra[0]:06d}.png has no depth frame" if len(extra) else "frames in another order")
        raise RecordingError(recording.path / COLOR_DIR, f"{found}; expected one NNNNNN.png per depth frame "
                                                         f"({len(depth)} frames)")
    return recording.path / COLOR_DIR, indices, files


def check_detectable(recording: Recording) -> tuple[object, np.ndarray, tuple]:
    """`colour_frames`, or RecordingError where the recording has no colour frames or no color_intrinsics
    to register keypoints detected on them to the depth image."""
    from pipeline.core.errors import RecordingError

    found = colour_frames(recording)
    if found is None:
        raise RecordingError(recording.path, NO_KEYPOINTS)
    if recording.meta.color_intrinsics is None:
        from pipeline.core.recording import META_FILE

        raise RecordingError(recording.path / META_FILE, "has no color_intrinsics; they are needed to register "
                                                         "the keypoints detected on the colour images to the "
                                                         "depth image (a ROS bag can give them: "
                                                         "perception.ros.image_camera_info)")
    return found


def detect_keypoints(recording: Recording, config: DetectorConfig, progress: bool = False) -> list[np.ndarray]:
    """Stage 0: per frame the participant's joints (P, 7, 3), P 0 or 1, in depth-image pixels, detected on
    the recording's colour frames (perception.detector)."""
    from perception.detector import detect_in_depth_pixels, read_images

    source, indices, files = check_detectable(recording)
    meta = recording.meta
    if recording.camera is not None and meta.color_to_depth is None:
        log.warning("%s: no colour-to-depth extrinsics (perception.ros.color_to_depth_R / _t_m, image_registered, "
                    "or recording.yaml color_to_depth): the image is taken as seen from the depth camera's optical "
                    "centre and axes", source)
    images = read_images(files) if files else (recording.camera.color_rgb(i) for i in indices)
    return detect_in_depth_pixels(images, indices, meta.color_intrinsics, meta.depth_intrinsics, config, source,
                                  progress, meta.color_to_depth, recording.depth_m)


def keypoint_arrays(detections: list[np.ndarray]) -> dict[str, np.ndarray]:
    """The keypoint stage's artifact arrays: joints_px (F, 7, 3) [u, v, confidence] (0 where missed),
    person (F,) True where someone was found."""
    joints = np.zeros((len(detections), N_JOINTS, 3))
    person = np.array([len(d) > 0 for d in detections], bool)
    for k, d in enumerate(detections):
        if len(d):
            joints[k] = np.where(d[0, :, 2:] > 0, np.nan_to_num(d[0]), 0.0)
    return {"joints_px": joints, "person": person}


def with_keypoints(recording: Recording, arrays: dict[str, np.ndarray]) -> Recording:
    """The recording with the keypoint stage's keypoints, read as its keypoints/ BODY_25 JSON would be."""
    import dataclasses

    from perception.detector import to_body25
    from pipeline.core.errors import RecordingError
    from pipeline.core.recording import keypoints_of_people

    joints, person = arrays["joints_px"], arrays["person"]
    if len(joints) != recording.n_frames:
        raise RecordingError(recording.path, f"the keypoint artifact has {len(joints)} frames, the recording "
                                             f"{recording.n_frames}; re-run from keypoints")
    people = tuple(to_body25(j[None]) if p else np.zeros((0, 0, 3)) for j, p in zip(joints, person))
    return dataclasses.replace(recording, keypoints=keypoints_of_people(recording.depth_t_s, people),
                               keypoint_people=people)


def keypoints_in_depth_pixels(recording: Recording) -> Recording:
    """The recording with its keypoints in depth-image pixels: a `keypoints_in: color` recording's registered
    frame by frame (perception.detector.register_people, with each depth frame where the colour-to-depth
    extrinsics hold a translation) and keypoints_in set to depth; any other as it is."""
    import dataclasses

    from perception.detector import register_people
    from pipeline.core.recording import keypoints_of_people
    from pipeline.core.records import Keypoints2D

    meta = recording.meta
    if meta.keypoints_in == "depth" or recording.keypoints is None:
        return recording
    extrinsics = meta.color_to_depth
    if extrinsics is None:
        log.warning("%s: keypoints in colour pixels without color_to_depth in recording.yaml: the colour image is "
                    "taken as seen from the depth camera's optical centre and axes", recording.path)
    parallax = extrinsics is not None and bool(np.any(extrinsics.t_m))

    def registered(frame: int, people: np.ndarray) -> np.ndarray:
        if not len(people) or not (people[..., 2] > 0).any():
            return people
        return register_people(people, meta.color_intrinsics, meta.depth_intrinsics, extrinsics,
                               recording.depth_m(frame) if parallax else None)

    k = recording.keypoints
    people = None
    if recording.keypoint_people is not None:
        people = tuple(registered(i, p) for i, p in enumerate(recording.keypoint_people))
        keypoints = keypoints_of_people(k.t_s, people)
    else:
        joints = np.stack([registered(i, np.concatenate([k.uv_px[i], k.confidence[i, :, None]], axis=1)[None])[0]
                           for i in range(len(k.t_s))])
        keypoints = Keypoints2D(t_s=k.t_s, uv_px=joints[..., :2], confidence=joints[..., 2])
    return dataclasses.replace(recording, meta=dataclasses.replace(meta, keypoints_in="depth"), keypoints=keypoints,
                               keypoint_people=people)


def perceive(recording: Recording, config: PerceptionConfig, noise: DepthNoiseModel | None = None,
             progress: bool = False, processes: int = 1, helpers: DepthHelpers | None = None,
             floor_plane: np.ndarray | None = None, earlier_thighs: np.ndarray | None = None) -> Perception:
    """Run the perception stage on a loaded recording (its depth frames on `processes` processes, or
    on this one and `helpers`, started earlier: perception.depth.start_helpers); `floor_plane` (4,): the
    floor found before (a live stream's warm-up), in place of fitting it on these frames; `earlier_thighs`:
    the perception.depth.thigh_samples of the stream's frames before these."""
    if recording.keypoints is None:
        from pipeline.core.errors import RecordingError

        raise RecordingError(recording.path, NO_KEYPOINTS if colour_frames(recording) is None else
                             "has no keypoints (keypoints/ or keypoints.csv); run from the keypoints stage "
                             "to detect them on its colour images")
    recording = keypoints_in_depth_pixels(recording)
    if recording.keypoint_people is not None:
        track = track_keypoints(recording.depth_t_s, recording.keypoint_people, config.keypoints)
    else:
        track = track_single(recording.keypoints, config.keypoints)
    noise = noise or load_noise_model(config.depth.noise_model or None)
    keypoints = track.to_keypoints2d()
    floor = floor_plane
    if floor is None and measures_pose(recording, config.camera_pose):  # no floor, no pose: said before the depth of every frame
        check_depth_units(recording, config.depth)
        floor = fit_floor(recording, keypoints, config.depth)
        require_floor(recording, config.camera_pose, floor)
    depth = estimate_joint_depth(recording, config.depth, keypoints, noise, progress, processes, helpers, floor,
                                 earlier_thighs)
    camera_points = recording.meta.depth_intrinsics.back_project(track.uv_px, np.where(depth.valid, depth.depth_m,
                                                                                       np.nan))
    pose, pose_info, pose_notes = resolve_camera_pose(recording, config.camera_pose, depth.floor_plane,
                                                      camera_points)
    recording = with_camera_pose(recording, pose)
    vision = pose.to_world(camera_points)
    notes = pose_notes + check_depth_scale(recording, depth.floor_plane, vision, config.depth.depth_scale_refuse)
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
    return Perception(track, depth, imu, vision, notes, pose, pose_info)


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
    if p.camera_pose is not None:
        header["camera_pose"] = {**p.camera_pose_info, "R_world_camera": p.camera_pose.R_world_camera.tolist(),
                                 "t_world_camera_m": p.camera_pose.t_world_camera_m.tolist()}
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
    pose, info = None, None
    if "camera_pose" in header:
        info = dict(header["camera_pose"])
        pose = CameraPose(np.asarray(info.pop("R_world_camera"), float), np.asarray(info.pop("t_world_camera_m"), float))
    return Perception(track, depth, imu, a["vision_world_m"], tuple(header.get("notes", ())), pose, info)
