"""Recording-folder io: the canonical on-disk format (DESIGN.md "The recording").

Readers validate at the boundary: every problem is one `RecordingError` that names the file and says what
was expected and what was found. CSV rows are numbered as in a spreadsheet (the header is row 1).
Writers turn records into files the readers accept; `RecordingWriter` assembles a whole folder in a
temporary sibling and renames it into place only once it loads back cleanly.

    recording.yaml                   RecordingMeta (read_meta / write_meta)
    depth/frames.csv                 index,t_s (read_frames_csv / write_frames_csv)
    depth/NNNNNN.png                 uint16 depth counts, 0 = invalid (read_depth_png / write_depth_png)
    keypoints/NNNNNN_keypoints.json  OpenPose JSON, BODY_25, COCO-18/17, Halpe-26 or MediaPipe-33 (read_openpose_json)
    keypoints.csv                    alternative: index,t_s,{joint}_u,{joint}_v,{joint}_conf
    imu.csv                          t_s,sensor,gyro_x..z (rad/s),acc_x..z (m/s^2), long format
    truth/joints.csv                 motion CSV (read_motion_csv / write_motion_csv)
    truth/contacts.csv               t_s,r_contact,l_contact
    truth/events.csv                 t_s,foot,event
"""

from __future__ import annotations

import csv
import dataclasses
import json
import logging
import math
import shutil
from collections.abc import Sequence
from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np
import yaml

from pipeline.core.depth_png import check_depth_files, read_depth_png, write_depth_png  # noqa: F401 (recording io)
from pipeline.core.errors import MAX_QUOTE, RecordingError, finite_number, load_yaml, quote, regular_file
from pipeline.core.outdir import check_output_folder, replace_folder, temporary_sibling
from pipeline.core.records import (
    ACTIVITIES,
    DISTORTION_MODELS,
    FEET,
    GAIT_EVENT_KINDS,
    IMU_SENSORS,
    TESTS,
    CameraIntrinsics,
    CameraPose,
    Contacts,
    Extrinsics,
    GaitEvents,
    ImuPlacement,
    ImuStream,
    JointTrack,
    DepthSource,
    Keypoints2D,
    Recording,
    RecordingMeta,
    Truth,
    imu_units_problem,
)
from pipeline.core.skeleton import JOINTS, KEYPOINT_LAYOUTS, LAYOUT_NAMES, LINK_NAMES, N_JOINTS, layout_joints

log = logging.getLogger(__name__)

META_VERSION = 1
"""The recording.yaml version this module reads and writes."""
META_FILE = "recording.yaml"
FRAMES_FILE = "depth/frames.csv"
KEYPOINTS_DIR = "keypoints"
KEYPOINTS_CSV = "keypoints.csv"
IMU_FILE = "imu.csv"
JOINTS_FILE = "truth/joints.csv"
CONTACTS_FILE = "truth/contacts.csv"
EVENTS_FILE = "truth/events.csv"
CAMERA_FILES = ("camera.bag", "camera.db3")
INTRINSICS_TOLERANCE_PX = 0.05
"""recording.yaml intrinsics may differ this much from a camera file's (rounding when copied)."""

ROTATION_TOLERANCE = 1e-6
KEYPOINT_TIME_TOLERANCE_S = 1e-3
"""keypoints.csv t_s may differ this much from depth/frames.csv (rounding in the CSV)."""

TIME_FORMAT = "{:.6f}"
VALUE_FORMAT = "{:.9g}"

FRAME_COLUMNS = ("index", "t_s")
IMU_AXES = ("x", "y", "z")
IMU_COLUMNS = ("t_s", "sensor", *(f"gyro_{a}" for a in IMU_AXES), *(f"acc_{a}" for a in IMU_AXES))
JOINT_COLUMNS = tuple(f"{joint}_{axis}" for joint in JOINTS for axis in ("x", "y", "z"))
MOTION_COLUMNS = ("t_s", *JOINT_COLUMNS)
ACTIVITY_COLUMN = "activity"
SIGMA_COLUMNS = tuple(f"{joint}_sigma_m" for joint in JOINTS)
"""Optional motion CSV columns: the 3-D position sigma of each joint (koopgait's joints.csv writes them)."""
CONTACT_COLUMNS = ("t_s", *(f"{foot}_contact" for foot in FEET))
EVENT_COLUMNS = ("t_s", "foot", "event")
KEYPOINT_COLUMNS = ("index", "t_s", *(f"{joint}_{c}" for joint in JOINTS for c in ("u", "v", "conf")))


def depth_png_name(index: int) -> str:
    """File name of depth frame `index` inside depth/."""
    return f"{index:06d}.png"


def keypoints_json_name(index: int) -> str:
    """File name of the OpenPose output for frame `index` inside keypoints/."""
    return f"{index:06d}_keypoints.json"


# --------------------------------------------------------------------------------------------------
# recording.yaml


def _plain(value):
    """Plain YAML-safe data: numpy arrays and scalars become lists and Python numbers."""
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    return value


def _meta_to_dict(meta: RecordingMeta) -> dict:
    def intrinsics(c: CameraIntrinsics) -> dict:
        lens = ("distortion", "coeffs")
        return {f.name: getattr(c, f.name) for f in fields(c) if f.name not in lens or c.distorted}

    def placement(p: ImuPlacement) -> dict:
        entry = {"link": LINK_NAMES[p.link]}
        if p.R_link_sensor is not None:
            entry["R_link_sensor"] = p.R_link_sensor
        return entry

    data = {"version": meta.version, "id": meta.id, "test": meta.test, "participant": meta.participant,
            "depth_intrinsics": intrinsics(meta.depth_intrinsics)}
    if meta.color_intrinsics is not None:
        data["color_intrinsics"] = intrinsics(meta.color_intrinsics)
    if meta.color_to_depth is not None:
        data["color_to_depth"] = {"R": meta.color_to_depth.R, "t_m": meta.color_to_depth.t_m}
    if meta.camera_pose is not None:
        data["camera_to_world"] = {"R_world_camera": meta.camera_pose.R_world_camera,
                                   "t_world_camera_m": meta.camera_pose.t_world_camera_m}
    data["imus"] = {p.sensor: placement(p) for p in meta.imus}
    data["imu_clock_offset_s"] = meta.imu_clock_offset_s
    data["depth_scale_m"] = meta.depth_scale_m
    data["keypoints_in"] = meta.keypoints_in
    data["course"] = meta.course
    return _plain(data)


def rotation_problem(R: np.ndarray) -> str | None:
    """Why the finite (3, 3) `R` is no proper rotation (within ROTATION_TOLERANCE); None where it is one."""
    with np.errstate(over="ignore", invalid="ignore"):  # entries like 1e200: inf or NaN, refused below
        orthonormality = float(np.max(np.abs(R.T @ R - np.eye(3))))
        det = float(np.linalg.det(R))
    if orthonormality <= ROTATION_TOLERANCE and abs(det - 1.0) <= ROTATION_TOLERANCE:
        return None
    return (f"not a proper rotation: max |R^T R - I| = {orthonormality:.2g}, det = {det:.6g}; expected "
            f"orthonormal with det +1 (tolerance {ROTATION_TOLERANCE:g})")


