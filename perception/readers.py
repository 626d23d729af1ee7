"""Readers for the camera and IMU files a user brings (DESIGN.md "The recording").

    read_realsense(path)        RealSense recording: .bag (as older librealsense writes, e.g. 2.55) or .db3
                                (as 2.59 writes), through pyrealsense2 playback and, optionally, its
                                post-processing filters
    read_ros_bag(path, topics)  ROS1 bag (.bag) or ROS2 bag file (.db3, sqlite3 storage) with
                                sensor_msgs/Image depth (16UC1 mm or 32FC1 m), optional
                                sensor_msgs/CameraInfo, one sensor_msgs/Imu topic per leg IMU and an optional
                                colour or infrared image topic (keypoints are detected on it), via rosbags

Every reader validates at the boundary and fails with one `RecordingError` naming the file and the problem.
Camera files are decoded once, front to back, when opened (a truncated or wrong file fails then, not half
way through a stage); the depth frames go to a disk cache in a temporary folder, so `depth_m(i)` is random
access and the result of a stateful filter (temporal) does not depend on the order frames are asked for.
The cache holds (F, H, W) uint16 counts (float32 metres for 32FC1), 0.8 MB per 848x480 frame, about 1.5 GB
per minute at 30 Hz, under `cache_dir` (default: the system's temporary folder); it is removed when the
`DepthFrames` is closed or garbage-collected.
"""

from __future__ import annotations

import logging
import math
import re
import shutil
import tempfile
import weakref
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pipeline.core.errors import (CameraLostError, ConfigError, InputError, MissingExtraError, RecordingError,
                                  regular_file)
from pipeline.core.records import (
    DISTORTION_MODELS,
    IMU_SENSORS,
    CameraIntrinsics,
    Extrinsics,
    ImuStream,
    imu_units_problem,
)

log = logging.getLogger(__name__)

REALSENSE_SUFFIXES = (".bag", ".db3")
REALSENSE_INSTALL = ("pip install pyrealsense2 (its wheels are for x86-64 Linux and Windows; elsewhere build "
                     "librealsense with its Python bindings)")
"""How to get pyrealsense2, which koopgait installs only where its wheels exist (setup.cfg)."""
ROS_DEPTH_ENCODINGS = {"16UC1": ("u2", 0.001), "32FC1": ("f4", 1.0)}
"""sensor_msgs/Image depth encoding -> (numpy kind, metres per value); REP 118: 16UC1 in mm, 32FC1 in m."""
REALSENSE_DEPTH_TOPIC = re.compile(r"^/device_\d+/sensor_\d+/Depth_\d+/image/data(/\w+)?$")
REALSENSE_COLOR_TOPIC = re.compile(r"^/device_\d+/sensor_\d+/Color_\d+/image/data(/\w+)?$")
REALSENSE_INFRARED_TOPIC = re.compile(r"^/device_\d+/sensor_\d+/Infrared_1/image/data(/\w+)?$")
"""Topics librealsense writes the depth, color and left infrared frames of a recording to (.bag and .db3)."""
IMAGE_STREAMS = ("none", "color", "infrared", "auto")
"""Which image stream a RealSense recording is read with (RealSenseOptions.image)."""
INFRARED_INDEX = 1
"""The left infrared imager of a D400: the depth image's own viewpoint (registered to depth by design)."""
IMAGE_CHANNELS = {"rgb8": (3, False), "bgr8": (3, True), "rgba8": (4, False), "bgra8": (4, True), "y8": (1, False)}
"""librealsense image format -> (channels, stored as BGR)."""
ROS_IMAGE_ENCODINGS = {"rgb8": (3, False), "bgr8": (3, True), "rgba8": (4, False), "bgra8": (4, True),
                       "mono8": (1, False)}
"""sensor_msgs/Image encoding of an image to detect keypoints on -> (channels, stored as BGR)."""
ROS_IMAGE_TYPES = ("sensor_msgs/msg/Image", "sensor_msgs/msg/CompressedImage")
ROS_LENS_MODELS = {"plumb_bob": 5, "rational_polynomial": 8}
"""CameraInfo distortion_model -> its number of D coefficients; both read as brown_conrady [k1, k2, p1, p2,
k3] (rational_polynomial only with k4 = k5 = k6 = 0)."""
STALL_LIMIT = 3
"""A playback that has not stopped but gives no frame for STALL_LIMIT x frame_timeout_s has stalled."""


# --------------------------------------------------------------------------------------------------
# configuration


@dataclass(frozen=True)
class DepthFilter:
    """One librealsense post-processing filter, applied to every depth frame in playback order.

    name is one of FILTER_NAMES (decimation shrinks the image and pads it with invalid pixels to a
    multiple of 4 px; the intrinsics follow); options are (librealsense option name, value) pairs, e.g.
    DepthFilter("spatial", (("filter_magnitude", 2), ("filter_smooth_alpha", 0.5))). librealsense's own
    recommended order is decimation, threshold, depth_to_disparity, spatial, temporal, disparity_to_depth,
    hole_filling.
    """

    name: str
    options: tuple[tuple[str, float], ...] = ()


FILTER_NAMES = ("decimation", "threshold", "depth_to_disparity", "spatial", "temporal", "disparity_to_depth",
                "hole_filling")


@dataclass(frozen=True)
class RealSenseOptions:
    """How to play a RealSense recording."""

    filters: tuple[DepthFilter, ...] = ()
    """Post-processing chain, applied in order; empty = the depth exactly as recorded."""
    image: str = "none"
    """Also decode an image stream, paired with each depth frame by timestamp: "color", "infrared" (the left
    imager, y8, shown as grey RGB), "auto" (color where the file has it, else the left infrared), "none"."""
    frame_timeout_s: float = 2.0
    """Time without a frame after which a playback that has not stopped counts one timeout (of STALL_LIMIT)."""


@dataclass(frozen=True)
class ImuTopics:
    """sensor_msgs/Imu topic of each leg IMU in a ROS bag; None = that sensor is not in the bag."""

    r_thigh: str | None = None
    r_shank: str | None = None
    l_thigh: str | None = None
    l_shank: str | None = None

    def items(self) -> tuple[tuple[str, str], ...]:
        """(sensor, topic) pairs of the configured sensors, in records.IMU_SENSORS order."""
        return tuple((s, getattr(self, s)) for s in IMU_SENSORS if getattr(self, s) is not None)


@dataclass(frozen=True)
class RosTopics:
    """Topic names of a rig that records to a ROS1 or ROS2 bag."""

    depth: str
    """sensor_msgs/Image, encoding 16UC1 (millimetres) or 32FC1 (metres); 0 or NaN = invalid."""
    camera_info: str | None = None
    """sensor_msgs/CameraInfo of the depth image; None = intrinsics come from recording.yaml."""
    imu: ImuTopics = field(default_factory=ImuTopics)
    image: str | None = None
    """sensor_msgs/Image (ROS_IMAGE_ENCODINGS) or sensor_msgs/CompressedImage to detect keypoints on; None =
    none read."""
    image_camera_info: str | None = None
    """sensor_msgs/CameraInfo of the image; None = recording.yaml's color_intrinsics (the depth image's for an
    image of its size with identity `image_to_depth`)."""
    image_to_depth: Extrinsics | None = None
    """The image's optical frame to the depth one; None = recording.yaml's color_to_depth."""


