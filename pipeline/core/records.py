"""Frozen records passed between stages. Units and frames are in the field names; shapes in docstrings.

Arrays inside records are made read-only, so a stage cannot mutate what it was given.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Protocol

import numpy as np

ACTIVITIES = ("walking", "standing", "sitting", "standing_up", "sitting_down")
"""Activity names; an activity code is the index in this tuple, -1 where unknown."""
TESTS = ("10mwt", "tug", "5xsts", "gait4m", "fga", "free")
IMU_SENSORS = ("r_thigh", "r_shank", "l_thigh", "l_shank")
SENSOR_LINK = {"r_thigh": 1, "r_shank": 2, "l_thigh": 4, "l_shank": 5}
"""Link index (pipeline.core.skeleton.LINKS) each IMU is strapped to."""
FEET = ("r", "l")
GRAVITY_M_S2 = 9.81
ACC_G_UNITS_RANGE = (0.5, 2.0)
"""A median |acc| in this range means the accelerometer is in g, not m/s^2."""
ACC_PLAUSIBLE_RANGE_M_S2 = (4.0, 20.0)
"""Median |acc| of a body-worn IMU with gravity included lies inside this."""
GYRO_MAX_RAD_S = 35.0
"""2000 deg/s, the full scale of common MEMS gyros: a p99 above it means deg/s."""
GYRO_DEG_S_MAX = 1e4
"""No gyro reads beyond this many deg/s: a p99 above it is neither rad/s nor deg/s."""
GAIT_EVENT_KINDS = ("heel_strike", "toe_off")
DEPTH_LOOKAHEAD_FRAMES = 4
"""Depth frames Recording.depth_frames reads ahead of the caller (1.6 MB each at 848 x 480)."""


def _freeze(record) -> None:
    for f in fields(record):
        value = getattr(record, f.name)
        if isinstance(value, np.ndarray):
            value.flags.writeable = False


class _Frozen:
    def __post_init__(self):
        _freeze(self)


DISTORTION_MODELS = ("none", "brown_conrady", "modified_brown_conrady", "inverse_brown_conrady")
"""Lens models librealsense reports for D400 streams (rs2_distortion), coefficients [k1, k2, p1, p2, k3]."""


@dataclass(frozen=True)
class CameraIntrinsics(_Frozen):
    """Intrinsics of one image stream (pixels), with librealsense's lens distortion models.

    brown_conrady maps an undistorted normalised point (x, y) to its image point with radial (k1, k2, k3)
    and tangential (p1, p2) terms; modified_ and inverse_brown_conrady (what D400 colour streams report)
    apply the tangential terms to the radially distorted point, as librealsense projects them. Pixels back
    to rays invert that mapping numerically.
    """

    width_px: int
    height_px: int
    fx_px: float
    fy_px: float
    cx_px: float
    cy_px: float
    distortion: str = "none"
    coeffs: tuple[float, float, float, float, float] = (0.0, 0.0, 0.0, 0.0, 0.0)
    """[k1, k2, p1, p2, k3] of `distortion` (ignored for "none")."""

    @property
    def distorted(self) -> bool:
        return self.distortion != "none" and any(c != 0.0 for c in self.coeffs)

    @property
    def matrix(self) -> np.ndarray:
        """The 3x3 camera matrix K."""
        return np.array([[self.fx_px, 0.0, self.cx_px], [0.0, self.fy_px, self.cy_px], [0.0, 0.0, 1.0]])

    def distort(self, xy: np.ndarray) -> np.ndarray:
        """Normalised image points (..., 2) of undistorted normalised points (..., 2)."""
        xy = np.asarray(xy, dtype=float)
        if not self.distorted:
            return xy
        k1, k2, p1, p2, k3 = self.coeffs
        x, y = xy[..., 0], xy[..., 1]
        r2 = x * x + y * y
        f = 1.0 + k1 * r2 + k2 * r2 ** 2 + k3 * r2 ** 3
        if self.distortion != "brown_conrady":
            x, y = x * f, y * f
            f = 1.0
        return np.stack([x * f + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x),
                         y * f + 2.0 * p2 * x * y + p1 * (r2 + 2.0 * y * y)], -1)

    def undistort(self, xy_distorted: np.ndarray, iterations: int = 20) -> np.ndarray:
        """Undistorted normalised points (..., 2) of normalised image points (..., 2) (fixed-point inverse of
        `distort`, to well below 1e-6 for the coefficients of real lenses)."""
        target = np.asarray(xy_distorted, dtype=float)
        if not self.distorted:
            return target
        xy = target.copy()
        for _ in range(iterations):
            xy = xy + (target - self.distort(xy))
        return xy

    def project(self, p_camera_m: np.ndarray) -> np.ndarray:
        """Pixel coordinates (..., 2) of points in the optical frame (..., 3) (x right, y down, z forward)."""
        p = np.asarray(p_camera_m, dtype=float)
        xy = self.distort(p[..., :2] / p[..., 2:3])
        return np.stack([self.fx_px * xy[..., 0] + self.cx_px, self.fy_px * xy[..., 1] + self.cy_px], -1)

    def back_project(self, uv_px: np.ndarray, depth_m: np.ndarray) -> np.ndarray:
        """Points in the optical frame (..., 3) from pixels (..., 2) and depth along the optical axis (...)."""
        uv = np.asarray(uv_px, dtype=float)
        z = np.asarray(depth_m, dtype=float)
        xy = self.undistort(np.stack([(uv[..., 0] - self.cx_px) / self.fx_px,
                                      (uv[..., 1] - self.cy_px) / self.fy_px], -1))
        return np.stack([xy[..., 0] * z, xy[..., 1] * z, z], -1)


@dataclass(frozen=True)
class Extrinsics(_Frozen):
    """Rigid transform between two cameras' optical frames: p_to = R p_from + t_m."""

    R: np.ndarray
    """(3, 3) rotation."""
    t_m: np.ndarray
    """(3,) translation in metres."""

    def apply(self, p_m: np.ndarray) -> np.ndarray:
        """Points (..., 3) of the `from` frame in the `to` frame."""
        return np.asarray(p_m, dtype=float) @ self.R.T + self.t_m