@dataclass(frozen=True)
class _YamlChecker:
    """Typed access to the values of one YAML file; every failure names the file and the key."""

    path: Path

    def error(self, where: str, problem: str) -> RecordingError:
        return RecordingError(self.path, f"{where}: {problem}" if where else problem)

    def mapping(self, value, where: str, required: Sequence[str], optional: Sequence[str] = ()) -> dict:
        if not isinstance(value, dict):
            raise self.error(where, f"expected a mapping, found {quote(value)}")
        valid = (*required, *optional)
        prefix = f"{where}." if where else ""
        unknown = [k for k in value if k not in valid]
        if unknown:
            key = unknown[0][:MAX_QUOTE] if isinstance(unknown[0], str) else quote(unknown[0])
            raise self.error("", f"unknown key {prefix}{key}; valid keys here: {', '.join(valid)}")
        missing = [k for k in required if k not in value]
        if missing:
            raise self.error("", f"missing key {prefix}{missing[0]}; required here: {', '.join(required)}")
        return value

    def number(self, value, where: str) -> float:
        number = finite_number(value)
        if number is None:
            raise self.error(where, f"expected a finite number, found {quote(value)}")
        return number

    def positive(self, value, where: str) -> float:
        number = self.number(value, where)
        if number <= 0:
            raise self.error(where, f"expected a positive number, found {quote(value)}")
        return number

    def integer(self, value, where: str, minimum: int | None = None) -> int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise self.error(where, f"expected an integer, found {quote(value)}")
        if minimum is not None and value < minimum:
            raise self.error(where, f"expected an integer >= {minimum}, found {quote(value)}")
        return value

    def text(self, value, where: str) -> str:
        if not isinstance(value, str) or not value.strip():
            hint = " (quote it in the YAML)" if isinstance(value, (int, float)) else ""
            raise self.error(where, f"expected non-empty text, found {quote(value)}{hint}")
        return value

    def choice(self, value, where: str, valid: Sequence[str]) -> str:
        if value not in valid:
            raise self.error(where, f"{quote(value)} is not one of {', '.join(valid)}")
        return value

    def array(self, value, where: str, shape: tuple[int, ...]) -> np.ndarray:
        expected = f"{shape[0]} finite numbers" if len(shape) == 1 else f"a {'x'.join(map(str, shape))} matrix"
        try:
            array = np.asarray(value, dtype=float)
        except (TypeError, ValueError, OverflowError):  # OverflowError: an integer too large for a float
            array = None
        if array is None or array.shape != shape or not np.all(np.isfinite(array)):
            raise self.error(where, f"expected {expected} (nested lists of finite numbers), found {quote(value)}")
        return array

    def rotation(self, value, where: str) -> np.ndarray:
        R = self.array(value, where, (3, 3))
        problem = rotation_problem(R)
        if problem is not None:
            raise self.error(where, problem)
        return R

    def intrinsics(self, value, where: str, rectified: bool = False) -> CameraIntrinsics:
        """`rectified`: no lens model allowed (a depth image)."""
        names = [f.name for f in fields(CameraIntrinsics)]
        data = self.mapping(value, where, names[:6], () if rectified else names[6:])
        width = self.integer(data["width_px"], f"{where}.width_px", minimum=1)
        height = self.integer(data["height_px"], f"{where}.height_px", minimum=1)
        fx = self.positive(data["fx_px"], f"{where}.fx_px")
        fy = self.positive(data["fy_px"], f"{where}.fy_px")
        cx, cy = self.number(data["cx_px"], f"{where}.cx_px"), self.number(data["cy_px"], f"{where}.cy_px")
        for name, centre, size in (("cx_px", cx, width), ("cy_px", cy, height)):
            if not 0.0 <= centre <= size:
                raise self.error(f"{where}.{name}", f"principal point {centre:g} lies outside the image "
                                                    f"(expected 0..{size})")
        model = self.choice(data.get("distortion", "none"), f"{where}.distortion", DISTORTION_MODELS)
        coeffs = self.array(data.get("coeffs", [0.0] * 5), f"{where}.coeffs (k1, k2, p1, p2, k3)", (5,))
        return CameraIntrinsics(width, height, fx, fy, cx, cy, model, tuple(float(c) for c in coeffs))

    def extrinsics(self, value, where: str) -> Extrinsics:
        data = self.mapping(value, where, ("R", "t_m"))
        return Extrinsics(self.rotation(data["R"], f"{where}.R"), self.array(data["t_m"], f"{where}.t_m", (3,)))

    def camera_pose(self, value, where: str) -> CameraPose:
        if isinstance(value, dict):
            data = self.mapping(value, where, ("R_world_camera", "t_world_camera_m"))
            R = self.rotation(data["R_world_camera"], f"{where}.R_world_camera")
            t = self.array(data["t_world_camera_m"], f"{where}.t_world_camera_m", (3,))
            return CameraPose(R, t)
        T = self.array(value, f"{where} (a 4x4 matrix, or R_world_camera and t_world_camera_m)", (4, 4))
        if np.max(np.abs(T[3] - [0.0, 0.0, 0.0, 1.0])) > ROTATION_TOLERANCE:
            raise self.error(where, f"last row of the 4x4 matrix is {T[3].tolist()}; expected [0, 0, 0, 1]")
        return CameraPose(self.rotation(T[:3, :3], f"{where} rotation block"), T[:3, 3].copy())

    def course(self, value, where: str) -> dict:
        """The course mapping (COURSE_KEYS), its values typed; the timed line's four keys all or none."""
        data = self.mapping(value, where, (), tuple(COURSE_KEYS))
        course = {}
        for key, kind in COURSE_KEYS.items():
            if key not in data:
                continue
            item, v = f"{where}.{key}", data[key]
            if kind == "xy":
                course[key] = self.array(v, item, (2,)).tolist()
            elif kind == "distances":
                if not isinstance(v, list) or not v:
                    raise self.error(item, f"expected a list of positive distances in metres, found {quote(v)}")
                course[key] = [self.positive(d, f"{item}[{i}]") for i, d in enumerate(v)]
            elif kind == "count":
                course[key] = self.integer(v, item, minimum=1)
            elif kind == "positive":
                course[key] = self.positive(v, item)
            elif kind == "number":
                course[key] = self.number(v, item)
            else:
                course[key] = self.choice(v, item, kind)
        given = [k for k in COURSE_TIMED_LINE if k in course]
        if given and len(given) < len(COURSE_TIMED_LINE):
            absent = [k for k in COURSE_TIMED_LINE if k not in course]
            raise self.error(where, f"has {', '.join(given)} but not {', '.join(absent)}; the timed walk's line "
                                    f"needs all of {', '.join(COURSE_TIMED_LINE)} (or none: the walk is detected)")
        if given and not course["timed_from_m"] < course["timed_to_m"]:
            raise self.error(f"{where}.timed_from_m", f"{course['timed_from_m']:g} is not before timed_to_m "
                                                      f"{course['timed_to_m']:g}")
        return course

    def placement(self, sensor: str, value, where: str) -> ImuPlacement:
        self.choice(sensor, where, IMU_SENSORS)
        if isinstance(value, str):
            value = {"link": value}
        data = self.mapping(value, where, ("link",), ("R_link_sensor",))
        link = self.choice(data["link"], f"{where}.link", LINK_NAMES)
        R = data.get("R_link_sensor")
        R = None if R is None else self.rotation(R, f"{where}.R_link_sensor")
        return ImuPlacement(sensor, LINK_NAMES.index(link), R)


