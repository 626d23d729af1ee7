"""Camera and IMU file readers, on small real files of every kind: .db3 written here by pyrealsense2's
software device and recorder, a .bag that librealsense 2.55 wrote (embedded below), ROS1 bags written by
rosbags. Each is read back and compared with what went in; every validation error has a test whose message
must name the file and the problem; damaged camera files are read in a child process, so a hang or a crash
in librealsense fails the test instead of the test run."""

from __future__ import annotations

import base64
import dataclasses
import gc
import json
import lzma
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from perception.readers import (
    DepthFilter,
    ImuTopics,
    RealSenseOptions,
    RosTopics,
    read_realsense,
    read_ros_bag,
)
from pipeline.core import recording as rio
from pipeline.sources import open_recording
from pipeline.core.errors import ConfigError, InputError, RecordingError
from pipeline.core.records import (IMU_SENSORS, CameraIntrinsics, CameraPose, Extrinsics, ImuPlacement, ImuStream,
                                   RecordingMeta)

ROOT = Path(__file__).resolve().parents[2]
HEIGHT, WIDTH = 12, 16
INTRINSICS = CameraIntrinsics(WIDTH, HEIGHT, 20.0, 21.0, 7.5, 5.5)
N_FRAMES = 4
FRAME_T_MS = 5000.0 + np.arange(N_FRAMES) * 1000.0 / 30.0
COLOR_DELAY_MS = 4.0


def depth_counts(seed: int = 0, n: int = N_FRAMES) -> np.ndarray:
    """(n, H, W) uint16 depth counts with some holes (0)."""
    rng = np.random.default_rng(seed)
    counts = rng.integers(300, 9000, (n, HEIGHT, WIDTH), dtype=np.uint16)
    counts[rng.random(counts.shape) < 0.1] = 0
    return counts


def color_images(n: int = N_FRAMES) -> np.ndarray:
    """(n, H, W, 3) uint8 RGB, frame i filled with (i, 2i, 3i) + 10."""
    return np.broadcast_to((np.arange(n)[:, None] * [1, 2, 3] + 10).astype(np.uint8)[:, None, None, :],
                           (n, HEIGHT, WIDTH, 3)).copy()


COLOR_LENS = ("inverse_brown_conrady", (0.11, -0.21, 0.002, -0.001, 0.09))
COLOR_TO_DEPTH_R = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
"""A rotation that a column-major / row-major mix-up would transpose."""
COLOR_TO_DEPTH_T_M = np.array([-0.0148, -0.0002, 0.0003])


def write_db3(path: Path, counts: np.ndarray | None, t_ms: np.ndarray = FRAME_T_MS,
              depth_units: float | None = 0.001, depth_format: str = "z16", color: np.ndarray | None = None,
              baseline_mm: float | None = None, infrared: np.ndarray | None = None,
              color_lens: tuple[str, tuple] | None = None, color_to_depth: bool = False,
              intrinsics: CameraIntrinsics = INTRINSICS) -> Path:
    """A RealSense .db3 written by librealsense itself: software device (z16 depth sensor with these
    intrinsics, optional rgb8 color sensor) recorded by rs.recorder while the frames are injected.
    `baseline_mm` records a stereo baseline, without which librealsense cannot compute disparity;
    `infrared` (n, H, W) uint8 adds the left infrared stream (y8, index 1) to the depth sensor, with identity
    extrinsics to depth, as a D400 has it; `color_lens` (model, coeffs) gives the colour stream a lens
    model, `color_to_depth` the extrinsics COLOR_TO_DEPTH_R, _T_M; every stream has `intrinsics`."""
    import pyrealsense2 as rs

    def stream_profile(sensor, kind, fmt, bpp, uid, index=0, lens=("brown_conrady", (0.0,) * 5)):
        intr = rs.intrinsics()
        intr.width, intr.height = intrinsics.width_px, intrinsics.height_px
        intr.fx, intr.fy, intr.ppx, intr.ppy = (intrinsics.fx_px, intrinsics.fy_px, intrinsics.cx_px,
                                                intrinsics.cy_px)
        intr.model, intr.coeffs = getattr(rs.distortion, lens[0]), list(lens[1])
        stream = rs.video_stream()
        stream.type, stream.index, stream.uid = kind, index, uid
        stream.width, stream.height = intrinsics.width_px, intrinsics.height_px
        stream.fps, stream.bpp, stream.fmt, stream.intrinsics = 30, bpp, fmt, intr
        return sensor.add_video_stream(stream).as_video_stream_profile()

    def extrinsics(R, t):
        e = rs.extrinsics()
        e.rotation, e.translation = np.asarray(R).T.ravel().tolist(), list(t)  # column-major
        return e

    device = rs.software_device()
    sensors = []  # (sensor, [(profile, images, bpp, delay_ms)])
    depth_profile = None
    if counts is not None:
        depth = device.add_sensor("Depth")
        depth_profile = stream_profile(depth, rs.stream.depth, getattr(rs.format, depth_format), 2, 0)
        if depth_units is not None:
            depth.add_read_only_option(rs.option.depth_units, depth_units)
        if baseline_mm is not None:
            depth.add_read_only_option(rs.option.stereo_baseline, baseline_mm)
        streams = [(depth_profile, counts, 2, 0.0)]
        if infrared is not None:
            ir = stream_profile(depth, rs.stream.infrared, rs.format.y8, 1, 2, index=1)
            ir.register_extrinsics_to(depth_profile, extrinsics(np.eye(3), [0.0, 0.0, 0.0]))
            streams.append((ir, infrared, 1, 0.0))
        sensors.append((depth, streams))
    if color is not None:
        rgb = device.add_sensor("Color")
        profile = stream_profile(rgb, rs.stream.color, rs.format.rgb8, 3, 1,
                                 lens=color_lens or ("brown_conrady", (0.0,) * 5))
        if color_to_depth:
            profile.register_extrinsics_to(depth_profile, extrinsics(COLOR_TO_DEPTH_R, COLOR_TO_DEPTH_T_M))
        sensors.append((rgb, [(profile, color, 3, COLOR_DELAY_MS)]))
    recorder = rs.recorder(str(path), device)
    queues = []
    for sensor, streams in sensors:
        profiles = [s[0] for s in streams]
        sensor.open(profiles if len(profiles) > 1 else profiles[0])
        queues.append(rs.frame_queue(8))
        sensor.start(queues[-1])
    for i in range(len(t_ms)):
        for (sensor, streams), queue in zip(sensors, queues):
            for profile, images, bpp, delay_ms in streams:
                frame = rs.software_video_frame()
                frame.pixels, frame.bpp = np.ascontiguousarray(images[i]), bpp
                frame.stride = bpp * intrinsics.width_px
                frame.timestamp, frame.frame_number = float(t_ms[i] + delay_ms), 100 + i
                frame.domain, frame.profile = rs.timestamp_domain.hardware_clock, profile
                sensor.on_video_frame(frame)
                queue.wait_for_frame(2000)
    for sensor, _ in sensors:
        sensor.stop()
        sensor.close()
    del recorder  # the recorder writes and closes the file when it is destroyed
    gc.collect()
    return path


@pytest.fixture(scope="module")
def db3(tmp_path_factory) -> Path:
    return write_db3(tmp_path_factory.mktemp("rs") / "depth.db3", depth_counts())


# --------------------------------------------------------------------------------------------------
# RealSense .db3 (librealsense 2.59)


def test_db3_round_trip_depth_intrinsics_times(db3):
    counts = depth_counts()
    with read_realsense(db3) as frames:
        assert frames.n_frames == len(frames) == N_FRAMES
        assert frames.shape == (HEIGHT, WIDTH)
        assert frames.intrinsics == INTRINSICS
        assert frames.depth_scale_m == pytest.approx(0.001, rel=1e-6)
        np.testing.assert_allclose(frames.depth_t_s, FRAME_T_MS / 1000.0, atol=1e-9)
        np.testing.assert_array_equal(frames.frame_number, 100 + np.arange(N_FRAMES))
        for i in (2, 0, 3, 1):  # random access
            depth = frames.depth_m(i)
            assert depth.dtype == np.float32 and depth.shape == (HEIGHT, WIDTH)
            np.testing.assert_array_equal(depth,
                                          counts[i].astype(np.float32) * np.float32(frames.depth_scale_m))
        for i, depth in enumerate(frames):
            np.testing.assert_array_equal(depth == 0, counts[i] == 0)
        assert frames.color_rgb(0) is None
        with pytest.raises(IndexError):
            frames.depth_m(N_FRAMES)


def test_frames_cache_is_removed_on_close(db3):
    frames = read_realsense(db3)
    cache = frames._cache_dir
    assert cache.is_dir()
    frames.close()
    assert not cache.exists()
    with pytest.raises(ValueError, match="closed"):
        frames.depth_m(0)


def test_db3_color_is_paired_by_time(tmp_path):
    path = write_db3(tmp_path / "rgbd.db3", depth_counts(1), color=color_images())
    with read_realsense(path, RealSenseOptions(image="color")) as frames:
        assert frames.n_frames == N_FRAMES and frames.has_color and frames.image_stream == "color"
        assert frames.color_intrinsics == INTRINSICS
        assert frames.color_to_depth is None  # this file records no extrinsics
        for i in range(N_FRAMES):
            np.testing.assert_array_equal(frames.color_rgb(i), color_images()[i])
            np.testing.assert_array_equal(frames.depth_m(i) == 0, depth_counts(1)[i] == 0)
    with read_realsense(path) as depth_only:
        assert not depth_only.has_color and depth_only.n_frames == N_FRAMES