@dataclass(frozen=True)
class CameraPose(_Frozen):
    """Rigid camera-to-world transform: p_world = R_world_camera p_camera + t_world_camera_m."""

    R_world_camera: np.ndarray
    """(3, 3) rotation, camera optical frame (x right, y down, z forward) to world (z up)."""
    t_world_camera_m: np.ndarray
    """(3,) camera centre in the world frame."""

    def to_camera(self, p_world_m: np.ndarray) -> np.ndarray:
        """World points (..., 3) in the camera optical frame (..., 3)."""
        return (np.asarray(p_world_m, dtype=float) - self.t_world_camera_m) @ self.R_world_camera

    def to_world(self, p_camera_m: np.ndarray) -> np.ndarray:
        """Camera points (..., 3) in the world frame (..., 3)."""
        return np.asarray(p_camera_m, dtype=float) @ self.R_world_camera.T + self.t_world_camera_m

    @property
    def matrix(self) -> np.ndarray:
        """The 4x4 homogeneous camera-to-world matrix."""
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = self.R_world_camera, self.t_world_camera_m
        return T


@dataclass(frozen=True)
class ImuPlacement(_Frozen):
    """Where an IMU is strapped, and (when known) how it is rotated relative to its link."""

    sensor: str
    link: int
    R_link_sensor: np.ndarray | None = None
    """(3, 3) sensor-to-link rotation; None when unknown (fusion calibrates it from the recording)."""


@dataclass(frozen=True)
class ImuStream(_Frozen):
    """One IMU's samples in its own frame and on its own clock."""

    sensor: str
    t_s: np.ndarray
    """(N,) sample times, strictly increasing."""
    gyro_rad_s: np.ndarray
    """(N, 3) angular rate."""
    acc_m_s2: np.ndarray
    """(N, 3) specific force, gravity included (reads +9.81 up when at rest)."""


def frame_steps(t_s: np.ndarray) -> np.ndarray:
    """(F-1,) int: each interval between consecutive frames (F,) in frame periods (the median interval),
    rounded, at least 1: 1 where the camera's clock ticked once, n where n - 1 frames were dropped (a
    timestamp's jitter does not count)."""
    dt = np.diff(np.asarray(t_s, dtype=float))
    if len(dt) == 0:
        return np.zeros(0, int)
    return np.maximum(1, np.rint(dt / np.median(dt))).astype(int)


# --- runs of equal values in label and flag sequences: activity codes, contact flags, turn masks ---