# --------------------------------------------------------------------------------------------------
# decoded frames


class _CacheWriter:
    """Appends same-shaped images to one raw file; `finish` maps them back as a read-only (N, ...) array."""

    def __init__(self, path: Path):
        self.path = path
        self._file = open(path, "wb")
        self.shape: tuple[int, ...] | None = None
        self.dtype: np.dtype | None = None
        self.count = 0

    def append(self, image: np.ndarray) -> None:
        if self.shape is None:
            self.shape, self.dtype = image.shape, image.dtype
        elif image.shape != self.shape or image.dtype != self.dtype:
            raise ValueError(f"frame {self.count} is {image.dtype} {image.shape}; earlier frames are "
                             f"{self.dtype} {self.shape}")
        self._file.write(np.ascontiguousarray(image).tobytes())
        self.count += 1

    def finish(self) -> np.ndarray | None:
        self._file.close()
        if self.count == 0:
            return None
        return np.memmap(self.path, dtype=self.dtype, mode="r", shape=(self.count, *self.shape))

    def close(self) -> None:
        self._file.close()


class DepthFrames:
    """The depth (and optional color) frames of one camera file, decoded into a disk cache.

    Offers what the folder `Recording` offers for depth: `n_frames`, `depth_t_s`, `intrinsics` and
    `depth_m(i)`; iterating yields `depth_m(i)` in order. Use it as a context manager, or call `close`,
    to remove the cache at once (it is also removed when the object is garbage-collected).
    """

    def __init__(self, source: Path, cache_dir: Path, t_s: np.ndarray, frame_number: np.ndarray,
                 values: np.ndarray, depth_scale_m: float, intrinsics: CameraIntrinsics | None,
                 color: np.ndarray | None = None, color_index: np.ndarray | None = None,
                 color_intrinsics: CameraIntrinsics | None = None, color_to_depth: Extrinsics | None = None,
                 image_stream: str | None = None):
        self.source = source
        self.depth_t_s = np.asarray(t_s, dtype=float)
        """(F,) frame times in seconds, on the camera's clock, strictly increasing."""
        self.frame_number = np.asarray(frame_number, dtype=np.int64)
        """(F,) the camera's own frame counter (RealSense) or header.seq (ROS); informational."""
        self.depth_scale_m = float(depth_scale_m)
        """Metres per stored value (RealSense depth units; 0.001 for 16UC1; 1 for 32FC1)."""
        self.intrinsics = intrinsics
        """Of the depth image as delivered (after filters); None where the file holds none."""
        self.color_intrinsics = color_intrinsics
        """Of the image stream (color, or the left infrared), with its lens model; None without one."""
        self.color_to_depth = color_to_depth
        """The image stream's optical frame to the depth one, from the file; None where it holds none."""
        self.image_stream = image_stream
        """"color" or "infrared": which stream `color_rgb` gives; None without one."""
        for array in (self.depth_t_s, self.frame_number):
            array.flags.writeable = False
        self._values = values
        self._color = color
        self._color_index = color_index
        self._cache_dir = cache_dir
        self._finalizer = weakref.finalize(self, shutil.rmtree, str(cache_dir), True)

    @property
    def n_frames(self) -> int:
        return len(self.depth_t_s)

    @property
    def shape(self) -> tuple[int, int]:
        """(H, W) of every depth frame."""
        return tuple(self._values.shape[1:])

    @property
    def has_color(self) -> bool:
        return self._color is not None

    @property
    def stores_counts(self) -> bool:
        """True where frames are integer counts of depth_scale_m (z16, 16UC1), False for 32FC1 metres."""
        return self._values is not None and self._values.dtype.kind == "u"

    def __len__(self) -> int:
        return self.n_frames

    def _check_index(self, index: int) -> int:
        if self._values is None:
            raise ValueError(f"{self.source}: frames are closed")
        index = int(index)
        if not -self.n_frames <= index < self.n_frames:
            raise IndexError(f"{self.source}: frame {index} out of range ({self.n_frames} frames)")
        return index

    def depth_m(self, index: int) -> np.ndarray:
        """Depth frame `index` in metres (H, W) float32, 0 where invalid."""
        values = self._values[self._check_index(index)]
        if values.dtype == np.float32:
            return np.array(values)
        return values.astype(np.float32) * np.float32(self.depth_scale_m)

    def color_rgb(self, index: int) -> np.ndarray | None:
        """Image paired with depth frame `index` (Hc, Wc, 3) uint8 RGB (an infrared frame as grey RGB); None
        where none was close."""
        index = self._check_index(index)
        if self._color is None or self._color_index[index] < 0:
            return None
        image = np.array(self._color[self._color_index[index]])
        return np.repeat(image[..., None], 3, axis=-1) if image.ndim == 2 else image

    def __iter__(self) -> Iterator[np.ndarray]:
        for i in range(self.n_frames):
            yield self.depth_m(i)

    def close(self) -> None:
        """Remove the disk cache; the frames are gone afterwards."""
        self._values = self._color = None
        self._finalizer()

    def __enter__(self) -> DepthFrames:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _cache_folder(cache_dir: str | Path | None) -> Path:
    return Path(tempfile.mkdtemp(prefix="koopgait-frames-", dir=cache_dir))


def _one_line(exc: BaseException) -> str:
    return " ".join(str(exc).split()) or type(exc).__name__


def _check_camera_file(path: Path, suffixes: Sequence[str], expected: str) -> None:
    if path.suffix.lower() not in suffixes:
        raise InputError(path, f"expected {expected} ({' or '.join(suffixes)})")
    if regular_file(path, RecordingError, f"missing; expected {expected}") == 0:
        raise RecordingError(path, f"empty file; expected {expected}")


# --------------------------------------------------------------------------------------------------
# RealSense: what the file holds, checked before librealsense sees it


@dataclass(frozen=True)
class _StoredFrames:
    """Message counts of the depth and color topics of a RealSense file (None where not countable)."""

    depth: int | None
    color: int | None
    infrared: int | None


def _count_topics(path: Path, counts: dict[str, int]) -> _StoredFrames:
    """Frame counts from topic -> message count, or an error where the file has no depth topic."""
    depth = {t: n for t, n in counts.items() if REALSENSE_DEPTH_TOPIC.match(t)}
    color = {t: n for t, n in counts.items() if REALSENSE_COLOR_TOPIC.match(t)}
    infrared = {t: n for t, n in counts.items() if REALSENSE_INFRARED_TOPIC.match(t)}
    if not depth:
        names = (re.match(r"^/device_\d+/sensor_\d+/(\w+?)_\d+/", t) for t in counts)
        streams = sorted({m.group(1) for m in names if m})
        found = f"streams found: {', '.join(streams)}" if streams else "no RealSense streams at all"
        raise RecordingError(path, f"no depth stream ({found}); expected a RealSense recording with depth")
    if sum(depth.values()) == 0:
        raise RecordingError(path, "the depth stream holds no frames")
    return _StoredFrames(depth=next(iter(depth.values())) if len(depth) == 1 else None,
                         color=next(iter(color.values())) if len(color) == 1 else None,
                         infrared=next(iter(infrared.values())) if len(infrared) == 1 else None)