def infrared_images(n: int = N_FRAMES) -> np.ndarray:
    """(n, H, W) uint8, frame i a gradient plus 7 i."""
    return (np.arange(HEIGHT * WIDTH).reshape(HEIGHT, WIDTH)[None] % 200 + 7 * np.arange(n)[:, None, None]
            ).astype(np.uint8)


def test_db3_left_infrared_is_read_as_grey_with_identity_extrinsics(tmp_path):
    path = write_db3(tmp_path / "ir.db3", depth_counts(2), infrared=infrared_images())
    with read_realsense(path, RealSenseOptions(image="auto")) as frames:  # no colour: the left infrared
        assert frames.image_stream == "infrared" and frames.n_frames == N_FRAMES
        assert frames.color_intrinsics == frames.intrinsics == INTRINSICS
        np.testing.assert_allclose(frames.color_to_depth.R, np.eye(3))
        np.testing.assert_allclose(frames.color_to_depth.t_m, 0.0)
        for i in range(N_FRAMES):
            rgb = frames.color_rgb(i)
            assert rgb.shape == (HEIGHT, WIDTH, 3)
            np.testing.assert_array_equal(rgb, np.repeat(infrared_images()[i][..., None], 3, axis=-1))
            np.testing.assert_array_equal(frames.depth_m(i) == 0, depth_counts(2)[i] == 0)
    with read_realsense(path, RealSenseOptions(image="color")) as asked_colour:  # warned, depth only
        assert not asked_colour.has_color and asked_colour.n_frames == N_FRAMES


def test_db3_colour_lens_and_extrinsics_come_from_the_file(tmp_path):
    path = write_db3(tmp_path / "lens.db3", depth_counts(3), color=color_images(), infrared=infrared_images(),
                     color_lens=COLOR_LENS, color_to_depth=True)
    with read_realsense(path, RealSenseOptions(image="auto")) as frames:  # colour wins over infrared
        assert frames.image_stream == "color"
        lens = frames.color_intrinsics
        assert lens.distortion == COLOR_LENS[0]
        np.testing.assert_allclose(lens.coeffs, COLOR_LENS[1], rtol=1e-6)
        np.testing.assert_allclose(frames.color_to_depth.R, COLOR_TO_DEPTH_R, atol=1e-7)
        np.testing.assert_allclose(frames.color_to_depth.t_m, COLOR_TO_DEPTH_T_M, atol=1e-7)
    with read_realsense(path, RealSenseOptions(image="infrared")) as ir:
        assert ir.image_stream == "infrared"
        np.testing.assert_array_equal(ir.color_rgb(1)[..., 0], infrared_images()[1])


