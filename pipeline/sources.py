"""Open a recording folder, whatever holds its camera frames (DESIGN.md "The recording").

depth/frames.csv present: the canonical folder (pipeline.core.recording.load_recording). Otherwise camera.db3
or camera.bag: a RealSense recording, or, with ROS topics from the rig (config perception.ros), a ROS1 bag
(camera.bag) or ROS2 bag file (camera.db3) whose IMU topics (if any) replace imu.csv and whose image topic
(if any) the keypoints stage detects on, as on a RealSense file's colour stream; the camera file is
decoded by perception.readers, and recording.yaml, keypoints, imu.csv and truth/ are read from the folder as
usual, with frame i the camera file's i-th depth frame.
"""

from __future__ import annotations

import dataclasses
import logging
from pathlib import Path

from pipeline.core.errors import ConfigError, RecordingError
from pipeline.core.recording import CAMERA_FILES, FRAMES_FILE, load_recording
from pipeline.core.records import Extrinsics, Recording

log = logging.getLogger(__name__)

CAMERA_SUFFIXES = tuple(Path(name).suffix for name in CAMERA_FILES)


def ros_topics(config, images: bool = False):
    """The perception.readers.RosTopics of config.perception.ros (a RosConfig); None where no depth topic is
    set (the camera file is then a RealSense recording). `images`: also read the image topic (the keypoints
    stage needs it; as RealSenseOptions.image, off by default). ConfigError for color_to_depth_R / _t_m that
    are no rigid transform, or that are given with image_registered."""
    if not config.depth:
        return None
    from perception.readers import ImuTopics, RosTopics

    imu = {sensor: topic or None for sensor, topic in dataclasses.asdict(config.imu).items()}
    image = config.image if images and config.image else None
    return RosTopics(depth=config.depth, camera_info=config.camera_info or None, imu=ImuTopics(**imu),
                     image=image, image_camera_info=config.image_camera_info or None,
                     image_to_depth=_image_to_depth(config))


def _image_to_depth(config) -> Extrinsics | None:
    import numpy as np

    from pipeline.core.recording import rotation_problem

    where = "perception.ros.color_to_depth"
    R, t = config.color_to_depth_R, config.color_to_depth_t_m
    if config.image_registered:
        if R or t:
            raise ConfigError(None, f"{where}_R / _t_m are given with image_registered (identity extrinsics); "
                                    f"keep one")
        return Extrinsics(np.eye(3), np.zeros(3))
    if not (R or t):
        return None
    if len(R) != 9 or len(t) != 3:
        raise ConfigError(None, f"{where}_R has {len(R)} values and {where}_t_m {len(t)}; expected 9 (a rotation, "
                                f"row by row) and 3 (metres)")
    R = np.asarray(R, dtype=float).reshape(3, 3)
    problem = rotation_problem(R)
    if problem is not None:
        raise ConfigError(None, f"{where}_R: {problem}")
    return Extrinsics(R, np.asarray(t, dtype=float))


def open_recording(path: str | Path, realsense=None, ros=None, cache_dir: str | Path | None = None) -> Recording:
    """Validate and open a recording folder.

    `realsense`: perception.readers.RealSenseOptions (post-processing filters, color); `ros`:
    perception.readers.RosTopics (`ros_topics`) to read camera.bag / camera.db3 as a ROS1 / ROS2 bag; `cache_dir`: where decoded camera
    frames are cached (default: the system's temporary folder).
    """
    root = Path(path)
    if root.is_file() and root.suffix.lower() in CAMERA_SUFFIXES:
        raise RecordingError(root, f"is a camera file, not a recording folder; put it in a folder as camera"
                                   f"{root.suffix.lower()} next to a recording.yaml")
    cameras = [root / name for name in CAMERA_FILES if (root / name).exists()]
    if not root.is_dir() or (root / FRAMES_FILE).exists() or not cameras:
        if cameras:
            log.warning("%s: reading depth/ and ignoring %s", root, ", ".join(c.name for c in cameras))
        return load_recording(root)
    if len(cameras) > 1:
        raise RecordingError(root, f"both {' and '.join(c.name for c in cameras)} are present; keep one")
    from perception.readers import RealSenseOptions, read_realsense, read_ros_bag

    realsense = realsense or RealSenseOptions()
    if ros is None and any(f.name == "decimation" for f in realsense.filters):
        raise ConfigError(None, "realsense filter 'decimation' changes the depth image size that "
                                "recording.yaml and the keypoints refer to; leave it out when reading a "
                                "recording folder")
    camera_imu = None
    if ros is not None:
        contents = read_ros_bag(cameras[0], ros, cache_dir)
        frames = contents.depth
        camera_imu = contents.imu if ros.imu.items() else None
    else:
        frames = read_realsense(cameras[0], realsense, cache_dir)
    try:
        return load_recording(root, camera=frames, camera_imu=camera_imu)
    except BaseException:
        frames.close()
        raise