def _inspect_db3(path: Path) -> _StoredFrames:
    """Check a .db3 (SQLite) is whole and count its frames, so a truncated file fails with a clear line.

    librealsense plays a .db3 cut short after its last whole page without complaint, so the page count
    in the SQLite header is checked against the file size first.
    """
    import sqlite3
    from contextlib import closing

    size = path.stat().st_size
    with open(path, "rb") as f:
        header = f.read(100)
    if len(header) < 100 or not header.startswith(b"SQLite format 3\x00"):
        raise RecordingError(path, "not a RealSense .db3 recording (not an SQLite database)")
    page_size = int.from_bytes(header[16:18], "big")
    page_size = 65536 if page_size == 1 else page_size
    pages = int.from_bytes(header[28:32], "big")
    header_valid = pages > 0 and header[24:28] == header[92:96]
    if size % page_size or (header_valid and size < pages * page_size):
        expected = f"{pages * page_size} bytes" if header_valid else f"a multiple of {page_size} bytes"
        raise RecordingError(path, f"truncated: the file has {size} bytes, its SQLite header says {expected}")
    try:
        with closing(sqlite3.connect(f"{path.resolve().as_uri()}?mode=ro&immutable=1", uri=True)) as db:
            tables = {row[0] for row in db.execute("SELECT name FROM sqlite_master WHERE type='table'")}
            if not {"topics", "messages"} <= tables:
                found = ", ".join(sorted(tables)) or "none"
                raise RecordingError(path, f"not a RealSense .db3 recording (tables {found}; expected topics "
                                           f"and messages)")
            rows = db.execute("SELECT topics.name, COUNT(messages.id) FROM topics LEFT JOIN messages "
                              "ON messages.topic_id = topics.id GROUP BY topics.id").fetchall()
    except sqlite3.DatabaseError as exc:
        raise RecordingError(path, f"damaged .db3 ({_one_line(exc)})") from None
    return _count_topics(path, {name: count for name, count in rows})


def _inspect_bag(path: Path) -> _StoredFrames:
    """Check a RealSense .bag (ROS1) has its index and count its frames (a truncated bag lacks the index)."""
    from rosbags.rosbag1 import Reader

    with open(path, "rb") as f:
        magic = f.read(13)
    if magic != b"#ROSBAG V2.0\n":
        raise RecordingError(path, "not a ROS1 bag (no '#ROSBAG V2.0' header); expected a RealSense .bag")
    try:
        with Reader(path) as reader:
            counts: dict[str, int] = {}
            for connection in reader.connections:
                counts[connection.topic] = counts.get(connection.topic, 0) + connection.msgcount
    except Exception as exc:  # rosbags raises ReaderError, and ValueError or UnicodeDecodeError for bad bytes
        raise RecordingError(path, f"truncated or damaged bag ({_one_line(exc)})") from None
    return _count_topics(path, counts)


# --------------------------------------------------------------------------------------------------
# RealSense playback


def _build_filters(rs, filters: Sequence[DepthFilter]) -> list:
    makers = {
        "decimation": rs.decimation_filter, "threshold": rs.threshold_filter,
        "depth_to_disparity": lambda: rs.disparity_transform(True), "spatial": rs.spatial_filter,
        "temporal": rs.temporal_filter, "disparity_to_depth": lambda: rs.disparity_transform(False),
        "hole_filling": rs.hole_filling_filter,
    }
    chain = []
    for k, spec in enumerate(filters):
        where = f"realsense filters[{k}] {spec.name!r}"
        if spec.name not in makers:
            raise ConfigError(None, f"{where}: unknown filter; valid: {', '.join(FILTER_NAMES)}")
        block = makers[spec.name]()
        supported = {str(o.name): o for o in block.get_supported_options()}
        for name, value in spec.options:
            if name not in supported or name in ("frames_queue_size",) or name.startswith("stream_"):
                valid = [n for n in supported if n != "frames_queue_size" and not n.startswith("stream_")]
                raise ConfigError(None, f"{where}: unknown option {name!r}; valid: "
                                        f"{', '.join(valid) or 'none'}")
            option = supported[name]
            try:
                block.set_option(option, float(value))
            except (RuntimeError, TypeError, ValueError):
                r = block.get_option_range(option)
                raise ConfigError(None, f"{where}: {name} = {value!r} is out of range "
                                        f"[{r.min:g}, {r.max:g}] (step {r.step:g})") from None
        chain.append(block)
    return chain


def _intrinsics(path: Path, stream: str, rs_intrinsics) -> CameraIntrinsics:
    """CameraIntrinsics of a librealsense stream, its lens model included ("none" where every coefficient is
    0); RecordingError for a model koopgait does not handle (the fisheye models of tracking cameras) and for
    a depth stream with distortion."""
    model = str(rs_intrinsics.model).split(".")[-1]
    coeffs = tuple(float(c) for c in rs_intrinsics.coeffs)
    if not any(coeffs):
        model = "none"
    if model not in DISTORTION_MODELS:
        raise RecordingError(path, f"the {stream} stream's lens model is {model}; koopgait reads "
                                   f"{', '.join(DISTORTION_MODELS)}")
    if stream == "depth" and model != "none":
        raise RecordingError(path, f"the depth stream has lens distortion ({model} {list(coeffs)}); koopgait "
                                   f"reads rectified depth, as the D400 cameras record it")
    return CameraIntrinsics(width_px=int(rs_intrinsics.width), height_px=int(rs_intrinsics.height),
                            fx_px=float(rs_intrinsics.fx), fy_px=float(rs_intrinsics.fy),
                            cx_px=float(rs_intrinsics.ppx), cy_px=float(rs_intrinsics.ppy),
                            distortion=model, coeffs=coeffs)


def _extrinsics(from_profile, to_profile) -> Extrinsics | None:
    """The file's extrinsics between two streams (librealsense stores R column-major); None where the file
    holds none."""
    try:
        e = from_profile.get_extrinsics_to(to_profile)
    except RuntimeError:
        return None
    return Extrinsics(np.asarray(e.rotation, dtype=float).reshape(3, 3).T, np.asarray(e.translation, dtype=float))


def _rs_reason(exc: BaseException) -> str:
    """librealsense's message without its boilerplate prefix."""
    text = _one_line(exc)
    return text.split("Reason: ", 1)[1] if "Reason: " in text else text