def test_post_processing_filters_apply_in_playback(db3):
    threshold = DepthFilter("threshold", (("min_distance", 0.5), ("max_distance", 4.0)))
    with read_realsense(db3, RealSenseOptions(filters=(threshold,))) as frames:
        counts = depth_counts().astype(np.float32) * np.float32(frames.depth_scale_m)
        for i in range(N_FRAMES):
            kept = (counts[i] >= 0.5) & (counts[i] <= 4.0)
            np.testing.assert_array_equal(frames.depth_m(i)[kept], counts[i][kept])
            assert np.all(frames.depth_m(i)[~kept] == 0)
    with read_realsense(db3, RealSenseOptions(filters=(DepthFilter("hole_filling"),))) as filled:
        for i, depth in enumerate(filled):
            raw = depth_counts()[i]
            assert np.count_nonzero(depth == 0) < np.count_nonzero(raw == 0)
            np.testing.assert_array_equal(depth[raw > 0], raw[raw > 0].astype(np.float32) * np.float32(0.001))
    decimation = DepthFilter("decimation", (("filter_magnitude", 2),))
    with read_realsense(db3, RealSenseOptions(filters=(decimation,))) as small:
        # librealsense pads the decimated image to a multiple of 4 px (with invalid pixels): 8x6 -> 8x8
        assert small.shape == (small.intrinsics.height_px, small.intrinsics.width_px) == (8, WIDTH // 2)
        assert small.intrinsics.fx_px == pytest.approx(INTRINSICS.fx_px / 2)


@pytest.mark.parametrize("spec, message", [
    (DepthFilter("median"), "unknown filter; valid: decimation"),
    (DepthFilter("spatial", (("magnitude", 2.0),)), "unknown option 'magnitude'; valid: filter_magnitude"),
    (DepthFilter("spatial", (("filter_magnitude", 9.0),)), r"filter_magnitude = 9.0 is out of range \[1, 5\]"),
])
def test_bad_filter_config_is_one_clear_error(db3, spec, message):
    with pytest.raises(ConfigError, match=message):
        read_realsense(db3, RealSenseOptions(filters=(spec,)))


def test_disparity_domain_filters(tmp_path):
    path = write_db3(tmp_path / "d.db3", depth_counts(n=2), FRAME_T_MS[:2], baseline_mm=50.0)
    there_and_back = (DepthFilter("depth_to_disparity"), DepthFilter("disparity_to_depth"))
    with read_realsense(path, RealSenseOptions(filters=there_and_back)) as frames:
        for i, depth in enumerate(frames):
            np.testing.assert_allclose(depth, depth_counts(n=2)[i] * 0.001, atol=1e-5)
    with pytest.raises(ConfigError, match="filters end in disparity32 frames; end the chain with "
                                          "disparity_to_depth"):
        read_realsense(path, RealSenseOptions(filters=there_and_back[:1]))


@pytest.mark.parametrize("kind, message", [
    ("no_depth", "no depth stream (streams found: Color)"),
    ("y16", "depth stream is y16; expected z16"),
    ("no_units", "records no depth units"),
    ("backwards", "is not after the previous frame"),
])
def test_wrong_realsense_content_is_one_clear_error(tmp_path, kind, message):
    path = tmp_path / f"{kind}.db3"
    if kind == "no_depth":
        write_db3(path, None, color=color_images())
    elif kind == "y16":
        write_db3(path, depth_counts(), depth_format="y16")
    elif kind == "no_units":
        write_db3(path, depth_counts(), depth_units=None)
    else:
        write_db3(path, depth_counts(), t_ms=FRAME_T_MS[[0, 1, 3, 2]])
    with pytest.raises(RecordingError, match=re.escape(message)) as info:
        read_realsense(path)
    assert str(path) in str(info.value) and "\n" not in str(info.value)


def test_missing_or_misnamed_camera_file(tmp_path):
    with pytest.raises(RecordingError, match="missing; expected a RealSense recording"):
        read_realsense(tmp_path / "absent.db3")
    other = tmp_path / "depth.mp4"
    other.write_bytes(b"x")
    with pytest.raises(InputError, match=r"expected a RealSense recording \(.bag or .db3\)"):
        read_realsense(other)


# --------------------------------------------------------------------------------------------------
# damaged files: one clear line each, no hang, no crash


def flip_bytes(data: bytes, start: int, n: int = 50, seed: int = 0) -> bytes:
    """`data` with `n` bytes from `start` on inverted, at seeded random places."""
    damaged = bytearray(data)
    for i in np.random.default_rng(seed).integers(start, len(data), n):
        damaged[i] ^= 0xFF
    return bytes(damaged)


_READ_ALL = """
import json, sys
from perception.readers import read_realsense
from pipeline.core.errors import RecordingError
out = {}
for path in sys.argv[1:]:
    try:
        frames = read_realsense(path)
        out[path] = f"read {frames.n_frames} frames"
    except RecordingError as exc:
        out[path] = str(exc)
print(json.dumps(out))
"""


def test_damaged_realsense_files_fail_cleanly(tmp_path, db3):
    data = db3.read_bytes()
    bag = realsense_255_bag(tmp_path)
    cases = {
        "empty.db3": (b"", "empty file"),
        "empty.bag": (b"", "empty file"),
        "header.db3": (data[:100], "truncated"),
        "half.db3": (data[: len(data) // 2], "truncated"),
        "last_page.db3": (data[: len(data) - 1000], "truncated"),  # librealsense alone plays it silently
        "text.db3": (b"not a database\n" * 20, "not an SQLite database"),
        "half.bag": (bag.read_bytes()[: bag.stat().st_size // 2], "truncated or damaged bag"),
        "end.bag": (bag.read_bytes()[:-200], "truncated or damaged bag"),
        "text.bag": (b"#ROSBAG V2.0\ngarbage", "truncated or damaged bag"),
        "db3_named.bag": (data, "not a ROS1 bag"),
        "flipped.db3": (flip_bytes(data, 4096), ""),  # whatever breaks first: SQLite or the depth decoder
        "flipped.bag": (flip_bytes(bag.read_bytes(), 2000), ""),
    }
    for name, (content, _) in cases.items():
        (tmp_path / name).write_bytes(content)
    proc = subprocess.run([sys.executable, "-c", _READ_ALL, *(str(tmp_path / n) for n in cases)], cwd=ROOT,
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]
    results = json.loads(proc.stdout.strip().splitlines()[-1])
    for name, (_, message) in cases.items():
        text = results[str(tmp_path / name)]
        assert text.startswith(f"{tmp_path / name}: ") and message in text, (name, text)
        assert "\n" not in text


# --------------------------------------------------------------------------------------------------
# RealSense .bag (librealsense <= 2.55; 2.59 refuses to write one)


def test_bag_written_by_librealsense_2_55(tmp_path):
    with read_realsense(realsense_255_bag(tmp_path)) as frames:
        assert frames.n_frames == 3 and frames.shape == (6, 8)
        assert frames.intrinsics == CameraIntrinsics(8, 6, 5.5, 5.25, 3.5, 2.75)
        np.testing.assert_allclose(frames.depth_t_s, [1.0, 1.1, 1.2], atol=1e-9)
        np.testing.assert_array_equal(frames.frame_number, [7, 8, 9])
        for i in range(3):
            counts = np.arange(48, dtype=np.uint16).reshape(6, 8) * 10 + 1000 * (i + 1)
            np.testing.assert_array_equal(frames.depth_m(i),
                                          counts.astype(np.float32) * np.float32(frames.depth_scale_m))


# --------------------------------------------------------------------------------------------------
# ROS1 bags (rosbags)


TOPICS = RosTopics(depth="/camera/depth/image_raw", camera_info="/camera/depth/camera_info",
                   imu=ImuTopics(**{s: f"/imu/{s}" for s in IMU_SENSORS}))
IMU_T_S = 100.0 + np.arange(30) / 120.0
IMAGE_TOPIC, IMAGE_INFO_TOPIC = "/camera/color/image_raw", "/camera/color/camera_info"
"""realsense-ros's colour topics."""


def imu_samples(k: int) -> tuple[np.ndarray, np.ndarray]:
    """(N, 3) rad/s and (N, 3) m/s^2 for sensor k, gravity along its y axis."""
    rng = np.random.default_rng(10 + k)
    gyro = rng.normal(0.0, 0.5, (len(IMU_T_S), 3))
    acc = np.array([0.0, 9.81, 0.0]) + rng.normal(0.0, 0.2, (len(IMU_T_S), 3))
    return gyro, acc


def write_ros_bag(path: Path, depth: list[np.ndarray], encoding: str = "16UC1", camera_info: bool = True,
                  imu_sensors=IMU_SENSORS, empty_topics=(), big_endian: bool = False, pad_bytes: int = 0,
                  acc_scale: float = 1.0, depth_order=None, ros2: bool = False, intrinsics=INTRINSICS,
                  images=None, image_encoding: str = "rgb8", image_info=None, image_t_s=None,
                  lens_model: str = "plumb_bob") -> Path:
    """A ROS1 bag with sensor_msgs/Image depth at 10 Hz from t = 100 s (stamped in `depth_order`, default
    in order), CameraInfo, and Imu per sensor; each image row padded with `pad_bytes`. `images`: (H, W, C)
    uint8 pixels as stored in `image_encoding` ("png": a CompressedImage of RGB pixels) on IMAGE_TOPIC,
    stamped `image_t_s` (default 4 ms after each depth frame), with a CameraInfo of `image_info` (its coeffs as D of
    `lens_model`) on IMAGE_INFO_TOPIC. `ros2`: a ROS2 bag (sqlite3 storage) written into the folder `path`,
    whose .db3 file is returned."""
    from rosbags.typesys import Stores, get_typestore

    if ros2:
        from rosbags.rosbag2 import Writer as Ros2Writer

        def Writer(where):
            return Ros2Writer(where, version=8)
    else:
        from rosbags.rosbag1 import Writer

    store = get_typestore(Stores.ROS2_HUMBLE if ros2 else Stores.ROS1_NOETIC)
    T = store.types
    serialize = store.serialize_cdr if ros2 else store.serialize_ros1

    def header(seq: int, t: float):
        stamp = T["builtin_interfaces/msg/Time"](sec=int(t), nanosec=int(round((t - int(t)) * 1e9)))
        if ros2:
            return T["std_msgs/msg/Header"](stamp=stamp, frame_id="camera")
        return T["std_msgs/msg/Header"](seq=seq, stamp=stamp, frame_id="camera")
    with Writer(path) as writer:
        conn = writer.add_connection(TOPICS.depth, "sensor_msgs/msg/Image", typestore=store)
        for k, image in enumerate(depth):
            t = 100.0 + 0.1 * k  # bag receive time; the header stamp follows depth_order
            stamp = 100.0 + 0.1 * (k if depth_order is None else depth_order[k])
            pixels = image.astype(image.dtype.newbyteorder(">" if big_endian else "<"))
            rows = pixels.view(np.uint8).reshape(image.shape[0], -1)
            rows = np.hstack([rows, np.zeros((rows.shape[0], pad_bytes), np.uint8)])
            message = T["sensor_msgs/msg/Image"](header=header(k, stamp), height=image.shape[0],
                                                 width=image.shape[1], encoding=encoding,
                                                 is_bigendian=int(big_endian), step=rows.shape[1],
                                                 data=rows.ravel())
            writer.write(conn, int(t * 1e9), serialize(message, "sensor_msgs/msg/Image"))
        def write_info(topic: str, c: CameraIntrinsics, model: str):
            conn = writer.add_connection(topic, "sensor_msgs/msg/CameraInfo", typestore=store)
            K = np.array([c.fx_px, 0, c.cx_px, 0, c.fy_px, c.cy_px, 0, 0, 1], dtype=float)
            roi = T["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0,
                                                        do_rectify=False)
            D = np.array(c.coeffs + (0.0,) * (3 if model == "rational_polynomial" else 0))
            matrices = dict(D=D, K=K, R=np.eye(3).ravel(), P=np.zeros(12))
            if ros2:  # ROS2 names them in lower case
                matrices = {name.lower(): value for name, value in matrices.items()}
            info = T["sensor_msgs/msg/CameraInfo"](
                header=header(0, 100.0), height=c.height_px, width=c.width_px, distortion_model=model,
                binning_x=0, binning_y=0, roi=roi, **matrices)
            writer.write(conn, int(100e9), serialize(info, "sensor_msgs/msg/CameraInfo"))
        if camera_info:
            write_info(TOPICS.camera_info, intrinsics, "plumb_bob")
        if images is not None:
            kind = "sensor_msgs/msg/CompressedImage" if image_encoding == "png" else "sensor_msgs/msg/Image"
            conn = writer.add_connection(IMAGE_TOPIC, kind, typestore=store)
            for k, pixels in enumerate(images):
                t = 100.0 + 0.1 * k + 0.004 if image_t_s is None else image_t_s[k]
                if image_encoding == "png":
                    import cv2

                    data = cv2.imencode(".png", np.ascontiguousarray(pixels[..., ::-1]))[1].ravel()
                    message = T[kind](header=header(k, t), format="rgb8; png compressed bgr8", data=data)
                else:
                    rows = pixels.reshape(pixels.shape[0], -1)
                    message = T[kind](header=header(k, t), height=pixels.shape[0], width=pixels.shape[1],
                                      encoding=image_encoding, is_bigendian=0, step=rows.shape[1],
                                      data=rows.ravel())
                writer.write(conn, int(t * 1e9), serialize(message, kind))
        if image_info is not None:
            write_info(IMAGE_INFO_TOPIC, image_info, lens_model)
        vector = T["geometry_msgs/msg/Vector3"]
        for k, sensor in enumerate(IMU_SENSORS):
            if sensor not in imu_sensors:
                continue
            conn = writer.add_connection(f"/imu/{sensor}", "sensor_msgs/msg/Imu", typestore=store)
            gyro, acc = imu_samples(k)
            identity = T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0)
            for n, t in enumerate(IMU_T_S):
                message = T["sensor_msgs/msg/Imu"](
                    header=header(n, t), orientation=identity,
                    orientation_covariance=np.full(9, -1.0), angular_velocity=vector(*gyro[n]),
                    angular_velocity_covariance=np.zeros(9), linear_acceleration=vector(*(acc[n] * acc_scale)),
                    linear_acceleration_covariance=np.zeros(9))
                writer.write(conn, int(t * 1e9), serialize(message, "sensor_msgs/msg/Imu"))
        for topic in empty_topics:
            writer.add_connection(topic, "sensor_msgs/msg/Imu", typestore=store)
    return next(path.glob("*.db3")) if ros2 else path


@pytest.mark.parametrize("ros2", [False, True], ids=["ros1", "ros2"])
def test_ros_bag_16uc1_round_trip_with_imus(tmp_path, ros2):
    counts = depth_counts(3)
    path = write_ros_bag(tmp_path / ("rig2" if ros2 else "rig.bag"), list(counts), pad_bytes=4, ros2=ros2)
    contents = read_ros_bag(path, TOPICS)
    with contents.depth as frames:
        assert frames.n_frames == N_FRAMES and frames.intrinsics == INTRINSICS
        assert frames.depth_scale_m == 0.001
        np.testing.assert_allclose(frames.depth_t_s, 100.0 + 0.1 * np.arange(N_FRAMES), atol=1e-9)
        for i in range(N_FRAMES):
            np.testing.assert_array_equal(frames.depth_m(i), counts[i].astype(np.float32) * np.float32(0.001))
    assert [s.sensor for s in contents.imu] == list(IMU_SENSORS)
    for k, stream in enumerate(contents.imu):
        gyro, acc = imu_samples(k)
        np.testing.assert_allclose(stream.t_s, IMU_T_S, atol=1e-9)
        np.testing.assert_array_equal(stream.gyro_rad_s, gyro)
        np.testing.assert_array_equal(stream.acc_m_s2, acc)


def test_ros_bag_32fc1_metres_big_endian_invalid_become_zero(tmp_path):
    metres = depth_counts(4).astype(np.float32) / 1000.0
    metres[0, 0, :3] = [np.nan, np.inf, -1.0]
    topics = dataclasses.replace(TOPICS, camera_info=None, imu=ImuTopics(l_shank="/imu/l_shank"))
    path = write_ros_bag(tmp_path / "f.bag", list(metres), encoding="32FC1", camera_info=False, big_endian=True)
    contents = read_ros_bag(path, topics)
    with contents.depth as frames:
        assert frames.intrinsics is None and frames.shape == (HEIGHT, WIDTH)
        expected = metres.copy()
        expected[0, 0, :3] = 0.0
        for i in range(N_FRAMES):
            np.testing.assert_array_equal(frames.depth_m(i), expected[i])
    assert [s.sensor for s in contents.imu] == ["l_shank"]


@pytest.mark.parametrize("change, message", [
    ({"encoding": "mono16"}, "/camera/depth/image_raw: message 0 has encoding 'mono16'; expected 16UC1"),
    ({"camera_info": False},
     "no topic /camera/depth/camera_info (camera_info); the bag has /camera/depth/image_raw"),
    ({"imu_sensors": ("r_thigh",)}, "no topic /imu/r_shank (IMU r_shank)"),
    ({"imu_sensors": (), "empty_topics": [f"/imu/{s}" for s in IMU_SENSORS]},
     "/imu/r_thigh (IMU r_thigh) holds no messages"),
    ({"acc_scale": 1 / 9.81}, "looks like g units, expected m/s^2"),
    ({"depth_order": [1, 0]}, "/camera/depth/image_raw: message 1 at 100.000000 s is not after message 0"),
])
def test_wrong_ros_bag_is_one_clear_error(tmp_path, change, message):
    path = write_ros_bag(tmp_path / "bad.bag", list(depth_counts(n=2)), **change)
    with pytest.raises(RecordingError, match=re.escape(message)) as info:
        read_ros_bag(path, TOPICS)
    assert str(info.value).startswith(f"{path}: ") and "\n" not in str(info.value)


def test_ros_topic_of_wrong_type_and_truncated_bag(tmp_path):
    path = write_ros_bag(tmp_path / "ok.bag", list(depth_counts(n=2)))
    swapped = dataclasses.replace(TOPICS, depth="/imu/r_thigh")
    with pytest.raises(RecordingError, match="/imu/r_thigh \\(depth\\) carries sensor_msgs/msg/Imu; expected "
                                             "sensor_msgs/Image"):
        read_ros_bag(path, swapped)
    cut = tmp_path / "cut.bag"
    cut.write_bytes(path.read_bytes()[:-100])
    with pytest.raises(RecordingError, match="truncated or damaged bag"):
        read_ros_bag(cut, TOPICS)


COLOR_INFO = CameraIntrinsics(WIDTH, HEIGHT, 30.0, 31.0, 8.0, 6.0, "brown_conrady", (0.1, -0.2, 0.001, 0.002, 0.05))
IMAGE_TOPICS = dataclasses.replace(TOPICS, image=IMAGE_TOPIC, image_camera_info=IMAGE_INFO_TOPIC)


def stored_as(rgb: np.ndarray, encoding: str) -> np.ndarray:
    """(n, H, W, C) pixels of RGB images as `encoding` stores them."""
    if encoding == "bgr8":
        return rgb[..., ::-1]
    if encoding in ("rgba8", "bgra8"):
        alpha = np.full(rgb.shape[:-1] + (1,), 255, np.uint8)
        return np.concatenate([rgb if encoding == "rgba8" else rgb[..., ::-1], alpha], axis=-1)
    if encoding == "mono8":
        return rgb[..., :1]
    return rgb


@pytest.mark.parametrize("ros2", [False, True], ids=["ros1", "ros2"])
@pytest.mark.parametrize("encoding", ["rgb8", "bgr8", "rgba8", "bgra8", "mono8", "png"])
def test_ros_image_topic_round_trip_with_its_lens(tmp_path, ros2, encoding):
    rgb = color_images()
    rgb[:, 2:5, 3:9] = [200, 30, 90]  # not grey, so a swapped channel shows
    stored = stored_as(rgb, encoding)
    path = write_ros_bag(tmp_path / ("rig2" if ros2 else "rig.bag"), list(depth_counts()), ros2=ros2,
                         images=list(stored), image_encoding=encoding, image_info=COLOR_INFO)
    extrinsics = Extrinsics(COLOR_TO_DEPTH_R, COLOR_TO_DEPTH_T_M)
    with read_ros_bag(path, dataclasses.replace(IMAGE_TOPICS, image_to_depth=extrinsics)).depth as frames:
        assert frames.has_color and frames.color_intrinsics == COLOR_INFO
        assert frames.color_to_depth is extrinsics and frames.intrinsics == INTRINSICS
        assert frames.image_stream == ("infrared" if encoding == "mono8" else "color")
        for i in range(N_FRAMES):
            expected = np.repeat(rgb[i, ..., :1], 3, axis=-1) if encoding == "mono8" else rgb[i]
            np.testing.assert_array_equal(frames.color_rgb(i), expected)


def test_ros_images_pair_with_the_nearest_depth_frame_within_half_a_period(tmp_path):
    """Depth at 100.0, 100.1, 100.2, 100.3 s; images at 100.004, 100.104, 100.349 s: frame 2 has none within
    50 ms, frame 3 takes the image 49 ms late."""
    rgb = color_images(3)
    path = write_ros_bag(tmp_path / "rig.bag", list(depth_counts()), images=list(rgb), image_info=COLOR_INFO,
                         image_t_s=[100.004, 100.104, 100.349])
    with read_ros_bag(path, IMAGE_TOPICS).depth as frames:
        assert frames.color_rgb(2) is None
        for i, k in ((0, 0), (1, 1), (3, 2)):
            np.testing.assert_array_equal(frames.color_rgb(i), rgb[k])


def test_ros_images_without_their_camera_info(tmp_path):
    """No image camera_info: the intrinsics are left to recording.yaml, or with identity extrinsics (an image
    registered to the depth image) and the depth image's size, the depth image's own."""
    path = write_ros_bag(tmp_path / "rig.bag", list(depth_counts()), images=list(color_images()))
    topics = dataclasses.replace(IMAGE_TOPICS, image_camera_info=None)
    with read_ros_bag(path, topics).depth as frames:
        assert frames.has_color and frames.color_intrinsics is None and frames.color_to_depth is None
    registered = dataclasses.replace(topics, image_to_depth=Extrinsics(np.eye(3), np.zeros(3)))
    with read_ros_bag(path, registered).depth as frames:
        assert frames.color_intrinsics == INTRINSICS


@pytest.mark.parametrize("change, message", [
    ({"images": None}, f"no topic {IMAGE_TOPIC} (image); the bag has {IMAGE_INFO_TOPIC}, /camera/depth/camera_info"),
    ({"image_encoding": "yuv422"},
     f"{IMAGE_TOPIC} (image): message 0 has encoding 'yuv422'; expected rgb8, bgr8, rgba8, bgra8, mono8"),
    ({"image_info": dataclasses.replace(COLOR_INFO, width_px=WIDTH + 2)},
     f"{IMAGE_INFO_TOPIC}: camera_info is {WIDTH + 2}x{HEIGHT} but the images are {WIDTH}x{HEIGHT}"),
    ({"lens_model": "equidistant"}, f"{IMAGE_INFO_TOPIC}: distortion_model 'equidistant' with D = [0.1, -0.2"),
    ({"image_t_s": [50.0, 50.1, 50.2, 50.3]},
     f"{IMAGE_TOPIC} (image): no image within 50.0 ms of any depth frame (images at 50.000-50.300 s, depth "
     f"frames at 100.000-100.300 s)"),
])
def test_wrong_ros_image_topic_is_one_clear_error(tmp_path, change, message):
    images = color_images()
    if change.get("image_encoding") == "yuv422":
        images = images[..., :2]
    kwargs = {"images": list(images), "image_info": COLOR_INFO, **change}
    path = write_ros_bag(tmp_path / "bad.bag", list(depth_counts()), **kwargs)
    with pytest.raises(RecordingError, match=re.escape(message)) as info:
        read_ros_bag(path, IMAGE_TOPICS)
    assert str(info.value).startswith(f"{path}: ") and "\n" not in str(info.value)


def test_ros_image_topic_of_another_type(tmp_path):
    path = write_ros_bag(tmp_path / "ok.bag", list(depth_counts()))
    with pytest.raises(RecordingError, match=re.escape(
            "/camera/depth/camera_info (image) carries sensor_msgs/msg/CameraInfo; expected sensor_msgs/Image "
            "or sensor_msgs/CompressedImage")):
        read_ros_bag(path, dataclasses.replace(TOPICS, image=TOPICS.camera_info))


def test_ros_image_config_gives_the_extrinsics():
    from pipeline.core.config import load_config
    from pipeline.sources import ros_topics

    def topics(*sets, images=True):
        base = ["perception.ros.depth=/d", f"perception.ros.image={IMAGE_TOPIC}"]
        return ros_topics(load_config(None, base + list(sets)).perception.ros, images=images)

    assert topics().image == IMAGE_TOPIC and topics().image_to_depth is None
    assert topics(images=False).image is None  # the keypoints stage is not run: the images are not read
    identity = topics("perception.ros.image_registered=true").image_to_depth
    np.testing.assert_array_equal(identity.R, np.eye(3))
    np.testing.assert_array_equal(identity.t_m, np.zeros(3))
    R, t = COLOR_TO_DEPTH_R.ravel().tolist(), COLOR_TO_DEPTH_T_M.tolist()
    given = topics(f"perception.ros.color_to_depth_R={R}", f"perception.ros.color_to_depth_t_m={t}").image_to_depth
    np.testing.assert_array_equal(given.R, COLOR_TO_DEPTH_R)
    np.testing.assert_array_equal(given.t_m, COLOR_TO_DEPTH_T_M)
    with pytest.raises(ConfigError, match=r"color_to_depth_R: not a proper rotation: max \|R\^T R - I\| = 0.75"):
        topics(f"perception.ros.color_to_depth_R={[r / 2 for r in R]}", f"perception.ros.color_to_depth_t_m={t}")
    with pytest.raises(ConfigError, match="color_to_depth_R has 9 values and perception.ros.color_to_depth_t_m 0"):
        topics(f"perception.ros.color_to_depth_R={R}")
    with pytest.raises(ConfigError, match="given with image_registered"):
        topics("perception.ros.image_registered=true", f"perception.ros.color_to_depth_R={R}",
               f"perception.ros.color_to_depth_t_m={t}")


# --------------------------------------------------------------------------------------------------
# recording folders


def folder_meta(**changes) -> RecordingMeta:
    meta = RecordingMeta(id="rs-0001", test="tug", participant="P003", depth_intrinsics=INTRINSICS,
                         camera_pose=CameraPose(np.eye(3), np.array([0.0, 0.0, 1.0])),
                         imus=tuple(ImuPlacement(s, link) for s, link in zip(IMU_SENSORS, (1, 2, 4, 5))))
    return dataclasses.replace(meta, **changes)


def people(i: int) -> list[np.ndarray]:
    person = np.zeros((25, 3))
    person[:, 0], person[:, 1], person[:, 2] = 1.0 + i, np.arange(25) % HEIGHT, 0.9
    return [person]


def imu_csv_streams() -> tuple[ImuStream, ...]:
    return tuple(ImuStream(s, IMU_T_S, *imu_samples(k)) for k, s in enumerate(IMU_SENSORS))


def make_folder(root: Path, camera: Path, meta: RecordingMeta | None = None, imu_csv: bool = True,
                n_keypoints: int = N_FRAMES) -> Path:
    root.mkdir()
    (root / f"camera{camera.suffix}").write_bytes(camera.read_bytes())
    rio.write_meta(root / rio.META_FILE, meta or folder_meta())
    (root / rio.KEYPOINTS_DIR).mkdir()
    for i in range(n_keypoints):
        rio.write_openpose_json(root / rio.KEYPOINTS_DIR / rio.keypoints_json_name(i), people(i))
    if imu_csv:
        rio.write_imu_csv(root / rio.IMU_FILE, imu_csv_streams())
    return root


def test_folder_with_camera_db3(tmp_path, db3):
    recording = open_recording(make_folder(tmp_path / "rec", db3))
    assert recording.camera is not None and recording.n_frames == N_FRAMES
    assert recording.depth_files == () and recording.meta.depth_intrinsics == INTRINSICS
    assert recording.meta.depth_scale_m == pytest.approx(0.001, rel=1e-6)
    np.testing.assert_allclose(recording.depth_t_s, FRAME_T_MS / 1000.0, atol=1e-9)
    np.testing.assert_array_equal(recording.depth_m(1) == 0, depth_counts()[1] == 0)
    np.testing.assert_allclose(recording.keypoints.uv_px[:, 0, 0], 1.0 + np.arange(N_FRAMES))
    assert [s.sensor for s in recording.imu] == list(IMU_SENSORS)
    np.testing.assert_allclose(recording.imu_stream("r_shank").gyro_rad_s, imu_samples(1)[0], atol=1e-8)
    recording.camera.close()


def test_folder_with_ros_bag_takes_its_imus(tmp_path):
    counts = depth_counts(5)
    bag = write_ros_bag(tmp_path / "rig.bag", list(counts))
    recording = open_recording(make_folder(tmp_path / "rec", bag, imu_csv=False), ros=TOPICS)
    assert recording.n_frames == N_FRAMES and [s.sensor for s in recording.imu] == list(IMU_SENSORS)
    np.testing.assert_array_equal(recording.depth_m(3), counts[3].astype(np.float32) * np.float32(0.001))
    both = make_folder(tmp_path / "both", bag, imu_csv=True)
    with pytest.raises(RecordingError, match="both imu.csv and IMU topics in camera.bag"):
        open_recording(both, ros=TOPICS)


def test_ros_topics_from_the_config_read_a_ros2_recording_from_the_command_line(tmp_path, capsys):
    from pipeline.cli import main

    counts = depth_counts(6)
    bag = write_ros_bag(tmp_path / "rig2", list(counts), ros2=True)
    rec = make_folder(tmp_path / "rec", bag, imu_csv=False)
    sets = [f"perception.ros.depth={TOPICS.depth}", f"perception.ros.camera_info={TOPICS.camera_info}"]
    sets += [f"perception.ros.imu.{s}=/imu/{s}" for s in IMU_SENSORS]
    assert main(["inspect", str(rec), *[a for kv in sets for a in ("--set", kv)]]) == 0
    printed = capsys.readouterr().out
    assert f"{N_FRAMES} frames" in printed and "r_thigh" in printed, printed
    # without the topics the .db3 is taken for a RealSense recording: one line naming it and what it holds
    assert main(["inspect", str(rec)]) == 2
    assert "camera.db3: no depth stream" in capsys.readouterr().err


def test_folder_format_is_still_read_by_load_recording(tmp_path):
    with rio.RecordingWriter(tmp_path / "rec") as writer:
        writer.write_meta(folder_meta(imus=()))
        for i in range(2):
            writer.add_frame(i, 0.1 * i, depth_counts(n=2)[i], people(i))
    recording = open_recording(tmp_path / "rec")
    assert recording.camera is None and recording.n_frames == 2


@pytest.mark.parametrize("case, message", [
    ("intrinsics", r"recording.yaml: depth_intrinsics \(16x12, fx 30.000.*\) differ from camera.db3's "
                   r"\(16x12, fx 20.000"),
    ("keypoints", "camera.db3 lists 4 frames but keypoints/000003_keypoints.json is missing"),
    ("decimation", "decimation' changes the depth image size"),
    ("bare_file", "is a camera file, not a recording folder"),
    ("two_cameras", "both camera.bag and camera.db3 are present"),
])
def test_folder_errors(tmp_path, db3, case, message):
    options = RealSenseOptions()
    if case == "intrinsics":
        wrong = folder_meta(depth_intrinsics=dataclasses.replace(INTRINSICS, fx_px=30.0))
        root = make_folder(tmp_path / "rec", db3, meta=wrong)
    elif case == "keypoints":
        root = make_folder(tmp_path / "rec", db3, n_keypoints=N_FRAMES - 1)
    elif case == "decimation":
        root = make_folder(tmp_path / "rec", db3)
        options = RealSenseOptions(filters=(DepthFilter("decimation"),))
    elif case == "bare_file":
        root = db3
    else:
        root = make_folder(tmp_path / "rec", db3)
        (root / "camera.bag").write_bytes(b"#ROSBAG V2.0\n")
    with pytest.raises(InputError, match=message):
        open_recording(root, options)


# --------------------------------------------------------------------------------------------------
# a RealSense .bag written by pyrealsense2==2.55.1.6486 (the 2.55 line still writes ROS1 .bag):
# software device, one z16 depth sensor 8x6 px, fx 5.5, fy 5.25, ppx 3.5, ppy 2.75, depth units 0.001;
# rs.recorder while 3 frames are injected: counts = 10 * pixel index + 1000 * (i + 1), timestamps 1000,
# 1100, 1200 ms (hardware clock), frame numbers 7, 8, 9. Stored lzma-compressed, base64.


def realsense_255_bag(folder: Path) -> Path:
    path = folder / "librealsense-2.55.bag"
    path.write_bytes(lzma.decompress(base64.b64decode("".join(_REALSENSE_255_BAG.split()))))
    return path


_REALSENSE_255_BAG = """
/Td6WFoAAATm1rRGAgAhARwAAAAQz1jM4GRYI/pdABGUheVVyOyebqjOWjUCu7P0LolPWGlxEiyE0eA10l80oowlgmNpxeeC/Kefk+ABPSzAL4gN
OLI69IrSHRBJOBz9koL87Di0g+Kukb3b0f2yHQ+YrQku8RiwHzO4/ipmtUSPk7F2NNfa1ooZXRhvPv9ynuVuM8YPlG3QzrcOZl6tjoAjR3gqnZQt
6cWk1Ih/EMTDpBMp2tkskua8ZjK8PJzZ6LIXE0tQu6cM5DjISl+QWuugOcTklqcfiuVRGmDs90uFSFkwdz58FC405++sqa3WSLh3S20xmNZTZy2P
UT5Uy/RVP1QeyDRp/jqPlh6seKmojwiE7hUS/wqhTl1aU9/lsqjYz1OhwSQlGtAehvNBegyUFBdLUUc+boPxeWPG7q30tOdQu3151pAdccpcXk3Q
F/p854/N/AUigJoDF4VsvQ4NpHGGBTaJld2tcoSLreYYsgD0Emw8nJj2+OzJ+hYFYaWFPQfmZOaBgueIC5spV1HQQUbv7FSJczXbGoU8ymVooDSj
fbYTXI51ARLzrVqc7TXO9/zioLHRVdwkN0s5Ho4G8m330LEup6sx8eTj0FdEzipaSHs8g++MMlNIYVma3N3sflJDvjGRuABjpspirgy9TQBQ8YAW
DxmtPO2yN8NxWIhZG6kSQjA0Cah/NDVihh6U5goqmu0Ez1Ay0kcI1GBH9raNk5PW61cnZco7NMisFyKRPRKiudmjt4Ca8UMNP10CXEJ1TmYFJqKH
tDsaKAQ3RFa+w5Y+N7PjJat33ipSzFL9LaXcQ/jObL3Mj9gjLypDdQ0DI5+QxCiUI7GEuHHEPuER2nPXlBuQSU9a1sB4FIpS4TdzcGiKx9KuXQnK
03+d5M6YtcYME9zoR746aL59t3VIUeFzwRJxLY1IN0Qk0iORzdfkcEylzoibNJtpl4gUfRuoWLXEikNHk+zut1Pwo0nZH4EmDBVrnu0P2dVdw69z
f7SkDs6X29hMeO49GIQT6CdyRNmoPl3PO6zZGJfCdwZPSsiaVGBycd+JGdptS0Igz5oldK26C/237uMiKA5HOL129ySr8aTMqMm7Ceb8UsBlV28B
T/sd/9VUWpMBPihLc5bykIGzCEeI7fIsZwqfGjsZQUzo2QvZGfZsF9QQglE8ZITMvD0OwCZoOVnWauwPVrhkXMbjTsNLqXEmVyXMhJCXnhmje/XG
0X5ppsfAUOZj+zPcc62BhgoxFeLki41dM2LkOsBPfCivo8WGdKZ91gHRuWIZD/Xwj5CRyiAdjCTmsQDNbULm/Yv0evJ1zJlpY1fCt0Koxmo5c+qP
yr0WI68c38/ZqEU3pYwUYUIMucNF0em8WC3G5Ry3qeVKg+qYJh0KA2KQnCyTEs1ulIquHYmHami/TWlu27T2rEMrto6OCOKZ5qlQOuIGQVp/aiiF
WFbJrfNPtN1DuoUtTV7up6kohdWwmO+O9NljXWyV5mwVhPIl5fpRjEbf4DyOZ0NlJxftsWKxqP2hjfG6TK0QBmATvG2TwwIcouNoM5z9gKOh0DN+
d/dby22T7dQFJKhFmZzMKaavTexfSs8TJn2GP4M8aTkDFI3wfprs/dAWfbaIl5dI3VxlUX8+tQASgYYK2YdnCFbDkqION20BWAVu9bQIpaFuDZmj
2HGQVa0Yht01nE4XIJeTNhHp9OH32T5KqakrQg03AhPEUhxa6sq+9XyxdiaTcOCj6tyQAeegA55RiCPi1Se+f/hOsKgZx3H/hjTHrsGOE/KZG8cQ
qOqJm72kJWdinG1FpRAtdO0pE1g//Wq2SYXOymfbcUa+ahU2tXZ38gbNJ3u8vsjhn5lTT9bVsYLJYkmkuCqAUOyueUWHLAL/OeDHCeYNDRMFMEJx
pBj0jEGfdPJORfytLq9H3yjm2yvQ/ffyb6aB0KxUEROYuby+p2WmGifCU09GpRlLr9cFct5UW2P0GzvX204CYnh+mWim3WNvZ3w8jmQGKG7n23Lq
vhPdBYE3WwXwOw5V+GB90nTk0H6leuXRAwkDLOpelf5CD2NKZNNan1+JLPi1Ce+QVFxp16rX3b2nvDF3fsKNexONJ/R1+suR3ts8LPXc6m6fk5xy
RSb1CN/cWnmVbWNF8aUbXGRbEmXNBLkuz4YArx/liA/Q2Spui3HhexOtpSdnSPc9TRhgaFg/5MEe25/AEZa6nL3Lok8j3qAkcYA1NQHoz/Ut9So9
HyJJxC/kTedCJ2sMdyhIBFlBGK/FS6Uk1dWK6s2lj2VcyuVFCdval1WP/hBsCPkmERKS5AYxlExHPT3Af4fZsea5iW5drUj1Y96KXMOcPnc8siIh
9bXC2L0scyLRKiTxxBdgf89Ia/ZRT10Kd/ZZWZlVi+gciQyXcTBcGCpoXt7GbvSVyfPsw51s1N25Ee4BbHd/l4EzDGzqZnrWi2Rmh2vR9iqnCdVc
7ALxzg4ftxunOvG2jPTOJnj54GQBx0V4lksTYRFs4nMdotovur0OgYgA976cFQLDxag9bB/YQioRdQYnwIpX2txPJT+5TpZ/FBPpOB8vZ40rJrBl
TQ1k+2uzek49hJ+1YSRzONbyehcex3penQShWUMWIRfcS69U3NADk3uWgc/nGupFg8Lg20RHtOGE/l7oKvX93aqUndngwAQ9i51LmPhR/tPbZGpF
MyBpkOwsndr3YbRTYB0A1dBJ1sWPZAOXT0N7N3zYQPv05wtZ+9QBOzSjXQaGmWWNHaEFte3IWE79KBie7E4tsuDOa1+v3Zh+CSiRFhRisEqZ8m0L
bNLcTWE38I50SInNmcwcQt3lUN8vmGXeKPfrSeJdM0WQ/I0tC4r/zfk7WJ31YzUId5azfXucEoBzNoOdoG6QBSGU4sjLX1bFPmSCUEOuJVG5bQU/
cXdiy+pBwXJwCfSBNsVZE47Ia5a3+Bhiq0mhA/GZgr5OZ4l+34+L4pYWrCd08uNYuytPvhsjJemoKijDaKflpx5hCn+vslPmSdx1OyxtJy8ZAJSa
d6sJ4cgLb30EanaW2ufrPfd0iEro/OXNgCvTkqk6DrQwXr6Iv8c7DwsnId5RHZlRdX3YCUe+7+t9Srho2uLy0/kVadgaCiE68PVinkVpR8FflhTP
OBQAtQxhoB78jiZscdkKjb6fUd321tMTTPrbSAJh0+BLVs+S5wsh0NFY8XYOcb6VeXLnMSBSNez7Vo6h9wa199pdgWWk5HhWh5KBm1Db4eF5sSNZ
9OKH9fmrG76BTnJzht4uhMHUdIin0sNI+VKZ7eD6XZDQKsLKVvHbyowTqZ3bmTOOBgWSVIVMyIERHdhiyaZcggkvP9zSXcKELcIYTQZOBGMZW2zq
FLLH75x2V3BfJHc1VDmsyBySOPruZmDc9DEj1WklqX6xKEtpfoewSgrYeAF3Z2gk3GbY+uOXaAvthJYzMy9PFuLIkTLqj3ndhkVTBoZjSBmW0X4p
ZWg8/caRDs9mum+F2MZ2aZMkSQQIFU/8yeQb2J/x+4si6eXSp+f690byAv56CI3TJF4PJXBNhEWBInwWxZNbrui8NKeA1WtMANdYBwKZemBN3SN6
57e2nBvf3EWu/9WrKyKNaUUXtsVzfAP2hzYTULyLwvEZDnU1DIPq/b4JuEHqvzEVyqfi3+iOJsdrJzF2rYufQJOc4InCECXCDTBLXjglhOmzzqzt
cY6TNddLQZBUwj9z7wqqZ6h/PfZljXrj2vaBO2Qg7jXDjLerw2hqlqvFICcA0jGNvVCM3SOgbcJYJK6HZFSkv5bDUF4TiRuGE45CcNly5/9l5H77
GT5K+pTICLCgRXbhDp3EFyt5I2FCOeOtCb+NKJz2WNmYizK8TnM5tKa6pH8SWzcMq1VQbPoa7CZz1Rm8vCICQ6xa2Sl3T7wsdTgQgK8i0FgALXSN
lXd3m6jJOxR5wWRnxXeIinHatpDkNCnOmq3oDS7C2tQT6ZYzRl6P2hrOFwkBzA8j9b+UX253obJ6BCmWVZrRj19LoT+z8Z7Tee6bdI+7WWT6Mkp6
MIw7WX1M0Wd5KBX64E8+QtmxnSmRVwf2YTGuv0TpPvcz4DWokaJXPY4psyV2QoRB98/0ieITdUmTCThylN6fweVPXV3mNTwYI9MGjABfG52DUmVc
iwQNjfGnH2UggfWVnjmvSzlKZMXJsxqnSvhXYSr2ER1IADNyaI6Y/zsEAFhOO+7X5SHZO8pZTzlfEVl/XsXmsbZJAuKbbD5dZbE1Vkv1bKdnVkPa
o0z00yoCSDpJhgDJFZ9SgUT9q+zJvdx1RL9jnnfT2K5JKhuOBycA681/9jK48Ujo7IdLOPXVtRt24Toh1SWFFSirLCxbbQjhyVYIKg2Qw44a+DtR
4yPO67pPSHRrGkkyjQj2rIgz6wdfvian1gP+axMtqgmfWJ3ppCKAIlzCgNLajTzSiWWhyz0QLUTQS7Xr9oI4JrdizMYzt9LDpViGjs7m0HuYUebf
+bIMb8oAsLEt9Tl2OJDE4AHxqeRLusx6TM0Cv8Y3s9+0yjhT/XV6hIb7Nbv/kJ2Rmd/oIg9n/0phCTqLcF+tKVmewAjPMQOK84CfIXyXPRe4RbfK
OtCM9X7tPXcmAqOPSaYtS3Ahr8nE1wx9CdlbD4LxXEavNBd5sEeuYAyD2fvtI7kOT4q4RJLhyGzpLciySq3rylAphwj1yvRAI/ojBdUJETCsWXe2
qe31bjQODxSJodgi8orCJ65O3bVnPpGl+9L5n88dqHuYxMN2qOhI+ZYHEFu/eMXUNx9K8S6Wm+weT5QIrXnCcZ1NRW7nMnIjpimPETe7k1Zsm8E3
wdvkHdsb4I5v6ZYiQZIADXoGoexghv+d/FHZoVPjCnsq41U9+sEz64GuBJ1ImbzePd0rDBI2CJXqopjBiWCpLv3RALMmPqwb9SkXUSFi2KG+Eh42
2Q0dERcNwTOnZVuq0FeFL/FdpSZYyOWtIgCdoaqcqZPbkBX7BGjWQ/n2r7tAZyucz5QgVbcqv64PjmvfckHRejghmQEgisuyQADDlCJoRczvy65R
OiWaiaLcLxT5f3rLCB82PfLaFqbb0zCJWvbJ87bTafIq4UbcZvWKM+KHbQGWx1+vtsD62ngxaNs7tKr308+7VlTDn/OT8BdO3CGESnLEjtB82LTL
FgWesQQ+tD2if2eYj/a1NHnMdzNbdynv13wKaFVCyftO/br7vz3i97LHi10Ph3Eyx3I1KHDeqvrtfSY/RpD6Emm68x0hKkS4aV2I7t5BL29GkzIF
Ps+Qhm7nqbtFqAMAZiuw23wZTIL30O66UemBtetbRid4r4h4IFd7apBzF14LilymTGJws7tCtceQr/J0/qCwd9fL6PGH3OfKd64OHYWSFgvYBfYK
oE0C9cuJJPGWbHqYsrKoZ9MLL+ZWSmT6jB7VavmpFfH22tYjKyuPJE9PJm6GMBn02mxG+NQJbf/xnwLAFhtJMsU8Ze2SJk4lsl9AETPJgWi6ExBL
WtTkLvOH2RnpqGZpCzgSrz2GVceUU+NZxjMW3MgKosI+XCLgj1fffgB0rP9aVrPmDPXGjGPR76EznBCnMgVYTtMOBWs0988SCiaKKbwQgBZ/eogP
mDVkw8rHeF4YXNdKFwBiEMOLPE9FajIEmHPE+aZE8D/CnZrrFon4SemtbEr1LKAKpe0bSWUHtqn64T3H/dlem38avbUK3lMIwj7MsYEp/vc2CrE8
uQchCyRo2wGOjeQkHI+19UKQGeAX1OOd+qQo1FrjcP6QQ7mzurqXo1F1gLJZGqKvWCjOdqHvsTctekzommOXY7iabf7MSO8oA6/eUaQQLp1kbGy5
Og7dIWguZsO0nrYhY2nebJHTXRlQl/Qye2ZlTVJ2XszZ/n+XyfStxoqouCSTjzTAAaH8AsdcyUKHOyBekV4ZFTzE3+sTJuaQZBrlH05tbnRMWQAs
l4042jkaXdn9sVs3uKN1R1mhjTLHs4pVG+bszWfBHHCvVk521CiNUCntfbK6mz9WMD+qZWZ96PQpLgip6lfcw3kMalgXMq0KVqv7iVr5SD6CaWD4
kzQttPtsx4DcnKytIvPf2KhglNSOSzQ8exVOgWP1WsZCgnIHaeh3daLpfXXGUwscGielIqGD0T+ivWhKyZ5M7SW2+nEkdD2nQvML/45Xq5UylcQc
/1KYggzRmGQFPQ6P373z7lTQgS6869kglyT/sA8NXwgWoDEKmun555l282hVYO69uEnJb1Q1XK3S/IptcLlsIvFwdsjUaceobiUuZ/VmBAtkioob
oTnihNxbE7+LZM6BfjDDjTckzyKZHhJa2vR//g71JggYY1fbQ9Jf5xaxy10Qi5/aZ+a0FYUs4cbSZsUruc0NfW5LgFzHSC1XIpS8crTaGIKz2lSm
+2AOdVHkZz1dOfeWvLuQKm+QHgwHEJgL9Ktf0FFQzOff8oZeWu3NbOPkH9teKY9J1acuH+TjI5R7076Q7bIJINKWNuYA3jQ87YfqRX0QHhKZuOcX
cNmQ0LwP/UMa/vMk39XMavxvaBUYmFK0n3J3wX+pQ2JFqweYWdtZ0ORaPcqOUQoT+i1/oHjRi7OSKiopG4S1enCczf8WIJEZtBPax1uqWlHbpB1y
bYeyLHYvcciM0zjyQvpDToBVTIgiYZArXEs2wmmR56pVMgWpMkS6PRNVdqz7vgMJXqSpcqmb5z/af7vebkss9Ebs8Sh89hC/KZxGw3m9Y7SEhfqP
9i9jWVxtWX4i8fNjutxVd+GBTKGMT4+9YvSzGX7++gHzZWJVgeNlg8rNOKTBx2rupcepwKDp9wtueHcUO5DKh9JYfPs+Bh1BHJpKgb7mOSPHr8sT
19z3b7vL2bMsUMnFSArwMRdcnyLBMZLqxYd45ZUppqrn49Rz5u7IYQZ7AamfvJF/eY7mHGt9NNP6HHcHsEmcmat5Eai18wS/xcVa5NpdxWtkA8v2
xploHdqOXq2CB3x0KIjlat3ZJjoTLKgnRcNAHFCu5kKNkrJYd9NSbXsGQHJ1Qt9U9weVYbhN8mYZL702RX3A8gemndl+FutqGTambDSQOGhbHbvP
oH/IY+eGHTQcynN0J6r663e/24kiIMfQNqQFwdeOvqOoNrqW0abOEFBCWzqdw8ePam+FFDbx02GXqIbEN/dc4yJYD7d1sSko7ijx2VT3a0R6nL4r
d43sGp8UuBxuqOJneL7M7OqFpJh8O9Pjv7yyYx4U+2szPF1LUAdTNM7+autzzHWxyX1VTPUV9zGaMFcbcwyHQKp6sbTROPuBUHs0ywXkVFs94PZq
/1Zmhs1kr5mZyP3z3B5fN56r+85x2jEvi+lyjDunrU4CCY1Ibvp0ZncRDMXAWqQG+FoDITHJvH4HdBau/doHj/899W/v3tZedAx5vp/sfSK/3le/
/BA7IOuZo6gRyAcaD1FbFC2fJzf86Z/XEAXj8v3QtXRAkE1igpB3MuJzqNISjVcVW97jomgJ2rfSycFV12L91bxCk4/M0Rd4ZKZwaMv/V8hMGLqO
bCSvmBN6ZFasEIX20pTgTsWd88T4ZWB3JhWXD62MhTD3+Qy+b35vT+sBG/hViuxWx8AmitmrhjFGnN1VerC173NgArPMkl48RxlLOMlLaq+OQ7Hj
Zdku29On0ZPWRgMN0keOIYQQjCuahNu5iUxh2GBi2HneKWWjXgRi93Uzs0TQC29D1bn9bQSS51mzCDhoRUIZl4MFtQjd/KOScBv1LOanVJRtDpdb
kfVQnzj4AjTxXSMA/68Zokr6ugfbMrSimgw268mkPjUBjC7o9xgPQLz/0KJ4NDwSjeIiUrZvjemyDcqccdOGs32aL5sZqxsczKaepqffVOzmHbMW
CPkJFv2k8jNmb2e0oYfBVh0u6biJQkueaHrjGPlxtHGybha46nvYVEbFjMps5i+X1WBB3caWQtUibfXimCMgmTRtRdMfa04RwwkBeM51Ddgr/tsA
kRC7+VW2lhFRhc3DkkPrES78FoSt2tP3fS6pQVI3JeAn9sd06xlLhGj4EYGN15+rAzvtVmhKIkVpklRonuwZyY+2Yqxe54lAurzqvshVu3sqPHxr
Gb+JvPZkPz1/2IkhIcEf3xMntz/t60PIPjJEfJ4Hr+RljqK6BAPWSzj/rKYbGpkE+c7PmK+XlCVZOBy4DgNtPC8nmiK9IMMDkIK9Hrpccox2r3M7
ONUiyoXB1ObbWn7CJdZr4bjdugpEaXW8Cey4iz9dB61yxJ59q9ykHLuuiDqgki8pZIciezyuLobcpoGr/C5Hi/PVYGtbdea7L3lMGlQgL84p3wJR
SvgoHayMOyTvKHe925Htb/gfUYwX0U+TlYxT6MDWaEJR1Nzh5kfL9Dy3AI//EORAkMUOHsSFbKhFTxtMBoC7AEM3ztlcI2XGXjPjuhCWUmmYRqaG
WycEM47bnuf+h/uCwqrZPzq2cLudAufFskYVonHfjzcPT7gd5FFU7ey/4ccxjDQkIIaCoI7Z8B/28IHP4Am/lnaVdEgPAeKSgfhgh8/z/KZL2ANN
pkHiikTkGAmZAgwc59BR3XL3rX+SyAImd5JK1PdUkCk1TJG5PB3dMMMGfrkfo4ofxQfKeej17MyvN4E0fNMJxG5/a9pObVyMbdn1tYhWmh1WcXY/
+C+aZTwG82JR+U10MBpiAEBOzwmgIJtUEn7XGZWm6PPr0mqU4rBQlEe2UbR/WXU+X6BYhPqoY/EYCPGA9mc0Hbq2K/yhgV3Qa7lWAeDuzqW+Ursb
8n/YvoHIzWjnq1HYa0Jhq0g1VCTGwTt8wzTCzpKzzQeICncD5wsDji7KFIkJ+rsuBSHW0b3DaD2YTMn+4tVwsFKnuyp8kDVFbAR5VGcRjI2l7g7H
l4LeDJKer0xAVCLeXzvQ9ymsWSfDtceLljKo8M1K2LAQ+jPAVpon4sautBPnZQVHMzNPtybq+nWzf6njNEZaCTPUCn3KgwOCid0B3smksdtyX3d0
iFfYcDWWBhAbdoPdw1pyHZL/otdNUdR2y21HvRYZvT2i4y7HuXRTfq2DzqL8p3iUnd2/JIqKRseZy5yX5UR2pnR/IRzaftw+foXhNyU1yhragnFJ
e7/muctGymx6FknFWlE7e1hR2bBaJOMyo7GeHd5pphwYwQaHaFFSfElACI6VuJuX9r4s00sK0CiHLHmkS5NhZtuD+Btb+71ZRWbz7aXnUQu5hpCe
UBqFcl5FppAWYQh33l2k1wwfOgQSA8r8f8XshKb81bKq3BRSbMnw9ZEguP24iDy7qGj8B3O2XO8BeNn9qxzQZr+MNei2U1z0GGiPv1f98lSTzShM
9IjhRw8U5UbpQYBpCHoEshhwAbKtJWqTbRgl5dGL9PtDtyZhpWaA4WdBfove+1Br6kZduVsdi+LIbF8QlaU60JxoAx9k6x63eSHIzhY0A7AATslM
WAcgHINVBrmGpX26B3Fk0zKD0aladU85E2LxEqeMz+V2UhVCqgGZNbfeB1Ngf56SPeJM6IqsRtFFoYcNcMDDFL2/A8FMpT/lI9FqwZBUpwTuSFXy
Mv4tZarh9uY/mZZHPuVkmxiDnZQcz0ICkYsO7uFNhqEpmyBjb/vrmPfAc3MP5cfwgnuNUhTfmQqRPn1b43F9t0EgC/7y8vQgFeQdigxaS59qxZQe
1E+ljTHoKJYGj0Xq6HEBVhOBXlcqHPexAYJ2pSY0l9cBG4CELJT19UNQkspDCPEbhZAevxyALgl9EZQKvIUM3rFbR+9l2kF6PxO/2MxCfTDhQnvX
guyhJK54BOMuUKIsHTeodaWSfizOeW/I1zkO+v33DVkUn4lRb4cWRk9z6caoPO25OR99e2XnFuOwsnxI7pSv8ngMhKW5PuQxh+qUBh6X1Qbox+lo
aispXNT0zNslzo+iXVoge/vdgwL08kTyIDldfEWahLeb1ql67yN6s6oZN3l0qIzZnRgl/3DohWlNRv41S8k+2ybcSZGL3hjm7A/KUu96JpiBr9Nk
vh86sQPHlzcmwMsgLL04PNa1DoCKGuebcBZEBqnimBkDGzpXnlW3Vyfd0WZkImPF4wzOKCbcHLMsqORF6e+K2chLgm9H8a0jHVe022l7yzyo0/Om
SiP/CujRTyLvshdtloktHnj9K4MSKyB/RBs+Tqm9pGhjCU61xA4aJkT8jRkNF1/VrhS4BHGtANF9V4bm9Y33qdqDh86oG1t2gykHWv9ozC6Tc9qV
2aTWVp1DjknVFYldbOTLcjDyr7R+rXeO/GMyycMhPDXSxGDzDBUxV4ZG1kc4vNSQTh/0xuWgepiaOwURVRyZTdrCL4J9OxARoURqRGEjlegdAcfH
5+4U7NfSD9DPXNIVBuvHEALBf4f3pwM4k9Cb1RwpPGSN384OD638JACcilPYyTD75js93wTQgYR7Nz77fHheCYmmep6artNI0l2ZacPm7J4eUAbN
c8gfHYaWFMKrSm9gZtBATV9iKdRIFjqVuinVYFZOu79TbYdsf+v7+FJOK9czMan03/FhG/EzQPLFUrHjplRrz+s4QCrO87k+EzuK0tj1255c5hKE
lXcPAgiTe+gP1pwKH0ZRtV3zaCZTp0H+0TZFzDO+YyWPrp1oxvVOJXe4jtbvbvSFCX3Zl3jsaQ5CCfz4QiSf6iqJr6Qm4ZyKjsAnxaqiMfb5JdKD
I+poUqgW3xwqf9JbLY/I5l8DcoORnZgt0xZ4eaos1ltJXh30wvh0FJOw3GMZbbtGiEc7tiryP07L9NSg4qft+MX9ZKiIuChNwypUCjkilVd8agax
ezq5cH7wcg5EfDBtsewnLgzLYK8rXu9yl3xXe7qwtUQKM+FryqkphbPjXoSwCW/ncDQGyyprDgRuZgWzby1ZwTQJNIffTHEZcXaaZli04KKkyM7f
LRsVzHdLC+3GCDwVrSkREE6gyw7RyLjvSRamwbagLz6rHUfTjGg2r50d759K6uQJRfXc3Tleo3LBPdIw6G4KsXrFYGV+oEvemXeXab/+hBW/OvLL
/UUwkMOBSPpijfQ6lRKtKsAjLZsRCLV970FPDN8cVeqo4MMhE06G8NV7ujGHaiXiHvOHKOdFOuX3ad4D9OJxaXswz0Li0a4wxyHU0YcuxF3Ql9mP
8cXcqgYVFWaOmTROVlTr7DNceC7VP9GOWRgUqSxH6+AeBqfi+UQW1YXjL/oCFtJB+wRCNuBklJJezdoD3j3PaGi9cTQcwK7n9fM9sFjCVNhzs9nq
vzEB3dLjQ0qeIMekG1628ZUgbLfm5uB77KWHmWVwC8IoA1vNtWUimJTDwYux+w8LTVq9PM0piK1wfAzz4TyxTleFRiF04/DPe/n/ehU1iN9eIhDm
9DCoMhfIH4HrMxcEkkT3gXGy/3YORdehuZUDB41BI+Z/qqY00S2pwmcgsZbt1hkGzS22dnHhM43BG4/LVNamzl+euwLoZKcyz2dE2YnBnYPVm6LE
eKUD/z7qKV03uzr2D7xK4+PtjjrBkxdy+o5tMKS7OFO+FcviZDDMHVIr6Nm9F0+8srqFkedoKKTZyW/LGuHMGulbZPNlJKsaoKh/IB0N2nRCCuB4
h1pryQPy5BDxbFHVwMUmiFJTAUqU1K3HScpe7DsOtuCXloKEpUOcxTkk0/SnZeYcxb+KnscElrJKmk1ot9R06HZHNbv7VhlXN2EGPdVawXNYZ2NN
vps1nA2lydS2bScyPHEls9VfLbxqBxCMATu4GNhjXG3F74Kj7ssuJxfVEqBKIhnnwOd9chDkxlOXnUifIFEZ5wiTUqFJP12ultX2mIkEssH5Xfo7
1HdJMvINZzXDpQmwDxhXFaT8fcSSifHyGwxguTCfFQqoYvs+sO9nourhyJx8DcT3YI4aVZ1SMimEhapyu5P4svHhiVDT1gBxN644+U7nP/MYtgYn
2/8AI+7bPhNubFGVsx3m2sxsH8iatD58nY8jak9FKcFTcoIWScrjTfCEnM8xmUkdZtFqTCpAhNyLk5boeEedBPi3fQy6KkEyN037TpSR7uGf3iTo
Qwj7yyY37ee7GA74ctnVzphJP5K3cCYRH+3o5e0lzwghpsDNtMhZ0QZjwIPQt++zInBw/vbHbZYHO6kUmUdPg+WyJMjEzTeB8GvCLdUPu130+MGS
m7Z6AECaSt5KLPWzz/A+867OY6H4eQ0n0midWaUOMFLMWoIxEEXEaCBZBpon6Tfkk46tdecpb80XXqe5iqU2vCQrsgtd9elkZEoikPC0lDfXNcfD
009bnJextQ+DuOkk85RVIWm4xkuqEGnvxPlbJQ8E3kE0n4JunQfH4jgX0yjfXMt80wG9RhyniLW2nb0jSL2ENqZGPaKRnau/PaQIGVdc2nPPiJxd
DQAAAKbkGr7DxSoOAAGWSNnIAQChMhK9scRn+wIAAAAABFla
"""