def runs(values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """[start, stop) of each run of equal values of a 1-D sequence, in order (none for an empty one)."""
    values = np.asarray(values)
    if len(values) == 0:
        return np.zeros(0, int), np.zeros(0, int)
    change = np.flatnonzero(values[1:] != values[:-1]) + 1
    return np.r_[0, change], np.r_[change, len(values)]


def true_runs(mask: np.ndarray) -> np.ndarray:
    """(R, 2) [start, stop) of the runs of True in a bool vector."""
    starts, stops = runs(mask)
    on = np.asarray(mask, bool)[starts]
    return np.stack([starts[on], stops[on]], axis=1)


def merge_short_runs(flags: np.ndarray, length: Callable[[np.ndarray, np.ndarray], np.ndarray],
                     minimum: float) -> np.ndarray:
    """Flags (bool) with each inner run whose length(starts, stops) is under `minimum` flipped into its
    neighbours, the shortest first (a flip joins three runs into one), until none is left. The two end
    runs stay: they may go on past the sequence."""
    flags = np.array(flags, bool)
    while True:
        starts, stops = runs(flags)
        if len(starts) <= 2:
            return flags
        inner = length(starts[1:-1], stops[1:-1])
        k = int(np.argmin(inner))
        if inner[k] >= minimum:
            return flags
        flags[starts[k + 1]:stops[k + 1]] = ~flags[starts[k + 1]]


def imu_units_problem(sensor: str, gyro_rad_s: np.ndarray, acc_m_s2: np.ndarray) -> str | None:
    """What is wrong with an IMU's units (g for m/s^2, deg/s for rad/s, no gravity), or None.

    Every IMU reader calls this one check on finite samples (N, 3), so the limits and words agree.
    """
    with np.errstate(over="ignore"):  # a finite 1e200 has an infinite norm; the order statistics below hold it
        acc = float(np.median(np.linalg.norm(acc_m_s2, axis=-1)))
        gyro = float(np.percentile(np.linalg.norm(gyro_rad_s, axis=-1), 99, method="higher"))
    if ACC_G_UNITS_RANGE[0] <= acc <= ACC_G_UNITS_RANGE[1]:
        return f"{sensor}: acc magnitude median {acc:.2f} looks like g units, expected m/s^2"
    if not ACC_PLAUSIBLE_RANGE_M_S2[0] <= acc <= ACC_PLAUSIBLE_RANGE_M_S2[1]:
        return (f"{sensor}: acc magnitude median {acc:.3g} m/s^2 is far from gravity ({GRAVITY_M_S2}); "
                f"expected specific force with gravity included, in m/s^2")
    if gyro > GYRO_DEG_S_MAX:
        return f"{sensor}: gyro magnitude p99 {gyro:.3g} is beyond any gyroscope's range, in rad/s or deg/s"
    if gyro > GYRO_MAX_RAD_S:
        return f"{sensor}: gyro magnitude p99 {gyro:.0f} looks like deg/s, expected rad/s"
    return None


@dataclass(frozen=True)
class JointTrack(_Frozen):
    """Joint trajectories in the motion CSV format (DESIGN.md): world frame, z up, metres."""

    t_s: np.ndarray
    """(T,) strictly increasing."""
    joints_world_m: np.ndarray
    """(T, 7, 3); NaN where missing."""
    activity: np.ndarray
    """(T,) int8 activity codes (index into ACTIVITIES), -1 where unknown."""

    @property
    def has_activity(self) -> bool:
        return bool(np.any(self.activity >= 0))


@dataclass(frozen=True)
class Contacts(_Frozen):
    """Foot contact flags."""

    t_s: np.ndarray
    """(T,)"""
    contact: np.ndarray
    """(T, 2) bool: right, left foot on the floor."""


@dataclass(frozen=True)
class GaitEvents(_Frozen):
    """Heel strikes and toe-offs, in time order."""

    t_s: np.ndarray
    """(E,)"""
    foot: np.ndarray
    """(E,) 'r' or 'l'."""
    kind: np.ndarray
    """(E,) 'heel_strike' or 'toe_off'."""


@dataclass(frozen=True)
class Truth:
    """Ground truth shipped with a recording (simulated, or mocap)."""

    joints: JointTrack
    contacts: Contacts | None = None
    events: GaitEvents | None = None


@dataclass(frozen=True)
class Keypoints2D(_Frozen):
    """2-D keypoints of the tracked person mapped to the 7 joints, in the depth image's pixels."""

    t_s: np.ndarray
    """(F,)"""
    uv_px: np.ndarray
    """(F, 7, 2); NaN where the detector missed the joint."""
    confidence: np.ndarray
    """(F, 7) in [0, 1]; 0 where missed."""


@dataclass(frozen=True)
class RecordingMeta(_Frozen):
    """Everything recording.yaml holds."""

    id: str
    test: str
    participant: str
    depth_intrinsics: CameraIntrinsics
    camera_pose: CameraPose | None
    """camera_to_world; None where recording.yaml has none (the perception stage measures it)."""
    imus: tuple[ImuPlacement, ...]
    color_intrinsics: CameraIntrinsics | None = None
    color_to_depth: Extrinsics | None = None
    """Colour optical frame to depth optical frame (a RealSense file's own extrinsics); None = unknown, the
    two taken as sharing their centre and axes."""
    imu_clock_offset_s: float = 0.0
    """t_camera = t_imu + offset, where known (0 when unknown: perception estimates it)."""
    depth_scale_m: float = 0.001
    """Metres per depth PNG count."""
    keypoints_in: str = "depth"
    """Which image the keypoint pixels refer to: 'depth' (aligned) or 'color'."""
    course: dict = field(default_factory=dict)
    """Test geometry in metres (e.g. 10MWT timed zone); informational."""
    version: int = 1


class DepthSource(Protocol):
    """Depth frames from a camera file (perception.readers.DepthFrames) instead of depth/NNNNNN.png."""

    source: Path
    depth_t_s: np.ndarray
    intrinsics: CameraIntrinsics | None
    color_intrinsics: CameraIntrinsics | None
    color_to_depth: Extrinsics | None
    depth_scale_m: float
    stores_counts: bool
    n_frames: int

    def depth_m(self, index: int) -> np.ndarray: ...

    def color_rgb(self, index: int) -> np.ndarray | None: ...


@dataclass(frozen=True)
class Recording(_Frozen):
    """A loaded, validated recording. Depth frames are read on demand, from PNGs or a camera file."""

    path: Path
    meta: RecordingMeta
    depth_t_s: np.ndarray
    """(F,) camera frame times."""
    depth_files: tuple[Path, ...]
    """depth/NNNNNN.png per frame; empty when the frames come from `camera`."""
    keypoints: Keypoints2D | None
    """The most confident person per frame; perception tracks the participant from `keypoint_people`."""
    imu: tuple[ImuStream, ...]
    truth: Truth | None = None
    keypoint_people: tuple[np.ndarray, ...] | None = field(default=None, repr=False, compare=False)
    """Per frame every detected person, (P, K, 3) OpenPose [x, y, c] (K = 25 or 18); None for keypoints.csv."""
    camera: DepthSource | None = field(default=None, repr=False, compare=False)
    """The camera file's frames (camera.db3 / camera.bag), when the recording has no depth/ folder."""

    @property
    def n_frames(self) -> int:
        return len(self.depth_t_s)

    def depth_m(self, index: int, rows: tuple[int, int] | None = None) -> np.ndarray:
        """Depth frame `index` in metres (H, W) float32, 0 where invalid. With `rows` (v0, v1) only those
        rows are needed: the others may read as 0 (a depth PNG is then decoded up to row v1 only)."""
        if self.camera is not None:
            return self.camera.depth_m(index)
        from pipeline.core.depth_png import read_depth_png

        counts = read_depth_png(self.depth_files[index], self.meta.depth_intrinsics, rows)
        if rows is None:
            return counts.astype(np.float32) * np.float32(self.meta.depth_scale_m)
        depth = np.zeros(counts.shape, np.float32)
        depth[rows[0]:rows[1]] = counts[rows[0]:rows[1]] * np.float32(self.meta.depth_scale_m)
        return depth

    def depth_frames(self, indices: Iterable[int] | None = None, lookahead: int = DEPTH_LOOKAHEAD_FRAMES,
                     rows: Sequence[tuple[int, int] | None] | None = None) -> Iterator[np.ndarray]:
        """`depth_m(i)` for each index in order (default: every frame), read up to `lookahead` frames ahead
        in a background thread: PNG decoding releases the GIL, so it runs while the caller works on the
        frames before. The same arrays, and the same error at the same frame, as calling depth_m in a
        loop; lookahead 0 reads in the caller's thread. `rows`: depth_m's rows for each index. Use it in
        a `with contextlib.closing(...)` (or run it to its end), so that frames read ahead are dropped
        at once when the caller stops early."""
        indices = list(range(self.n_frames) if indices is None else indices)
        rows = [None] * len(indices) if rows is None else list(rows)
        if len(rows) != len(indices):
            raise ValueError(f"depth_frames: {len(rows)} row spans for {len(indices)} frames")
        if lookahead <= 0:
            yield from (self.depth_m(i, r) for i, r in zip(indices, rows))
            return
        from collections import deque
        from concurrent.futures import ThreadPoolExecutor

        pending: deque = deque()
        with ThreadPoolExecutor(max_workers=1, thread_name_prefix="depth-frames") as reader:
            try:
                for i, r in zip(indices, rows):
                    pending.append(reader.submit(self.depth_m, i, r))
                    if len(pending) > lookahead:
                        yield pending.popleft().result()
                while pending:
                    yield pending.popleft().result()
            finally:
                for future in pending:
                    future.cancel()

    def color_rgb(self, index: int) -> np.ndarray | None:
        """The color image paired with frame `index` (Hc, Wc, 3) uint8 RGB, where the camera file has one."""
        return None if self.camera is None else self.camera.color_rgb(index)

    def imu_stream(self, sensor: str) -> ImuStream | None:
        return next((s for s in self.imu if s.sensor == sensor), None)