def _select_streams(rs, path: Path, device, image: str):
    """(depth sensor, depth profile, depth scale, image sensor or None, image profile or None, image kind);
    errors for a file without z16 depth or depth units, or with an image format this reader does not
    convert. `image` is one of IMAGE_STREAMS."""
    depth, found = None, {}
    for sensor in device.query_sensors():
        for profile in sensor.get_stream_profiles():
            kind = profile.stream_type()
            if kind == rs.stream.depth and depth is None:
                depth = (sensor, profile)
            elif kind == rs.stream.color:
                found.setdefault("color", (sensor, profile))
            elif kind == rs.stream.infrared and profile.stream_index() == INFRARED_INDEX:
                found.setdefault("infrared", (sensor, profile))
    if depth is None:
        raise RecordingError(path, "no depth stream in the recording")
    depth_format = _format_name(depth[1])
    if depth_format != "z16":
        raise RecordingError(path, f"depth stream is {depth_format}; expected z16")
    scale = float(depth[0].as_depth_sensor().get_depth_scale()) if depth[0].is_depth_sensor() else 0.0
    if not (math.isfinite(scale) and scale > 0):
        raise RecordingError(path, "the depth sensor records no depth units (metres per count)")
    kind = next((k for k in ("color", "infrared") if k in found), None) if image == "auto" else image
    if kind == "none" or kind not in found:
        if kind not in (None, "none"):
            log.warning("%s: no %s stream; reading depth only", path, kind)
        return depth[0], depth[1], scale, None, None, None
    sensor, profile = found[kind]
    fmt = _format_name(profile)
    if fmt not in IMAGE_CHANNELS:
        valid = [f for f in IMAGE_CHANNELS if (f == "y8") == (kind == "infrared")]
        raise RecordingError(path, f"{kind} stream is {fmt}; expected one of {', '.join(valid)}")
    return depth[0], depth[1], scale, sensor, profile, kind


def _format_name(profile) -> str:
    return str(profile.format()).split(".")[-1]


def _image_array(frame, fmt: str) -> np.ndarray:
    """(H, W, 3) RGB of a color frame, (H, W) grey of a y8 infrared frame."""
    return _as_rgb(np.asanyarray(frame.get_data()), *IMAGE_CHANNELS[fmt])


def _as_rgb(image: np.ndarray, channels: int, bgr: bool) -> np.ndarray:
    """(H, W, 3) RGB of (H, W, channels) pixels stored RGB(A) or BGR(A); (H, W) of one channel."""
    if channels == 1:
        return np.ascontiguousarray(image.reshape(image.shape[0], image.shape[1]))
    image = image.reshape(image.shape[0], image.shape[1], channels)[..., :3]
    return np.ascontiguousarray(image[..., ::-1] if bgr else image)


def _pair_color(depth_t_s: np.ndarray, color_t_s: np.ndarray, tolerance_s: float) -> np.ndarray:
    """(F,) index of the color frame nearest in time to each depth frame, -1 where none is within tolerance."""
    if len(color_t_s) == 0:
        return np.full(len(depth_t_s), -1, dtype=np.int64)
    right = np.clip(np.searchsorted(color_t_s, depth_t_s), 0, len(color_t_s) - 1)
    left = np.maximum(right - 1, 0)
    nearest = np.where(np.abs(color_t_s[left] - depth_t_s) <= np.abs(color_t_s[right] - depth_t_s), left, right)
    return np.where(np.abs(color_t_s[nearest] - depth_t_s) <= tolerance_s, nearest, -1).astype(np.int64)


class _Collector:
    """The sensors' frame callback: filters each new depth frame and appends it (and the image stream's
    frames, "color" here whether colour or infrared) to the caches.

    In non-real-time playback librealsense waits for this callback before it reads on, so every frame of
    the file passes here exactly once, in file order; frames the playback repeats are dropped by frame
    number. An error inside the callback is kept and re-raised by the reading thread.
    """

    def __init__(self, rs, path: Path, chain: list, depth_cache: _CacheWriter,
                 color_cache: _CacheWriter | None):
        import threading

        self.rs, self.path, self.chain = rs, path, chain
        self.depth_cache, self.color_cache = depth_cache, color_cache
        self.lock = threading.Lock()
        self.error: BaseException | None = None
        self.depth_t_s: list[float] = []
        self.depth_number: list[int] = []
        self.color_t_s: list[float] = []
        self.intrinsics: CameraIntrinsics | None = None
        self.color_intrinsics: CameraIntrinsics | None = None
        self.domain = "unknown"
        self._seen = {"depth": set(), "color": set()}

    @property
    def counts(self) -> tuple[int, int]:
        return len(self.depth_t_s), len(self.color_t_s)

    def __call__(self, frame) -> None:
        with self.lock:
            if self.error is not None:
                return
            try:
                kind = "depth" if frame.get_profile().stream_type() == self.rs.stream.depth else "color"
                number = frame.get_frame_number()
                if number in self._seen[kind]:
                    return
                self._seen[kind].add(number)
                if kind == "depth":
                    self._take_depth(frame)
                elif self.color_cache is not None:
                    self._take_color(frame)
            except BaseException as exc:  # re-raised in the reading thread; librealsense must not see it
                self.error = exc

    def _check_time(self, kind: str, times: list[float], t_s: float) -> None:
        if times and not t_s > times[-1]:
            raise RecordingError(self.path, f"{kind} frame {len(times)} at {t_s:.6f} s is not after the "
                                            f"previous frame at {times[-1]:.6f} s")

    def _take_depth(self, frame) -> None:
        t_s = frame.get_timestamp() / 1000.0
        self._check_time("depth", self.depth_t_s, t_s)
        out = frame
        for block in self.chain:
            out = block.process(out)
        video = out.get_profile().as_video_stream_profile()
        if _format_name(video) != "z16":
            raise ConfigError(None, f"realsense filters end in {_format_name(video)} frames; end the chain "
                                    f"with disparity_to_depth after depth_to_disparity")
        if self.intrinsics is None:
            self.intrinsics = _intrinsics(self.path, "depth", video.get_intrinsics())
            self.domain = str(frame.get_frame_timestamp_domain()).split(".")[-1]
        try:
            self.depth_cache.append(np.asanyarray(out.get_data()))
        except ValueError as exc:
            raise RecordingError(self.path, f"depth {exc}") from None
        self.depth_t_s.append(t_s)
        self.depth_number.append(frame.get_frame_number())

    def _take_color(self, frame) -> None:
        t_s = frame.get_timestamp() / 1000.0
        self._check_time("color", self.color_t_s, t_s)
        video = frame.get_profile().as_video_stream_profile()
        if self.color_intrinsics is None:
            self.color_intrinsics = _intrinsics(self.path, "image", video.get_intrinsics())
        try:
            self.color_cache.append(_image_array(frame, _format_name(video)))
        except ValueError as exc:
            raise RecordingError(self.path, f"image {exc}") from None
        self.color_t_s.append(t_s)