COURSE_KEYS = {
    "start_xy_m": "xy", "direction_deg": "number", "walk_length_m": "positive", "timed_from_m": "number",
    "timed_to_m": "number", "chair_xy_m": "xy", "walk_out_m": "positive", "stands": "count",
    "scene": ("wall",), "distances_m": "distances",
}
"""recording.yaml course keys and their kind: the walk's start line (world x, y), direction and length, the
timed zone along it; the chair of a TUG or 5xSTS, the TUG's walk out and the stands of a 5xSTS; a
calibration scene's wall distances."""
COURSE_TIMED_LINE = ("start_xy_m", "direction_deg", "timed_from_m", "timed_to_m")
"""The course keys the timed walk uses (pipeline.outputs.outcomes), all or none."""
_META_REQUIRED = ("version", "id", "test", "participant", "depth_intrinsics")
_META_OPTIONAL = ("camera_to_world", "color_intrinsics", "color_to_depth", "imus", "imu_clock_offset_s",
                  "depth_scale_m", "keypoints_in", "course")
KEYPOINT_IMAGES = ("depth", "color")


def _meta_from_dict(path: Path, data) -> RecordingMeta:
    check = _YamlChecker(path)
    data = check.mapping(data, "", _META_REQUIRED, _META_OPTIONAL)
    version = check.integer(data["version"], "version")
    if version != META_VERSION:
        raise check.error("version", f"found {version}; this koopgait reads version {META_VERSION}")
    color = data.get("color_intrinsics")
    color = None if color is None else check.intrinsics(color, "color_intrinsics")
    imus = data.get("imus") or {}
    if not isinstance(imus, dict):
        raise check.error("imus", f"expected a mapping sensor -> link, found {quote(imus)}")
    placements = {s: check.placement(s, v, f"imus.{s}") for s, v in imus.items()}
    keypoints_in = check.choice(data.get("keypoints_in", "depth"), "keypoints_in", KEYPOINT_IMAGES)
    if keypoints_in == "color" and color is None:
        raise check.error("keypoints_in", "is color but recording.yaml has no color_intrinsics")
    return RecordingMeta(
        id=check.text(data["id"], "id"),
        test=check.choice(data["test"], "test", TESTS),
        participant=check.text(data["participant"], "participant"),
        depth_intrinsics=check.intrinsics(data["depth_intrinsics"], "depth_intrinsics", rectified=True),
        camera_pose=(None if data.get("camera_to_world") is None
                     else check.camera_pose(data["camera_to_world"], "camera_to_world")),
        imus=tuple(placements[s] for s in IMU_SENSORS if s in placements),
        color_intrinsics=color,
        color_to_depth=(None if data.get("color_to_depth") is None
                        else check.extrinsics(data["color_to_depth"], "color_to_depth")),
        imu_clock_offset_s=check.number(data.get("imu_clock_offset_s", 0.0), "imu_clock_offset_s"),
        depth_scale_m=check.positive(data.get("depth_scale_m", 0.001), "depth_scale_m"),
        keypoints_in=keypoints_in,
        course={} if data.get("course") is None else check.course(data["course"], "course"),
        version=version,
    )


def write_meta(path: str | Path, meta: RecordingMeta) -> None:
    """Write recording.yaml; the content is checked with the reader's rules first."""
    path = Path(path)
    data = _meta_to_dict(meta)
    _meta_from_dict(path, data)
    path.write_text(yaml.safe_dump(data, sort_keys=False, default_flow_style=None))


def with_camera_pose(recording: Recording, pose: CameraPose) -> Recording:
    """The recording with camera_to_world `pose` (the one the perception stage used: given or measured)."""
    return dataclasses.replace(recording, meta=dataclasses.replace(recording.meta, camera_pose=pose))


def read_meta(path: str | Path) -> RecordingMeta:
    """Read and validate recording.yaml (strict: unknown keys, wrong types, bad rotations are errors)."""
    path = Path(path)
    data = load_yaml(path, RecordingError, "missing; every recording folder needs a recording.yaml")
    if data is None:
        raise RecordingError(path, "empty file; expected the recording's keys (id, test, participant, ...)")
    if not isinstance(data, dict):
        raise RecordingError(path, f"expected a mapping of keys at the top level, found {quote(data)}")
    return _meta_from_dict(path, data)


# --------------------------------------------------------------------------------------------------
# OpenPose keypoints


def write_openpose_json(path: str | Path, people: Sequence[np.ndarray]) -> None:
    """Write one frame of OpenPose output; each person is (K, 3) [x_px, y_px, confidence], K a layout's count
    (skeleton.KEYPOINT_LAYOUTS)."""
    entries = []
    for i, person in enumerate(people):
        person = np.asarray(person, dtype=float)
        if person.ndim != 2 or person.shape[1] != 3 or person.shape[0] not in KEYPOINT_LAYOUTS:
            raise ValueError(f"write_openpose_json: person {i} has shape {person.shape}; "
                             f"expected (K, 3), K one of {LAYOUT_NAMES}")
        if not np.all(np.isfinite(person)):
            raise ValueError(f"write_openpose_json: person {i} holds NaN or inf (use confidence 0 for a miss)")
        entries.append({"person_id": [-1], "pose_keypoints_2d": person.ravel().tolist()})
    Path(path).write_text(json.dumps({"version": 1.3, "people": entries}))


def _person_keypoints(path: Path, i: int, person) -> np.ndarray:
    where = f"people[{i}].pose_keypoints_2d"
    values = person.get("pose_keypoints_2d") if isinstance(person, dict) else None
    if not isinstance(values, list):
        raise RecordingError(path, f'people[{i}] has no "pose_keypoints_2d" list; expected OpenPose output')
    if not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in values):
        raise RecordingError(path, f"{where} holds values that are not numbers")
    if len(values) % 3:
        raise RecordingError(path, f"{where} has {len(values)} values, not a multiple of 3 (x, y, confidence)")
    n = len(values) // 3
    if n not in KEYPOINT_LAYOUTS:
        raise RecordingError(path, f"{where} has {n} keypoints; expected {LAYOUT_NAMES}")
    try:
        keypoints = np.asarray(values, dtype=float).reshape(n, 3)
    except OverflowError:
        raise RecordingError(path, f"{where} holds an integer too large for a float") from None
    if not np.all(np.isfinite(keypoints)):
        raise RecordingError(path, f"{where} holds NaN or inf; expected finite numbers "
                                   "(0 confidence for a miss)")
    conf = keypoints[:, 2]
    if np.any((conf < 0) | (conf > 1)):
        bad = conf[(conf < 0) | (conf > 1)][0]
        raise RecordingError(path, f"{where} has confidence {bad:g}; expected values in [0, 1]")
    return keypoints


