"""`koopgait import`: a RealSense camera file and the IMUs' own export files -> a canonical recording folder.

    REC/recording.yaml   id (REC's name), test, participant, intrinsics and depth units from the camera
                         file, camera-to-world from --rig (else none: the run measures it from the floor and
                         the walk), IMU placements,
                         the IMU clock offset where given (else 0: the run estimates it by cross-correlation)
    REC/camera.bag|.db3  the camera file, hard-linked where REC is on its file system, else copied
    REC/imu.csv          the leg IMUs, long format, rad/s and m/s^2 (perception.imu_formats)
    REC/keypoints/       copied from --keypoints (in depth pixels, or with --keypoints-in color in colour
                         pixels: keypoints_in in recording.yaml), else detected on the camera file's colour
                         frames

Nothing of the vendor files' metadata goes into REC but the segment each device was mapped to. REC is
written through pipeline.core.outdir.OutputFolder (staged, then moved into place only once it loads
back as a recording); the inputs are only read.
"""

from __future__ import annotations

import logging
import os
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline.core.errors import InputError, quote
from pipeline.core.outdir import OutputFolder, link_file
from pipeline.core.records import SENSOR_LINK, TESTS, ImuPlacement, RecordingMeta

log = logging.getLogger(__name__)

CAMERA_SUFFIXES = (".bag", ".db3")
PARTICIPANT_ID = re.compile(r"^[A-Za-z0-9_-]{1,32}$")


@dataclass(frozen=True)
class ImportSummary:
    path: Path
    n_frames: int
    duration_s: float
    sensors: tuple[str, ...]
    camera_linked: bool
    """True: REC's camera file is a hard link to the input; False: a copy."""
    keypoints: str
    """Where the keypoints came from: 'supplied' or 'detected'."""


def check_participant(participant: str) -> str:
    """A pseudonymous participant code (letters, digits, _ and -, with at least one digit, e.g. P07);
    anything that could be a person's name is refused."""
    text = str(participant)
    if not PARTICIPANT_ID.match(text) or not re.search(r"\d", text):
        raise InputError("--participant", f"{quote(text)} could be a name; give a pseudonymous code of letters, "
                                          f"digits, _ or - with at least one digit (e.g. P07)")
    return text


def camera_file(path: Path) -> Path:
    """The camera file: `path` itself, or the one .bag / .db3 in the folder `path`."""
    path = Path(path)
    if path.is_dir():
        found = sorted(p for p in path.iterdir() if p.suffix.lower() in CAMERA_SUFFIXES and p.is_file())
        if len(found) != 1:
            raise InputError(path, f"holds {len(found)} camera files ({', '.join(p.name for p in found) or 'none'});"
                                   f" expected one RealSense .bag or .db3")
        return found[0]
    if path.suffix.lower() not in CAMERA_SUFFIXES:
        raise InputError(path, "expected a RealSense recording (.bag or .db3) or a folder holding one")
    return path


def _keypoint_files(path: Path) -> list[tuple[Path, str]]:
    """(source, path inside the recording) of the supplied keypoints: a folder of OpenPose JSON or a
    keypoints.csv."""
    from pipeline.core.recording import KEYPOINTS_CSV, KEYPOINTS_DIR

    if path.is_file() and path.suffix.lower() == ".csv":
        return [(path, KEYPOINTS_CSV)]
    if path.is_dir():
        files = sorted(path.glob("*_keypoints.json"))
        if files:
            return [(f, f"{KEYPOINTS_DIR}/{f.name}") for f in files]
    raise InputError(path, "expected a folder of OpenPose NNNNNN_keypoints.json files or a keypoints.csv")


def _detect(frames, detector_config, progress: bool, staging: Path) -> None:
    """Keypoints of the camera file's colour (or left infrared) frames, in depth pixels, into staging/keypoints/."""
    from perception.detector import detect_on_camera_file, write_keypoints

    write_keypoints(staging, np.arange(frames.n_frames), detect_on_camera_file(frames, detector_config, progress))


def _check_clock(camera: Path, streams, camera_t_s: np.ndarray, offset_s: float) -> None:
    from perception.imu import clocks_disagree

    t = np.concatenate([s.t_s for s in streams])
    t = np.array([t.min(), t.max()])
    if clocks_disagree(t, camera_t_s, offset_s):
        raise InputError(camera, f"the IMU clocks cannot be aligned to the camera with the given offset "
                                 f"{offset_s:g} s: IMU samples {t[0] + offset_s:.3f}-{t[1] + offset_s:.3f} s, camera "
                                 f"frames {camera_t_s[0]:.3f}-{camera_t_s[-1]:.3f} s; give the right offset, or none "
                                 f"to estimate it by cross-correlation")