def read_realsense(path: str | Path, options: RealSenseOptions = RealSenseOptions(),
                   cache_dir: str | Path | None = None) -> DepthFrames:
    """Decode a RealSense recording (.bag or .db3) frame by frame, non-real-time, into `DepthFrames`.

    Depth is z16 counts of the sensor's depth units; intrinsics come from the stream profile (after the
    filters, which may change the image size); times are the frames' timestamps in seconds, on the clock
    the camera recorded. With `options.image`, each depth frame is paired with the image (color or left
    infrared) frame nearest in time (within half a depth frame period), and the file's image-to-depth
    extrinsics are kept (`DepthFrames.color_to_depth`). Errors: missing, empty, truncated or damaged files, no depth
    stream, a depth format other than z16, no depth units, fewer frames played than stored, a playback that
    stalls, time that goes back.
    """
    path = Path(path)
    try:
        import pyrealsense2 as rs
    except ImportError as exc:
        reason = "is not installed" if exc.name == "pyrealsense2" else f"does not import ({exc})"
        raise MissingExtraError(f"{path}: a RealSense recording is read through pyrealsense2, which {reason}: "
                                f"{REALSENSE_INSTALL}") from None
    if options.image not in IMAGE_STREAMS:
        raise ConfigError(None, f"realsense image is {options.image!r}; expected one of {', '.join(IMAGE_STREAMS)}")
    if not options.frame_timeout_s > 0:
        raise ConfigError(None, f"realsense frame_timeout_s is {options.frame_timeout_s!r}; expected a positive "
                                f"number of seconds")
    _check_camera_file(path, REALSENSE_SUFFIXES, "a RealSense recording")
    stored = _inspect_db3(path) if path.suffix.lower() == ".db3" else _inspect_bag(path)
    chain = _build_filters(rs, options.filters)
    context = rs.context()
    try:
        device = context.load_device(str(path))
    except RuntimeError as exc:
        raise RecordingError(path, f"librealsense cannot play it ({_rs_reason(exc)})") from None
    folder = _cache_folder(cache_dir)
    depth_cache, color_cache = _CacheWriter(folder / "depth.raw"), _CacheWriter(folder / "color.raw")
    try:
        try:
            playback = device.as_playback()
            # The sensor API, not rs.pipeline: the pipeline's queues drop frames even in non-real-time
            # playback, while a sensor callback sees every frame (librealsense waits for it).
            playback.set_real_time(False)
            depth_sensor, depth_profile, scale, image_sensor, image_profile, image_kind = _select_streams(
                rs, path, device, options.image)
            collector = _Collector(rs, path, chain, depth_cache, color_cache if image_sensor else None)
            streams = [(depth_sensor, [depth_profile])]
            color_to_depth = None
            if image_sensor is not None:
                color_to_depth = _extrinsics(image_profile, depth_profile)
                if image_sensor == depth_sensor:  # the left infrared: the depth sensor's own second stream
                    streams[0][1].append(image_profile)
                else:
                    streams.append((image_sensor, [image_profile]))
            image_stored = getattr(stored, image_kind) if image_kind else 0
            _play(rs, path, playback, streams, collector, (stored.depth, image_stored), options.frame_timeout_s)
        finally:
            context.unload_device(str(path))
        values, color = depth_cache.finish(), color_cache.finish()
        if values is None:
            raise RecordingError(path, "librealsense played no depth frame (damaged frames, or a format it "
                                       "cannot decode)")
        if stored.depth is not None and depth_cache.count != stored.depth:
            # frame i must be the file's i-th frame (keypoints/NNNNNN refer to it), so a gap is an error
            raise RecordingError(path, f"librealsense played {depth_cache.count} of the {stored.depth} stored "
                                       f"depth frames (damaged frames?)")
        depth_t_s = np.asarray(collector.depth_t_s)
        color_index = None
        if color is not None:
            period = float(np.median(np.diff(depth_t_s))) if len(depth_t_s) > 1 else 1.0 / depth_profile.fps()
            color_index = _pair_color(depth_t_s, np.asarray(collector.color_t_s), 0.5 * period)
    except BaseException:
        depth_cache.close()
        color_cache.close()
        shutil.rmtree(folder, ignore_errors=True)
        raise
    frames = DepthFrames(path, folder, depth_t_s, np.asarray(collector.depth_number), values, scale,
                         collector.intrinsics, color=color, color_index=color_index,
                         color_intrinsics=collector.color_intrinsics, color_to_depth=color_to_depth,
                         image_stream=image_kind if color is not None else None)
    log.info("%s: %d depth frames %dx%d over %.2f s (%s clock), depth units %g m%s%s", path, frames.n_frames,
             frames.shape[1], frames.shape[0], depth_t_s[-1] - depth_t_s[0], collector.domain, scale,
             f", {len(collector.color_t_s)} {image_kind} frames" if color is not None else "",
             f", filters {', '.join(f.name for f in options.filters)}" if options.filters else "")
    return frames


def _play(rs, path: Path, playback, streams: list, collector: _Collector, wanted: tuple[int | None, int | None],
          frame_timeout_s: float) -> None:
    """Run the playback of `streams` ((sensor, [profiles]) pairs) to its end. Ends when the `wanted` (depth,
    image) frame counts have arrived (None: not known), or when the playback says it has stopped and no
    frame follows; an error if no frame arrives for STALL_LIMIT timeouts."""
    import threading
    import time

    stopped = threading.Event()
    playback.set_status_changed_callback(lambda status: stopped.set() if status == rs.playback_status.stopped
                                         else None)
    known = None not in wanted
    opened, started = [], []
    try:
        playback.pause()  # so that no stream starts before the others: frames of a stream not started are lost
        try:
            for sensor, profiles in streams:
                sensor.open(profiles if len(profiles) > 1 else profiles[0])
                opened.append(sensor)
            for sensor, _ in streams:
                sensor.start(collector)
                started.append(sensor)
        except RuntimeError as exc:
            raise RecordingError(path, f"librealsense cannot play it ({_rs_reason(exc)})") from None
        playback.resume()
        last, last_change = collector.counts, time.monotonic()
        while collector.error is None:
            counts = collector.counts
            if known and counts[0] >= wanted[0] and counts[1] >= wanted[1]:
                break
            if counts != last:
                last, last_change = counts, time.monotonic()
            idle = time.monotonic() - last_change
            # stopped: the file is read to its end; give a late frame a moment (long where frames are missing)
            if stopped.is_set() and idle > (frame_timeout_s if known else min(frame_timeout_s, 0.2)):
                break
            if idle > STALL_LIMIT * frame_timeout_s:
                raise RecordingError(path, f"playback stalled after {counts[0]} depth frames (no frame for "
                                           f"{idle:.1f} s)")
            time.sleep(0.005)
        with collector.lock:  # no callback is still running
            pass
    finally:
        for sensor in started:
            sensor.stop()
        for sensor in opened:
            sensor.close()
    if collector.error is not None:
        raise collector.error


@dataclass(frozen=True)
class LiveCamera:
    """A connected RealSense camera streaming (open_realsense_device)."""

    source: Path
    """realsense-SERIAL, for messages."""
    depth_intrinsics: CameraIntrinsics
    color_intrinsics: CameraIntrinsics
    color_to_depth: Extrinsics | None
    depth_scale_m: float
    frames: Iterator[tuple[float, np.ndarray, np.ndarray]]
    """(t_s, depth (H, W) float32 metres, colour (H, W, 3) uint8 RGB) per frame; close() stops the camera."""