def read_openpose_json(path: str | Path) -> np.ndarray:
    """Read one frame of OpenPose output -> (P, K, 3) [x_px, y_px, confidence]; P may be 0 (then K is 0)."""
    path = Path(path)
    regular_file(path, RecordingError, "missing; expected OpenPose output")
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise RecordingError(path, "missing; expected OpenPose output") from None
    except ValueError as exc:  # JSONDecodeError, UnicodeDecodeError, an integer beyond int_max_str_digits
        raise RecordingError(path, f"not valid JSON ({str(exc)[:MAX_QUOTE]}); expected OpenPose output") from None
    except RecursionError:
        raise RecordingError(path, "not valid JSON (nested too deeply); expected OpenPose output") from None
    if not isinstance(data, dict) or not isinstance(data.get("people"), list):
        raise RecordingError(path, 'no "people" list; expected OpenPose output '
                                   '{"version": 1.3, "people": [...]}')
    people = [_person_keypoints(path, i, person) for i, person in enumerate(data["people"])]
    counts = {p.shape[0] for p in people}
    if len(counts) > 1:
        raise RecordingError(path, f"people mix keypoint counts {sorted(counts)}; expected one layout per file")
    return np.stack(people) if people else np.zeros((0, 0, 3))


def keypoints_to_joints(people: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The 7 joints of the most confident person: (P, K, 3) -> uv_px (7, 2) (NaN where missed), confidence (7,).

    The person with the highest confidence summed over the 7 joints wins (tracking across frames is the
    perception stage's job). K selects the layout (skeleton.KEYPOINT_LAYOUTS). No person: all missed.
    """
    people = np.asarray(people, dtype=float)
    if people.ndim != 3 or people.shape[2] != 3:
        raise ValueError(f"keypoints_to_joints: expected (P, K, 3), found {people.shape}")
    uv = np.full((N_JOINTS, 2), np.nan)
    if people.shape[0] == 0:
        return uv, np.zeros(N_JOINTS)
    if people.shape[1] not in KEYPOINT_LAYOUTS:
        raise ValueError(f"keypoints_to_joints: {people.shape[1]} keypoints; expected {LAYOUT_NAMES}")
    joints = layout_joints(people)
    best = joints[int(np.argmax(joints[:, :, 2].sum(axis=1)))]
    confidence = best[:, 2].copy()
    seen = confidence > 0
    uv[seen] = best[seen, :2]
    return uv, confidence


def keypoints_of_people(t_s: np.ndarray, people: Sequence[np.ndarray]) -> Keypoints2D:
    """Keypoints2D at frame times t_s (F,) of the most confident person of each frame's people (P, K, 3)
    (keypoints_to_joints)."""
    uv, confidence = np.full((len(people), N_JOINTS, 2), np.nan), np.zeros((len(people), N_JOINTS))
    for k, frame in enumerate(people):
        uv[k], confidence[k] = keypoints_to_joints(frame)
    return Keypoints2D(t_s=t_s, uv_px=uv, confidence=confidence)


# --------------------------------------------------------------------------------------------------
# CSV tables


@dataclass(frozen=True)
class _Cells:
    """How the cells of one CSV column are read: "number" (float; where `empty_ok` an empty cell or 'nan' is
    NaN, else an error; inf never), "index" (a non-negative integer, int64), or "choice" (one of `choices`,
    stored as its position there; where `empty_ok` an empty cell is -1)."""

    kind: str
    empty_ok: bool = False
    choices: tuple[str, ...] = ()


_NUMBER, _NUMBER_OR_EMPTY = _Cells("number"), _Cells("number", empty_ok=True)
_CELLS = {
    "index": _Cells("index"), "t_s": _NUMBER, "sensor": _Cells("choice", choices=IMU_SENSORS),
    **dict.fromkeys(IMU_COLUMNS[2:], _NUMBER),
    **dict.fromkeys((*JOINT_COLUMNS, *SIGMA_COLUMNS), _NUMBER_OR_EMPTY),
    ACTIVITY_COLUMN: _Cells("choice", empty_ok=True, choices=ACTIVITIES),
    **dict.fromkeys(CONTACT_COLUMNS[1:], _Cells("choice", choices=("0", "1"))),
    "foot": _Cells("choice", choices=FEET), "event": _Cells("choice", choices=GAIT_EVENT_KINDS),
    **{f"{joint}_{c}": _NUMBER_OR_EMPTY for joint in JOINTS for c in ("u", "v")},
    **{f"{joint}_conf": _NUMBER for joint in JOINTS},
}
"""Every CSV column koopgait reads, by name (a name means the same in every file)."""
CHUNK_ROWS = 8192
"""CSV rows are checked this many at a time while the file streams in, so a bad cell near the top of a
million-row file is reported at once, and memory holds numbers, not the file's text."""
INDEX_DIGITS = 18
"""A frame index has at most this many digits (int64)."""


def _is_float(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


class _BadCell(Exception):
    def __init__(self, i: int, problem: str):
        self.i, self.problem = i, problem


def _parse_cells(name: str, rule: _Cells, cells: list[str]) -> np.ndarray:
    """One column's stripped cells -> its values (see _Cells); _BadCell for the first bad one."""
    if rule.kind == "number":
        if rule.empty_ok:
            cells = [c or "nan" for c in cells]
        try:
            values = np.asarray(cells, dtype=float)
        except ValueError:
            i = next((i for i, c in enumerate(cells) if not _is_float(c)), 0)
            raise _BadCell(i, f"{name} is {quote(cells[i]) if cells[i] else 'empty'}; expected a number") from None
        bad = np.isinf(values) if rule.empty_ok else ~np.isfinite(values)
        if bad.any():
            i = int(np.argmax(bad))
            raise _BadCell(i, f"{'NaN' if np.isnan(values[i]) else 'inf'} in {name}; expected a finite number")
        return values
    if rule.kind == "index":
        for i, cell in enumerate(cells):
            if not (cell.isascii() and cell.isdigit() and len(cell) <= INDEX_DIGITS):
                raise _BadCell(i, f"{name} is {quote(cell)}; expected a non-negative integer (at most "
                                  f"{INDEX_DIGITS} digits)")
        return np.asarray(cells, dtype=np.int64)
    position = {c: k for k, c in enumerate(rule.choices)} | ({"": -1} if rule.empty_ok else {})
    codes = np.asarray([position.get(c, -2) for c in cells], dtype=np.int16)
    if np.any(codes == -2):
        i = int(np.argmax(codes == -2))
        raise _BadCell(i, f"{name} {quote(cells[i])} is not one of {', '.join(rule.choices)}")
    return codes


@dataclass(frozen=True)
class _Table:
    """A CSV file's columns, each read by its _CELLS rule, with the spreadsheet row of each data row."""

    path: Path
    columns: tuple[str, ...]
    values: dict[str, np.ndarray]
    row_numbers: np.ndarray

    def __len__(self) -> int:
        return len(self.row_numbers)

    def __getitem__(self, name: str) -> np.ndarray:
        return self.values[name]

    def error(self, problem: str, i: int | None = None) -> RecordingError:
        return RecordingError(self.path, problem if i is None else f"row {self.row_numbers[i]}: {problem}")

    def times(self, name: str = "t_s", strict: bool = True, rows: np.ndarray | None = None,
              label: str = "") -> np.ndarray:
        """Time column (or its `rows`), checked increasing (strictly unless strict=False)."""
        t = self[name]
        rows = np.arange(len(t)) if rows is None else rows
        t = t[rows]
        step = np.diff(t)
        bad = step <= 0 if strict else step < 0
        if bad.any():
            k = int(np.argmax(bad))
            before, after = TIME_FORMAT.format(t[k]), TIME_FORMAT.format(t[k + 1])
            trend = "not increasing" if strict else "decreasing"
            problem = (f"duplicated {name} {after}{label}" if step[k] == 0
                       else f"{name} {trend}{label} ({after} after {before})")
            raise self.error(problem, int(rows[k + 1]))
        return t


def _read_table(path: Path, required: Sequence[str], optional: Sequence[str] = (), min_rows: int = 1) -> _Table:
    """Read a CSV with a header; the columns must be `required` plus any of `optional`, nothing else. The
    file streams in; its cells are checked CHUNK_ROWS rows at a time, so the first bad row (the one
    reported) ends the read."""
    expected = ",".join((*required, *optional))
    regular_file(path, RecordingError, f"missing; expected a CSV with columns {expected}")
    reader = None
    try:
        with path.open(encoding="utf-8-sig", newline="") as f:
            reader = csv.reader(f)
            return _stream_table(path, reader, required, optional, min_rows, expected)
    except UnicodeDecodeError:
        raise RecordingError(path, f"not a text file (not UTF-8); expected a CSV with columns {expected}") from None
    except csv.Error as exc:  # a cell over csv.field_size_limit() (128 kB), or an unterminated quote
        raise RecordingError(path, f"row {reader.line_num if reader else 1}: {str(exc)[:MAX_QUOTE]}; expected a "
                                   f"CSV with columns {expected}") from None


def _stream_table(path: Path, reader, required: Sequence[str], optional: Sequence[str], min_rows: int,
                  expected: str) -> _Table:
    header = next(reader, None)
    if not header or not any(cell.strip() for cell in header):
        raise RecordingError(path, f"empty file; expected a header row {expected}")
    columns = tuple(cell.strip()[:MAX_QUOTE] for cell in header)
    duplicated = sorted({c for c in columns if columns.count(c) > 1})
    missing = [c for c in required if c not in columns]
    unknown = [c for c in columns if c not in required and c not in optional]
    for problem, names in (("duplicated", duplicated), ("missing", missing), ("unknown", unknown)):
        if names:
            more = f" and {len(names) - 5} more" if len(names) > 5 else ""
            raise RecordingError(path, f"{problem} columns {', '.join(names[:5])}{more}; expected {expected}")
    values: dict[str, list[np.ndarray]] = {name: [] for name in columns}
    numbers: list[int] = []
    rows: list[list[str]] = []

    def check_rows() -> None:
        """Parse the rows read since the last call; raise for the first bad cell (row, then column order)."""
        problems = []
        for k, name in enumerate(columns):
            try:
                values[name].append(_parse_cells(name, _CELLS[name], [row[k].strip() for row in rows]))
            except _BadCell as bad:
                problems.append((bad.i, bad.problem))
        if problems:
            i, problem = min(problems, key=lambda p: p[0])
            raise RecordingError(path, f"row {numbers[len(numbers) - len(rows) + i]}: {problem}")
        rows.clear()

    for row in reader:
        if len(row) != len(columns) or not row[0].strip():
            if not any(cell.strip() for cell in row):
                continue
            if len(row) != len(columns):
                check_rows()
                raise RecordingError(path, f"row {reader.line_num}: {len(row)} fields; expected {len(columns)} "
                                           f"({','.join(columns)})")
        rows.append(row)
        numbers.append(reader.line_num)
        if len(rows) == CHUNK_ROWS:
            check_rows()
    check_rows()
    if len(numbers) < min_rows:
        raise RecordingError(path, f"{len(numbers)} data rows below the header; expected at least {min_rows}")
    return _Table(path, columns, {name: np.concatenate(parts) for name, parts in values.items()},
                  np.asarray(numbers))


def _format(values, form: str = VALUE_FORMAT) -> list[str]:
    """Cells for a column of numbers; NaN becomes an empty cell."""
    return ["" if v != v else form.format(v) for v in np.asarray(values, dtype=float).ravel().tolist()]


def _write_table(path: str | Path, header: Sequence[str], columns: Sequence[Sequence[str]]) -> None:
    with Path(path).open("w", newline="", encoding="utf-8") as f:
        writer = csv.writer(f, lineterminator="\n")
        writer.writerow(header)
        writer.writerows(zip(*columns))


def _xyz(table: _Table, prefix: str) -> np.ndarray:
    return np.stack([table[f"{prefix}_{a}"] for a in IMU_AXES], axis=1)


# --------------------------------------------------------------------------------------------------
# depth/frames.csv and keypoints.csv


def write_frames_csv(path: str | Path, index: np.ndarray, t_s: np.ndarray) -> None:
    """Write depth/frames.csv: frame index (F,) and camera time (F,)."""
    _write_table(path, FRAME_COLUMNS, [[str(int(i)) for i in index], _format(t_s, TIME_FORMAT)])


def read_frames_csv(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Read depth/frames.csv -> index (F,) int64 and t_s (F,), both strictly increasing."""
    table = _read_table(Path(path), FRAME_COLUMNS)
    index = table["index"]
    step = np.diff(index)
    if np.any(step <= 0):
        k = int(np.argmax(step <= 0)) + 1
        raise table.error(f"index {index[k]} after {index[k - 1]}; expected increasing frame indices", k)
    return index, table.times()


def write_keypoints_csv(path: str | Path, index: np.ndarray, keypoints: Keypoints2D) -> None:
    """Write keypoints.csv: frame index (F,) and the 7 joints' pixels and confidences."""
    columns = [[str(int(i)) for i in index], _format(keypoints.t_s, TIME_FORMAT)]
    for j in range(N_JOINTS):
        columns += [_format(keypoints.uv_px[:, j, 0]), _format(keypoints.uv_px[:, j, 1]),
                    _format(keypoints.confidence[:, j])]
    _write_table(path, KEYPOINT_COLUMNS, columns)


def read_keypoints_csv(path: str | Path) -> tuple[np.ndarray, Keypoints2D]:
    """Read keypoints.csv -> frame index (F,) and Keypoints2D; u, v may be empty only where conf is 0."""
    table = _read_table(Path(path), KEYPOINT_COLUMNS)
    index = table["index"]
    uv = np.full((len(table), N_JOINTS, 2), np.nan)
    confidence = np.zeros((len(table), N_JOINTS))
    for j, joint in enumerate(JOINTS):
        conf = table[f"{joint}_conf"]
        if np.any((conf < 0) | (conf > 1)):
            i = int(np.argmax((conf < 0) | (conf > 1)))
            raise table.error(f"{joint}_conf is {conf[i]:g}; expected a confidence in [0, 1]", i)
        u, v = table[f"{joint}_u"], table[f"{joint}_v"]
        seen = conf > 0
        unplaced = seen & (np.isnan(u) | np.isnan(v))
        if unplaced.any():
            raise table.error(f"{joint}_u/{joint}_v empty but {joint}_conf > 0", int(np.argmax(unplaced)))
        uv[seen, j] = np.stack([u, v], axis=1)[seen]
        confidence[:, j] = conf
    return index, Keypoints2D(t_s=table.times(), uv_px=uv, confidence=confidence)


# --------------------------------------------------------------------------------------------------
# imu.csv


def write_imu_csv(path: str | Path, streams: Sequence[ImuStream]) -> None:
    """Write imu.csv in long format, rows in time order across sensors."""
    sensors = [s.sensor for s in streams]
    if not sensors or len(set(sensors)) != len(sensors) or not set(sensors) <= set(IMU_SENSORS):
        raise ValueError(f"write_imu_csv: sensors {sensors}; expected distinct names from {IMU_SENSORS}")
    t = np.concatenate([s.t_s for s in streams])
    name = np.concatenate([np.full(len(s.t_s), s.sensor) for s in streams])
    gyro = np.concatenate([s.gyro_rad_s for s in streams]).reshape(-1, 3)
    acc = np.concatenate([s.acc_m_s2 for s in streams]).reshape(-1, 3)
    order = np.argsort(t, kind="stable")
    columns = [_format(t[order], TIME_FORMAT), name[order].tolist()]
    columns += [_format(gyro[order, k]) for k in range(3)] + [_format(acc[order, k]) for k in range(3)]
    _write_table(path, IMU_COLUMNS, columns)


def _check_imu_units(table: _Table, stream: ImuStream) -> None:
    problem = imu_units_problem(f"sensor {stream.sensor}", stream.gyro_rad_s, stream.acc_m_s2)
    if problem is not None:
        raise table.error(problem)


def read_imu_csv(path: str | Path) -> tuple[ImuStream, ...]:
    """Read imu.csv -> one stream per sensor present, in IMU_SENSORS order; checks time order and units."""
    table = _read_table(Path(path), IMU_COLUMNS)
    sensor = table["sensor"]
    gyro, acc = _xyz(table, "gyro"), _xyz(table, "acc")
    streams = []
    for code, name in enumerate(IMU_SENSORS):
        rows = np.flatnonzero(sensor == code)
        if len(rows) == 0:
            continue
        if len(rows) < 2:
            raise table.error(f"sensor {name} has 1 sample; expected at least 2", int(rows[0]))
        t = table.times(rows=rows, label=f" for sensor {name}")
        stream = ImuStream(sensor=name, t_s=t, gyro_rad_s=gyro[rows], acc_m_s2=acc[rows])
        _check_imu_units(table, stream)
        streams.append(stream)
    return tuple(streams)


# --------------------------------------------------------------------------------------------------
# truth: motion CSV, contacts, events


def write_motion_csv(path: str | Path, track: JointTrack, joint_sigma_m: np.ndarray | None = None) -> None:
    """Write a motion CSV (t_s, {joint}_{x,y,z}, the {joint}_sigma_m columns when `joint_sigma_m` (K, 7) is
    given, and activity when any is known); NaN as empty cells."""
    joints = np.asarray(track.joints_world_m, dtype=float)
    if joints.shape != (len(track.t_s), N_JOINTS, 3):
        raise ValueError(f"write_motion_csv: joints_world_m {joints.shape}; expected ({len(track.t_s)}, 7, 3)")
    columns = [_format(track.t_s, TIME_FORMAT)] + [_format(c) for c in joints.reshape(len(joints), -1).T]
    header = list(MOTION_COLUMNS)
    if joint_sigma_m is not None:
        sigma = np.asarray(joint_sigma_m, dtype=float)
        if sigma.shape != (len(track.t_s), N_JOINTS):
            raise ValueError(f"write_motion_csv: joint_sigma_m {sigma.shape}; expected ({len(track.t_s)}, 7)")
        header.extend(SIGMA_COLUMNS)
        columns.extend(_format(c) for c in sigma.T)
    if track.has_activity:
        header.append(ACTIVITY_COLUMN)
        columns.append([ACTIVITIES[a] if a >= 0 else "" for a in track.activity.tolist()])
    _write_table(path, header, columns)


def read_motion_csv(path: str | Path) -> JointTrack:
    """Read a motion CSV (truth/joints.csv, simulator --motion, evaluation) -> JointTrack.

    A joint is all three coordinates or none (NaN); activity is optional, empty cells unknown (-1); the
    optional sigma columns are checked but not returned (read_joint_sigma reads them).
    """
    table = _read_table(Path(path), MOTION_COLUMNS, (*SIGMA_COLUMNS, ACTIVITY_COLUMN), min_rows=2)
    t = table.times()
    joints = np.stack([table[c] for c in JOINT_COLUMNS], axis=1)
    joints = joints.reshape(-1, N_JOINTS, 3)
    missing = np.isnan(joints)
    partial = missing.any(axis=2) & ~missing.all(axis=2)
    if partial.any():
        i, j = np.argwhere(partial)[0]
        names = ", ".join(f"{JOINTS[j]}_{a}" for a in "xyz")
        raise table.error(f"{JOINTS[j]} has some but not all of {names}; expected all three or none", int(i))
    _joint_sigma(table)
    activity = np.full(len(table), -1, dtype=np.int8)
    if ACTIVITY_COLUMN in table.columns:
        activity[:] = table[ACTIVITY_COLUMN]
    return JointTrack(t_s=t, joints_world_m=joints, activity=activity)


def _joint_sigma(table: _Table) -> np.ndarray | None:
    present = [c in table.columns for c in SIGMA_COLUMNS]
    if not any(present):
        return None
    if not all(present):
        missing = ", ".join(c for c, p in zip(SIGMA_COLUMNS, present) if not p)
        raise table.error(f"has some sigma columns but not {missing}; expected all seven or none")
    sigma = np.stack([table[c] for c in SIGMA_COLUMNS], axis=1)
    if (sigma < 0).any():
        i, j = np.argwhere(sigma < 0)[0]
        raise table.error(f"{SIGMA_COLUMNS[j]} is negative; expected a sigma in metres", int(i))
    return sigma


def read_joint_sigma(path: str | Path) -> np.ndarray | None:
    """The {joint}_sigma_m columns of a motion CSV as (K, 7) metres (NaN where empty), or None without them."""
    return _joint_sigma(_read_table(Path(path), MOTION_COLUMNS, (*SIGMA_COLUMNS, ACTIVITY_COLUMN), min_rows=2))


def write_contacts_csv(path: str | Path, contacts: Contacts) -> None:
    """Write truth/contacts.csv: t_s and a 0/1 flag per foot."""
    flags = np.asarray(contacts.contact, dtype=bool).reshape(len(contacts.t_s), len(FEET))
    columns = [_format(contacts.t_s, TIME_FORMAT), *([str(int(v)) for v in foot] for foot in flags.T)]
    _write_table(path, CONTACT_COLUMNS, columns)


def read_contacts_csv(path: str | Path) -> Contacts:
    """Read truth/contacts.csv -> Contacts (flags must be 0 or 1)."""
    table = _read_table(Path(path), CONTACT_COLUMNS)
    flags = np.stack([table[c] == 1 for c in CONTACT_COLUMNS[1:]], axis=1)
    return Contacts(t_s=table.times(), contact=flags)


def write_events_csv(path: str | Path, events: GaitEvents) -> None:
    """Write truth/events.csv: t_s, foot (r|l), event (heel_strike|toe_off), in time order."""
    _write_table(path, EVENT_COLUMNS, [_format(events.t_s, TIME_FORMAT), [str(f) for f in events.foot],
                                       [str(k) for k in events.kind]])


def read_events_csv(path: str | Path) -> GaitEvents:
    """Read truth/events.csv -> GaitEvents (may be empty; times non-decreasing)."""
    table = _read_table(Path(path), EVENT_COLUMNS, min_rows=0)
    foot, kind = np.asarray(FEET)[table["foot"]], np.asarray(GAIT_EVENT_KINDS)[table["event"]]
    return GaitEvents(t_s=table.times(strict=False), foot=foot, kind=kind)


# --------------------------------------------------------------------------------------------------
# the whole folder


def _load_depth(root: Path, meta: RecordingMeta) -> tuple[np.ndarray, np.ndarray, tuple[Path, ...]]:
    frames_path = root / FRAMES_FILE
    if not frames_path.exists():
        camera = next((root / name for name in CAMERA_FILES if (root / name).is_file()), None)
        if camera is not None:
            raise RecordingError(camera, "the camera frames are in this file: open the folder with "
                                         "pipeline.sources.open_recording, as every koopgait command does")
        raise RecordingError(frames_path, f"missing; expected {FRAMES_FILE} (index,t_s) with depth/NNNNNN.png, "
                                          f"or a {' or '.join(CAMERA_FILES)}")
    index, t_s = read_frames_csv(frames_path)
    files = tuple(frames_path.parent / depth_png_name(i) for i in index)
    absent = next((f for f in files if not f.exists()), None)
    if absent is not None:
        raise RecordingError(frames_path, f"{len(files)} frames listed but depth/{absent.name} is missing")
    read_depth_png(files[0], meta.depth_intrinsics)  # units and size; the rest are read on demand
    return index, t_s, files


def _load_keypoints(root: Path, index: np.ndarray, t_s: np.ndarray, frames_name: str
                    ) -> tuple[Keypoints2D | None, tuple[np.ndarray, ...] | None]:
    """The keypoints (most confident person per frame) and every frame's raw people, if OpenPose JSON."""
    folder, table = root / KEYPOINTS_DIR, root / KEYPOINTS_CSV
    if folder.is_dir() and table.exists():
        raise RecordingError(root, f"both {KEYPOINTS_DIR}/ and {KEYPOINTS_CSV} are present; keep one")
    if table.exists():
        return _keypoints_from_csv(table, index, t_s, frames_name), None
    if not folder.is_dir():
        return None, None
    people = []
    for i in index:
        path = folder / keypoints_json_name(int(i))
        if not path.exists():
            raise RecordingError(folder, f"{frames_name} lists {len(index)} frames but "
                                         f"{KEYPOINTS_DIR}/{path.name} is missing")
        people.append(read_openpose_json(path))
    return keypoints_of_people(t_s, people), tuple(people)


def _keypoints_from_csv(path: Path, index: np.ndarray, t_s: np.ndarray, frames_name: str) -> Keypoints2D:
    csv_index, keypoints = read_keypoints_csv(path)
    if not np.array_equal(csv_index, index):
        extra = np.setdiff1d(csv_index, index)
        lacking = np.setdiff1d(index, csv_index)
        found = (f"frame {extra[0]} is not in {frames_name}" if len(extra)
                 else f"no row for frame {lacking[0]}" if len(lacking) else "frames in a different order")
        raise RecordingError(path, f"{found}; expected one row per frame of {frames_name}")
    off = np.abs(keypoints.t_s - t_s) > KEYPOINT_TIME_TOLERANCE_S
    if off.any():
        k = int(np.argmax(off))
        raise RecordingError(path, f"frame {index[k]}: t_s {keypoints.t_s[k]:.6f} differs from {frames_name} "
                                   f"({t_s[k]:.6f})")
    return Keypoints2D(t_s=t_s, uv_px=keypoints.uv_px, confidence=keypoints.confidence)


def _load_imu(root: Path, meta: RecordingMeta, from_camera: tuple[ImuStream, ...] | None = None,
              camera_name: str = "") -> tuple[ImuStream, ...]:
    """The IMU streams of the sensors recording.yaml lists: from imu.csv, or from the camera file's topics."""
    path = root / IMU_FILE
    listed = [p.sensor for p in meta.imus]
    if from_camera is not None:
        if path.exists():
            raise RecordingError(root, f"both {IMU_FILE} and IMU topics in {camera_name}; keep one")
        source, streams = root / camera_name, from_camera
    elif not path.exists():
        if listed:
            raise RecordingError(path, f"recording.yaml lists IMUs {','.join(listed)} but imu.csv is missing")
        return ()
    else:
        source, streams = path, read_imu_csv(path)
    found = [s.sensor for s in streams]
    absent = [s for s in listed if s not in found]
    if absent:
        raise RecordingError(source, f"no samples for {', '.join(absent)}, listed in recording.yaml; "
                                     f"found {', '.join(found) or 'no sensors'}")
    unlisted = [s for s in found if s not in listed]
    if unlisted:
        log.warning("%s: ignoring %s, not listed under imus in recording.yaml", source, ", ".join(unlisted))
    return tuple(s for s in streams if s.sensor in listed)


def _load_truth(root: Path) -> Truth | None:
    joints, contacts, events = (root / JOINTS_FILE, root / CONTACTS_FILE, root / EVENTS_FILE)
    if not joints.exists():
        other = next((p for p in (contacts, events) if p.exists()), None)
        if other is not None:
            raise RecordingError(joints, f"missing, but {other.relative_to(root)} is present; ground truth "
                                         f"needs {JOINTS_FILE}")
        return None
    return Truth(joints=read_motion_csv(joints),
                 contacts=read_contacts_csv(contacts) if contacts.exists() else None,
                 events=read_events_csv(events) if events.exists() else None)


def load_recording(path: str | Path, camera: DepthSource | None = None,
                   camera_imu: tuple[ImuStream, ...] | None = None) -> Recording:
    """Validate a recording folder and load it (depth frames stay on disk; the first is checked).

    `camera`: frames decoded from the folder's camera.db3 / camera.bag (see pipeline.sources), which take
    the place of depth/; frame i is the camera file's i-th depth frame. `camera_imu`: IMU streams from
    the camera file (a ROS bag's topics), which take the place of imu.csv.
    """
    root = Path(path)
    if not root.is_dir():
        raise RecordingError(root, f"not a folder; expected a recording folder with {META_FILE}")
    meta = read_meta(root / META_FILE)
    if camera is None:
        index, t_s, files = _load_depth(root, meta)
        frames_name = FRAMES_FILE
    else:
        meta = _with_camera_intrinsics(root / META_FILE, meta, camera)
        index, t_s, files = np.arange(camera.n_frames), camera.depth_t_s, ()
        frames_name = camera.source.name
    keypoints, people = _load_keypoints(root, index, t_s, frames_name)
    recording = Recording(path=root, meta=meta, depth_t_s=t_s, depth_files=files, keypoints=keypoints,
                          imu=_load_imu(root, meta, camera_imu, frames_name), truth=_load_truth(root),
                          keypoint_people=people, camera=camera)
    log.info("loaded %s: %d frames, %d IMUs, keypoints %s, truth %s", root, recording.n_frames,
             len(recording.imu), "yes" if recording.keypoints else "no", "yes" if recording.truth else "no")
    return recording


def _with_camera_intrinsics(meta_path: Path, meta: RecordingMeta, camera: DepthSource) -> RecordingMeta:
    """recording.yaml's meta with the camera file's intrinsics, colour-to-depth extrinsics and depth units
    (recording.yaml's intrinsics, where given, must agree)."""
    height, width = camera.depth_m(0).shape if camera.n_frames else (0, 0)
    actual = camera.intrinsics or dataclasses.replace(meta.depth_intrinsics, width_px=width, height_px=height)
    _check_intrinsics(meta_path, "depth_intrinsics", meta.depth_intrinsics, camera.source, actual)
    if meta.color_intrinsics is not None and camera.color_intrinsics is not None:
        _check_intrinsics(meta_path, "color_intrinsics", meta.color_intrinsics, camera.source,
                          camera.color_intrinsics)
    updates = {"depth_intrinsics": actual}
    if camera.color_intrinsics is not None:
        updates["color_intrinsics"] = camera.color_intrinsics
    if camera.color_to_depth is not None:
        updates["color_to_depth"] = camera.color_to_depth
    if camera.stores_counts:  # the camera's depth units replace recording.yaml's PNG scale
        updates["depth_scale_m"] = camera.depth_scale_m
    return dataclasses.replace(meta, **updates)


def _check_intrinsics(meta_path: Path, key: str, stated: CameraIntrinsics, camera_path: Path,
                      actual: CameraIntrinsics) -> None:
    same_size = (stated.width_px, stated.height_px) == (actual.width_px, actual.height_px)
    close = all(abs(getattr(stated, f) - getattr(actual, f)) <= INTRINSICS_TOLERANCE_PX
                for f in ("fx_px", "fy_px", "cx_px", "cy_px"))
    if not (same_size and close):
        def text(c):
            return (f"{c.width_px}x{c.height_px}, fx {c.fx_px:.3f}, fy {c.fy_px:.3f}, cx {c.cx_px:.3f}, "
                    f"cy {c.cy_px:.3f}")
        raise RecordingError(meta_path, f"{key} ({text(stated)}) differ from {camera_path.name}'s "
                                        f"({text(actual)}); copy the camera's values into recording.yaml")


class RecordingWriter:
    """Write a recording folder atomically.

    Everything goes into a temporary sibling folder (`.{name}.partial-...`), which is loaded back with
    `load_recording` and renamed to `out_dir` only on success; on an exception it is removed, so a crash
    leaves no half-written recording. An existing non-empty `out_dir` is refused unless `overwrite`,
    and then replaced only at the final rename. Use it as a context manager:

        with RecordingWriter(out) as writer:
            writer.write_meta(meta)
            for i, t in enumerate(t_s):
                writer.add_frame(i, t, depth_counts[i], people[i])
            writer.write_imu(streams)
    """

    def __init__(self, out_dir: str | Path, overwrite: bool = False):
        self.out_dir = Path(out_dir)
        self.overwrite = overwrite
        check_output_folder(self.out_dir, overwrite)
        self.out_dir.parent.mkdir(parents=True, exist_ok=True)
        self._tmp = temporary_sibling(self.out_dir, "partial")
        (self._tmp / "depth").mkdir(parents=True)
        self._index: list[int] = []
        self._t_s: list[float] = []
        self._open = True

    def _path(self, relpath: str | Path) -> Path:
        if not self._open:
            raise ValueError(f"RecordingWriter for {self.out_dir} is closed")
        relpath = Path(relpath)
        if relpath.is_absolute() or ".." in relpath.parts:
            raise ValueError(f"RecordingWriter: {relpath} must be a relative path inside the recording")
        path = self._tmp / relpath
        path.parent.mkdir(parents=True, exist_ok=True)
        return path

    def __enter__(self) -> RecordingWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is not None:
            self.abort()
        elif self._open:
            self.close()

    def write_meta(self, meta: RecordingMeta) -> None:
        write_meta(self._path(META_FILE), meta)

    def add_frame(self, index: int, t_s: float, depth_counts: np.ndarray | None = None,
                  people: Sequence[np.ndarray] | None = None) -> None:
        """Add camera frame `index` at `t_s`: its depth PNG and/or OpenPose JSON (people may be empty)."""
        index, t_s = int(index), float(t_s)
        if index < 0 or not math.isfinite(t_s):
            raise ValueError(f"add_frame: index {index} and t_s {t_s}; expected index >= 0 and a finite time")
        if self._index and (index <= self._index[-1] or t_s <= self._t_s[-1]):
            raise ValueError(f"add_frame: frame {index} at {t_s} s after frame {self._index[-1]} at "
                             f"{self._t_s[-1]} s; frames must be added with increasing index and t_s")
        if depth_counts is not None:
            write_depth_png(self._path(f"depth/{depth_png_name(index)}"), depth_counts)
        if people is not None:
            write_openpose_json(self._path(f"{KEYPOINTS_DIR}/{keypoints_json_name(index)}"), people)
        self._index.append(index)
        self._t_s.append(t_s)

    def write_imu(self, streams: Sequence[ImuStream]) -> None:
        write_imu_csv(self._path(IMU_FILE), streams)

    def write_truth(self, truth: Truth) -> None:
        write_motion_csv(self._path(JOINTS_FILE), truth.joints)
        if truth.contacts is not None:
            write_contacts_csv(self._path(CONTACTS_FILE), truth.contacts)
        if truth.events is not None:
            write_events_csv(self._path(EVENTS_FILE), truth.events)

    def write_file(self, relpath: str | Path, text: str) -> None:
        """Write an extra text file (e.g. truth/imu.yaml) at `relpath` inside the recording."""
        self._path(relpath).write_text(text, encoding="utf-8")

    def close(self) -> None:
        """Write depth/frames.csv, check the folder loads, and rename it into place."""
        try:
            write_frames_csv(self._path(FRAMES_FILE), np.asarray(self._index), np.asarray(self._t_s))
            self._validate()
            replace_folder(self._tmp, self.out_dir, self.overwrite, "simulate")
        except BaseException:
            self.abort()
            raise
        self._open = False
        log.info("wrote recording %s (%d frames)", self.out_dir, len(self._index))

    def abort(self) -> None:
        """Discard everything written so far."""
        shutil.rmtree(self._tmp, ignore_errors=True)
        self._open = False

    def _validate(self) -> None:
        try:
            load_recording(self._tmp)
        except RecordingError as exc:
            try:
                where = self.out_dir / exc.path.relative_to(self._tmp)
            except (AttributeError, ValueError):
                where = exc.path
            raise RecordingError(where, f"{exc.problem} (recording not written)") from None