def import_recording(camera: str | Path, imu_files, out: str | Path, test: str, participant: str,
                     imu_map: str | Path | None = None, rig: str | Path | None = None,
                     keypoints: str | Path | None = None, keypoints_in: str = "depth",
                     clock_offset_s: float | None = None, detector_config=None, overwrite: bool = False,
                     progress: bool = False) -> ImportSummary:
    """Write the recording folder `out` from a camera file and IMU export files (see the module docstring);
    `keypoints_in`: the image the pixels of `keypoints` are in, depth or color."""
    from perception.imu_formats import load_imu_map, read_imu_files
    from perception.readers import RealSenseOptions, read_realsense
    from pipeline.core.recording import CAMERA_FILES, META_FILE, load_recording, write_imu_csv, write_meta

    out = Path(out)
    if test not in TESTS:
        raise InputError("--test", f"{quote(test)}; expected one of {', '.join(TESTS)}")
    participant = check_participant(participant)
    camera = camera_file(Path(camera))
    imu_files = [Path(p) for p in imu_files]
    if not imu_files:
        raise InputError("--imu", "no IMU file given")
    if keypoints_in != "depth" and keypoints is None:
        raise InputError("--keypoints-in", f"{keypoints_in} applies to keypoints given with --keypoints")
    supplied = _keypoint_files(Path(keypoints)) if keypoints is not None else None
    inputs = [camera, *imu_files] + ([Path(imu_map)] if imu_map else []) + ([Path(keypoints)] if keypoints else [])
    mapping = load_imu_map(imu_map)
    streams = read_imu_files(imu_files, mapping)
    offset = clock_offset_s if clock_offset_s is not None else mapping.clock_offset_s
    pose = None
    if rig is not None:
        from pipeline.simulator.recorder import read_rig

        pose = read_rig(rig)
    frames = read_realsense(camera, RealSenseOptions(image="auto"))
    try:
        if supplied is None and not frames.has_color:
            raise InputError(camera, "has neither a colour nor a left infrared stream, and no keypoints were "
                                     "supplied: record colour or infrared, or supply keypoints with --keypoints")
        if frames.intrinsics is None:
            raise InputError(camera, "holds no depth intrinsics")
        if keypoints_in == "color" and frames.image_stream != "color":
            raise InputError(camera, "holds no colour stream to take the lens model of keypoints in colour pixels "
                                     "(--keypoints-in color) from")
        if offset is not None:
            _check_clock(camera, streams, frames.depth_t_s, offset)
        else:
            log.info("%s: IMU clock offset not given; the run estimates it by cross-correlation", camera)
        meta = RecordingMeta(id=out.name, test=test, participant=participant, depth_intrinsics=frames.intrinsics,
                             camera_pose=pose, imus=tuple(ImuPlacement(s.sensor, SENSOR_LINK[s.sensor])
                                                          for s in streams),
                             color_intrinsics=frames.color_intrinsics, color_to_depth=frames.color_to_depth,
                             imu_clock_offset_s=float(offset or 0.0),
                             depth_scale_m=frames.depth_scale_m, keypoints_in=keypoints_in)
        target = next(n for n in CAMERA_FILES if n.endswith(camera.suffix.lower()))
        with OutputFolder(out, "import", inputs=inputs, overwrite=overwrite) as folder:
            staging = folder.staging
            write_meta(staging / META_FILE, meta)
            write_imu_csv(staging / "imu.csv", streams)
            link_file(camera, staging / target)
            linked = os.stat(camera).st_ino == os.stat(staging / target).st_ino
            if supplied is not None:
                for source, rel in supplied:
                    link_file(source, staging / rel)
            else:
                from pipeline.core.config import load_config

                _detect(frames, detector_config or load_config(None).perception.detector, progress, staging)
            recording = load_recording(staging, camera=frames)  # the folder must load back before it lands
            summary = ImportSummary(out, recording.n_frames, float(frames.depth_t_s[-1] - frames.depth_t_s[0]),
                                    tuple(s.sensor for s in streams), linked,
                                    "supplied" if supplied is not None else "detected")
    finally:
        frames.close()
    log.info("%s: camera %s (%s), %d IMUs, keypoints %s", out, target, "linked" if linked else "copied",
             len(streams), summary.keypoints)
    return summary