def open_realsense_device(serial: str = "", frame_timeout_s: float = 5.0) -> LiveCamera:
    """The connected RealSense D400 camera (the one with `serial`, else the first) streaming depth 848x480
    z16 and colour 848x480 rgb8 at 30 fps. InputError where none is connected; CameraLostError from its
    frames when none comes for frame_timeout_s."""
    try:
        import pyrealsense2 as rs
    except ImportError as exc:
        reason = "is not installed" if exc.name == "pyrealsense2" else f"does not import ({exc})"
        raise MissingExtraError(f"a connected RealSense camera is read through pyrealsense2, which {reason}: "
                                f"{REALSENSE_INSTALL}") from None
    devices = list(rs.context().query_devices())
    if serial:
        devices = [d for d in devices if d.get_info(rs.camera_info.serial_number) == serial]
    if not devices:
        raise InputError("realsense" + (f":{serial}" if serial else ""),
                         "no RealSense camera connected" + (f" with serial {serial}" if serial else ""))
    number = devices[0].get_info(rs.camera_info.serial_number)
    where = Path(f"realsense-{number}")
    pipe, cfg = rs.pipeline(), rs.config()
    cfg.enable_device(number)
    cfg.enable_stream(rs.stream.depth, 848, 480, rs.format.z16, 30)
    cfg.enable_stream(rs.stream.color, 848, 480, rs.format.rgb8, 30)
    try:
        profile = pipe.start(cfg)
    except RuntimeError as exc:
        raise InputError(where, f"cannot stream depth and colour at 848x480, 30 fps ({_rs_reason(exc)})") from None
    depth_profile = profile.get_stream(rs.stream.depth).as_video_stream_profile()
    color_profile = profile.get_stream(rs.stream.color).as_video_stream_profile()
    scale = float(profile.get_device().first_depth_sensor().get_depth_scale())

    def frames() -> Iterator[tuple[float, np.ndarray, np.ndarray]]:
        count = 0
        try:
            while True:
                try:
                    got = pipe.wait_for_frames(int(1000 * frame_timeout_s))
                except RuntimeError as exc:
                    raise CameraLostError(f"{where}: no frame for {frame_timeout_s:g} s after {count} frames "
                                          f"({_rs_reason(exc)}); the estimate so far is kept") from None
                depth, color = got.get_depth_frame(), got.get_color_frame()
                if not depth or not color:
                    continue
                count += 1
                yield (depth.get_timestamp() / 1000.0,
                       np.asanyarray(depth.get_data()).astype(np.float32) * np.float32(scale),
                       _image_array(color, _format_name(color.get_profile())))
        finally:
            pipe.stop()

    return LiveCamera(where, _intrinsics(where, "depth", depth_profile.get_intrinsics()),
                      _intrinsics(where, "image", color_profile.get_intrinsics()),
                      _extrinsics(color_profile, depth_profile), scale, frames())


# --------------------------------------------------------------------------------------------------
# ROS1 and ROS2 bags (rosbags)


@dataclass(frozen=True)
class RosBagContents:
    """What `read_ros_bag` found: the depth frames and one ImuStream per configured sensor."""

    depth: DepthFrames
    imu: tuple[ImuStream, ...]
    """In records.IMU_SENSORS order; only the sensors the topics name."""


def _stamp_s(message) -> float:
    stamp = message.header.stamp
    return float(stamp.sec) + 1e-9 * float(stamp.nanosec)


def _message_times(path: Path, topic: str, stamps: list[float], bag_times_ns: list[int]) -> np.ndarray:
    """Header stamps in seconds (bag receive times where the publisher left them 0), strictly increasing."""
    t_s = np.asarray(stamps, dtype=float)
    if np.any(t_s == 0):
        log.warning("%s: %s has messages with a zero header stamp; using the bag's receive times", path, topic)
        t_s = np.asarray(bag_times_ns, dtype=float) * 1e-9
    step = np.diff(t_s)
    if np.any(step <= 0):
        k = int(np.argmax(step <= 0)) + 1
        raise RecordingError(path, f"{topic}: message {k} at {t_s[k]:.6f} s is not after message {k - 1} at "
                                   f"{t_s[k - 1]:.6f} s; expected strictly increasing header stamps")
    return t_s


def _pixel_rows(path: Path, topic: str, k: int, message, pixel_bytes: int) -> np.ndarray:
    """(H, W * pixel_bytes) uint8 of one sensor_msgs/Image, its row padding (step) dropped."""
    height, width, step = int(message.height), int(message.width), int(message.step)
    data = np.asarray(message.data, dtype=np.uint8)
    if height <= 0 or width <= 0 or step < width * pixel_bytes or data.size < step * height:
        raise RecordingError(path, f"{topic}: message {k} is {width}x{height} {message.encoding} with step "
                                   f"{step} but holds {data.size} bytes")
    return np.ascontiguousarray(data[: step * height].reshape(height, step)[:, : width * pixel_bytes])


def _decode_image(path: Path, topic: str, k: int, message) -> tuple[np.ndarray, float]:
    """(H, W) uint16 counts or float32 metres of one sensor_msgs/Image, and metres per value."""
    if message.encoding not in ROS_DEPTH_ENCODINGS:
        raise RecordingError(path, f"{topic}: message {k} has encoding {message.encoding!r}; expected 16UC1 "
                                   f"(millimetres) or 32FC1 (metres)")
    kind, scale = ROS_DEPTH_ENCODINGS[message.encoding]
    dtype = np.dtype((">" if message.is_bigendian else "<") + kind)
    rows = _pixel_rows(path, topic, k, message, dtype.itemsize)
    image = rows.view(dtype).reshape(int(message.height), int(message.width)).astype(dtype.newbyteorder("="))
    if image.dtype.kind == "f":
        image = np.where(np.isfinite(image) & (image > 0), image, 0).astype(np.float32)
    return image, scale


def _decode_colour(path: Path, topic: str, k: int, message, compressed: bool) -> np.ndarray:
    """(H, W, 3) uint8 RGB of one sensor_msgs/Image (ROS_IMAGE_ENCODINGS) or CompressedImage, (H, W) of
    mono8."""
    if compressed:
        import cv2

        image = None
        if "compresseddepth" not in message.format.lower():
            image = cv2.imdecode(np.asarray(message.data, dtype=np.uint8), cv2.IMREAD_COLOR)
        if image is None:
            raise RecordingError(path, f"{topic} (image): message {k} (format {message.format!r}) does not decode "
                                       f"as a colour image; expected JPEG or PNG")
        return np.ascontiguousarray(image[..., ::-1])
    if message.encoding not in ROS_IMAGE_ENCODINGS:
        raise RecordingError(path, f"{topic} (image): message {k} has encoding {message.encoding!r}; expected "
                                   f"{', '.join(ROS_IMAGE_ENCODINGS)}")
    channels, bgr = ROS_IMAGE_ENCODINGS[message.encoding]
    rows = _pixel_rows(path, topic, k, message, channels)
    return _as_rgb(rows.reshape(int(message.height), int(message.width), channels), channels, bgr)


def _read_ros_images(bag: _RosBag, topic: str, connections: list, cache: _CacheWriter) -> tuple[np.ndarray, str]:
    """Decode every image into `cache`; (N,) times in s, and "infrared" for mono8 images, else "color"."""
    msgtype = connections[0].msgtype
    stamps, bag_times = [], []
    for k, (bag_ns, message) in enumerate(bag.messages(topic, connections, msgtype)):
        image = _decode_colour(bag.path, topic, k, message, msgtype.endswith("CompressedImage"))
        try:
            cache.append(image)
        except ValueError as exc:
            raise RecordingError(bag.path, f"{topic} (image): {exc}") from None
        stamps.append(_stamp_s(message))
        bag_times.append(bag_ns)
    return _message_times(bag.path, topic, stamps, bag_times), "infrared" if len(cache.shape) == 2 else "color"


def _pair_ros_images(path: Path, topic: str, depth_t_s: np.ndarray, image_t_s: np.ndarray) -> np.ndarray:
    """(F,) index of the image nearest each depth frame, within half a depth frame period (-1: none); an error
    where no depth frame has one."""
    times = depth_t_s if len(depth_t_s) > 1 else image_t_s
    period = float(np.median(np.diff(times))) if len(times) > 1 else 1.0
    index = _pair_color(depth_t_s, image_t_s, 0.5 * period)
    if not np.any(index >= 0):
        raise RecordingError(path, f"{topic} (image): no image within {500 * period:.1f} ms of any depth frame "
                                   f"(images at {image_t_s[0]:.3f}-{image_t_s[-1]:.3f} s, depth frames at "
                                   f"{depth_t_s[0]:.3f}-{depth_t_s[-1]:.3f} s)")
    if np.any(index < 0):
        log.warning("%s: %d of %d depth frames have no image of %s within %.1f ms", path, int(np.sum(index < 0)),
                    len(index), topic, 500 * period)
    return index


def _image_intrinsics(bag: _RosBag, topics: RosTopics, connections: list | None, shape: tuple[int, int],
                      depth: CameraIntrinsics | None) -> CameraIntrinsics | None:
    """The image's intrinsics: from its CameraInfo; else the depth image's where the image shares its viewpoint
    (identity `image_to_depth`) and size; else None (recording.yaml's color_intrinsics)."""
    if connections is not None:
        _, message = next(bag.messages(topics.image_camera_info, connections, "sensor_msgs/msg/CameraInfo"))
        return _camera_info_intrinsics(bag.path, topics.image_camera_info, message, shape, "images", lens=True)
    e = topics.image_to_depth
    same_view = e is not None and np.array_equal(e.R, np.eye(3)) and not np.any(e.t_m)
    if same_view and depth is not None and (depth.height_px, depth.width_px) == tuple(shape):
        return depth
    return None


def _imu_stream(path: Path, topic: str, sensor: str, t_s: np.ndarray, gyro: np.ndarray,
                acc: np.ndarray) -> ImuStream:
    if len(t_s) < 2:
        raise RecordingError(path, f"{topic} ({sensor}): only {len(t_s)} message; expected a stream of IMU "
                                   f"samples")
    bad = ~(np.isfinite(gyro).all(1) & np.isfinite(acc).all(1))
    if bad.any():
        raise RecordingError(path, f"{topic} ({sensor}): message {int(np.argmax(bad))} has a non-finite value")
    problem = imu_units_problem(f"{topic} ({sensor})", gyro, acc)
    if problem is not None:
        raise RecordingError(path, problem)
    return ImuStream(sensor=sensor, t_s=t_s, gyro_rad_s=gyro, acc_m_s2=acc)


def read_ros_bag(path: str | Path, topics: RosTopics, cache_dir: str | Path | None = None) -> RosBagContents:
    """Read depth frames and leg IMUs from a ROS1 bag (.bag) or the .db3 file of a ROS2 bag (sqlite3
    storage, read without its metadata.yaml) with the rig's topic names.

    Depth: sensor_msgs/Image in 16UC1 (mm, stored as counts with 0.001 m each) or 32FC1 (m; NaN, inf and
    values <= 0 become 0 = invalid); one encoding and one size throughout. Intrinsics from the first
    sensor_msgs/CameraInfo on `topics.camera_info` (K), else None. IMUs: sensor_msgs/Imu angular_velocity
    (rad/s) and linear_acceleration (m/s^2, gravity included), in each sensor's own frame. Image
    (`topics.image`): sensor_msgs/Image rgb8, bgr8, rgba8, bgra8 or mono8 (grey), or CompressedImage (JPEG,
    PNG), one size throughout, each depth frame paired with the image nearest in time (within half a depth
    frame period, as for a RealSense file); its intrinsics and lens from `topics.image_camera_info` (K, D).
    Times are header stamps in seconds, strictly increasing. Errors: a topic that is missing, carries
    another type or holds no messages; wrong encodings; no image near any depth frame; a truncated or
    damaged bag.
    """
    from rosbags.typesys import Stores, get_typestore

    path = Path(path)
    _check_camera_file(path, (".bag", ".db3"), "a ROS1 bag (.bag) or a ROS2 bag file (.db3)")
    ros2 = path.suffix.lower() == ".db3"
    if ros2:
        from rosbags.rosbag2 import Reader
    else:
        from rosbags.rosbag1 import Reader
    folder = _cache_folder(cache_dir)
    cache, image_cache = _CacheWriter(folder / "depth.raw"), _CacheWriter(folder / "color.raw")
    try:
        try:
            with Reader(path) as reader:
                store = get_typestore(Stores.ROS2_HUMBLE if ros2 else Stores.ROS1_NOETIC)
                bag = _RosBag(path, reader, store, ros2)
                depth = bag.connections(topics.depth, "sensor_msgs/msg/Image", "depth")
                info = (None if topics.camera_info is None else
                        bag.connections(topics.camera_info, "sensor_msgs/msg/CameraInfo", "camera_info"))
                imus = {s: bag.connections(t, "sensor_msgs/msg/Imu", f"IMU {s}") for s, t in topics.imu.items()}
                images = None if topics.image is None else bag.connections(topics.image, ROS_IMAGE_TYPES, "image")
                image_info = (None if images is None or topics.image_camera_info is None else
                              bag.connections(topics.image_camera_info, "sensor_msgs/msg/CameraInfo",
                                              "image camera_info"))
                depth_t_s, seq, scale = _read_ros_depth(bag, topics.depth, depth, cache)
                intrinsics = None
                if info is not None:
                    _, message = next(bag.messages(topics.camera_info, info, "sensor_msgs/msg/CameraInfo"))
                    intrinsics = _camera_info_intrinsics(path, topics.camera_info, message, cache.shape)
                streams = tuple(_read_ros_imu(bag, sensor, getattr(topics.imu, sensor), connections)
                                for sensor, connections in imus.items())
                image_kind = image_intrinsics = image_index = None
                if images is not None:
                    image_t_s, image_kind = _read_ros_images(bag, topics.image, images, image_cache)
                    image_index = _pair_ros_images(path, topics.image, depth_t_s, image_t_s)
                    image_intrinsics = _image_intrinsics(bag, topics, image_info, image_cache.shape[:2],
                                                         intrinsics)
        except RecordingError:
            raise
        except Exception as exc:  # rosbags raises ReaderError, or ValueError, UnicodeDecodeError for bad bytes
            raise RecordingError(path, f"truncated or damaged bag ({_one_line(exc)})") from None
        values, color = cache.finish(), image_cache.finish()
    except BaseException:
        cache.close()
        image_cache.close()
        shutil.rmtree(folder, ignore_errors=True)
        raise
    frames = DepthFrames(path, folder, depth_t_s, seq, values, scale, intrinsics, color=color,
                         color_index=image_index, color_intrinsics=image_intrinsics,
                         color_to_depth=topics.image_to_depth if color is not None else None,
                         image_stream=image_kind)
    log.info("%s: %d depth frames %dx%d from %s, IMUs %s%s", path, frames.n_frames, frames.shape[1],
             frames.shape[0], topics.depth, ", ".join(s.sensor for s in streams) or "none",
             f", {len(color)} {image_kind} images from {topics.image}" if color is not None else "")
    return RosBagContents(depth=frames, imu=streams)


@dataclass(frozen=True)
class _RosBag:
    """An open rosbags Reader with the typestore to decode it; every failure names the bag."""

    path: Path
    reader: object
    typestore: object
    ros2: bool = False
    """CDR-serialised ROS2 messages (else ROS1)."""

    def connections(self, topic: str, msgtype: str | tuple[str, ...], role: str) -> list:
        """The connections of `topic`, checked to exist, carry `msgtype` (or one of several) and hold
        messages."""
        by_topic: dict[str, list] = {}
        for connection in self.reader.connections:
            by_topic.setdefault(connection.topic, []).append(connection)
        found = by_topic.get(topic)
        if not found:
            listed = ", ".join(sorted(by_topic)[:12]) + (", ..." if len(by_topic) > 12 else "")
            raise RecordingError(self.path, f"no topic {topic} ({role}); the bag has {listed or 'no topics'}")
        types, wanted = {c.msgtype for c in found}, (msgtype,) if isinstance(msgtype, str) else msgtype
        if len(types) != 1 or not types <= set(wanted):
            expected = " or ".join(t.replace("/msg/", "/") for t in wanted)
            raise RecordingError(self.path, f"{topic} ({role}) carries {', '.join(sorted(types))}; expected "
                                            f"{expected}")
        if sum(c.msgcount for c in found) == 0:
            raise RecordingError(self.path, f"{topic} ({role}) holds no messages")
        return found

    def messages(self, topic: str, connections: list, msgtype: str) -> Iterator[tuple[int, object]]:
        """(bag time in ns, decoded message) in bag order."""
        for k, (_, bag_ns, raw) in enumerate(self.reader.messages(connections=connections)):
            try:
                message = (self.typestore.deserialize_cdr(raw, msgtype) if self.ros2 else
                           self.typestore.deserialize_ros1(raw, msgtype))
            except Exception as exc:  # rosbags raises several types for bytes that do not parse
                raise RecordingError(self.path, f"{topic}: message {k} does not decode as "
                                                f"{msgtype.replace('/msg/', '/')} ({_one_line(exc)})") from None
            yield bag_ns, message


def _read_ros_depth(bag: _RosBag, topic: str, connections: list,
                    cache: _CacheWriter) -> tuple[np.ndarray, np.ndarray, float]:
    """Decode every depth image into `cache`; (F,) times in s, (F,) header.seq (ROS2 headers have none: the
    message's index), metres per value."""
    stamps, bag_times, seq, scale = [], [], [], None
    for k, (bag_ns, message) in enumerate(bag.messages(topic, connections, "sensor_msgs/msg/Image")):
        image, this_scale = _decode_image(bag.path, topic, k, message)
        if scale is not None and this_scale != scale:
            raise RecordingError(bag.path, f"{topic}: message {k} has encoding {message.encoding}, unlike the "
                                           f"messages before it")
        scale = this_scale
        try:
            cache.append(image)
        except ValueError as exc:
            raise RecordingError(bag.path, f"{topic}: {exc}") from None
        stamps.append(_stamp_s(message))
        bag_times.append(bag_ns)
        seq.append(int(getattr(message.header, "seq", k)))
    return _message_times(bag.path, topic, stamps, bag_times), np.asarray(seq), scale


def _read_ros_imu(bag: _RosBag, sensor: str, topic: str, connections: list) -> ImuStream:
    rows, stamps, bag_times = [], [], []
    for bag_ns, m in bag.messages(topic, connections, "sensor_msgs/msg/Imu"):
        rows.append((m.angular_velocity.x, m.angular_velocity.y, m.angular_velocity.z,
                     m.linear_acceleration.x, m.linear_acceleration.y, m.linear_acceleration.z))
        stamps.append(_stamp_s(m))
        bag_times.append(bag_ns)
    values = np.asarray(rows, dtype=float).reshape(-1, 6)
    return _imu_stream(bag.path, topic, sensor, _message_times(bag.path, topic, stamps, bag_times),
                       values[:, :3], values[:, 3:])


def _camera_info_intrinsics(path: Path, topic: str, info, shape: tuple[int, int], images: str = "depth images",
                            lens: bool = False) -> CameraIntrinsics:
    """CameraIntrinsics of a sensor_msgs/CameraInfo of `images` (H, W); with `lens`, its distortion too."""
    K = np.asarray(info.K if hasattr(info, "K") else info.k, dtype=float)  # ROS2 names it k
    fx, cx, fy, cy = K[0], K[2], K[4], K[5]
    if not (np.isfinite(K).all() and fx > 0 and fy > 0):
        raise RecordingError(path, f"{topic}: K = {K.tolist()} has no positive focal lengths")
    if (int(info.height), int(info.width)) != tuple(shape):
        raise RecordingError(path, f"{topic}: camera_info is {info.width}x{info.height} but the {images} "
                                   f"are {shape[1]}x{shape[0]}")
    model, coeffs = _camera_info_lens(path, topic, info) if lens else ("none", (0.0,) * 5)
    return CameraIntrinsics(width_px=int(info.width), height_px=int(info.height), fx_px=float(fx),
                            fy_px=float(fy), cx_px=float(cx), cy_px=float(cy), distortion=model, coeffs=coeffs)


def _camera_info_lens(path: Path, topic: str, info) -> tuple[str, tuple[float, ...]]:
    """(CameraIntrinsics distortion, coeffs) of a CameraInfo's distortion_model and D: plumb_bob [k1, k2, p1,
    p2, k3] is OpenCV's model, brown_conrady here; all-zero D is "none". realsense-ros labels every
    librealsense model but Kannala-Brandt plumb_bob, a D400 colour stream's inverse_brown_conrady included
    (whose coefficients D435 units report as 0)."""
    model = str(info.distortion_model)
    D = np.asarray(info.D if hasattr(info, "D") else info.d, dtype=float)  # ROS2 names it d
    if np.all(D == 0):  # none given, or all 0
        return "none", (0.0,) * 5
    if ROS_LENS_MODELS.get(model) != D.size or not np.isfinite(D).all() or np.any(D[5:]):
        raise RecordingError(path, f"{topic}: distortion_model {model!r} with D = {D.tolist()}; koopgait reads "
                                   f"plumb_bob [k1, k2, p1, p2, k3] (and rational_polynomial with k4 = k5 = k6 = "
                                   f"0)")
    return "brown_conrady", tuple(float(d) for d in D[:5])
