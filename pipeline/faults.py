"""Fault injection: write a damaged copy of a recording folder (the robustness of the pipeline).

`inject_fault(recording_dir, out_dir, fault, seed)` copies a canonical recording folder (DESIGN.md "The
recording") and damages the copy in one of the ways real sessions go wrong:

    dropped_frames   a fraction (20%) of the camera frames is gone: their depth/frames.csv rows, depth and
                     color PNGs and keypoints
    imu_dropout      a stretch (1 s) of imu.csv has no rows, for every sensor
    occlusion        for a stretch (1 s) the person is hidden: every keypoint has zero confidence and the
                     whole depth frame is invalid (0)
    keypoint_swaps   the detector swaps the left and right leg keypoints in a fraction (5%) of the frames
    flying_pixels    a fraction (10%) of the person's depth pixels take random depths (0.5-2x the person's)
    clock_offset     imu.csv t_s are shifted by a constant (50 ms): an unknown camera-IMU clock offset
    imu_misaligned   one IMU (drawn from the seed) is mounted a fixed angle (20 deg) off: its gyro and acc
                     are rotated about an axis drawn from the seed

`amount` overrides the size in brackets (a fraction, seconds, or degrees). Stretches start at a seeded
time in the middle half of the recording, so the person is in view and moving.

The copy gets its own id (`{id}+{fault}-s{seed}` in recording.yaml), so stage artifacts of the clean
recording are refused for it, and `truth/fault.yaml` records what was done; truth/imu.yaml (the
simulator's IMU truth), where present, is updated for the clock and mounting faults. The copy is
assembled in a temporary sibling folder, checked to load, and renamed into place: a failure leaves
nothing at `out_dir`. The frame faults need the canonical depth/ PNG frames; for a recording whose
frames are in camera.db3 / camera.bag only the IMU faults (on its imu.csv) apply.
"""

from __future__ import annotations

import json
import logging
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
import yaml

from pipeline.core.errors import InputError, RecordingError
from pipeline.core.outdir import check_output_folder, replace_folder, temporary_sibling
from pipeline.core.records import ImuStream, Keypoints2D, Recording

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Fault:
    """One kind of damage: its default size, the unit of that size, and what it does."""

    default: float
    unit: str
    description: str


FAULTS: dict[str, Fault] = {
    "dropped_frames": Fault(0.20, "fraction of frames", "camera frames removed with their keypoints"),
    "imu_dropout": Fault(1.0, "s", "imu.csv rows of every sensor removed over a stretch"),
    "occlusion": Fault(1.0, "s", "keypoints at zero confidence and depth invalid over a stretch"),
    "keypoint_swaps": Fault(0.05, "fraction of frames", "left/right leg keypoints swapped"),
    "flying_pixels": Fault(0.10, "fraction of person pixels", "person's depth pixels at random depths"),
    "clock_offset": Fault(0.05, "s", "imu.csv t_s shifted (unknown camera-IMU clock offset)"),
    "imu_misaligned": Fault(20.0, "deg", "one IMU's gyro and acc rotated (mounting misalignment)"),
}
"""Fault name -> its default amount and meaning, in the order benchmarks report them."""

FAULT_FILE = "truth/fault.yaml"
LEG_SWAP_PAIRS = {
    25: ((9, 12), (10, 13), (11, 14), (22, 19), (23, 20), (24, 21)),  # BODY_25 hips, knees, ankles, feet
    18: ((8, 11), (9, 12), (10, 13)),  # COCO-18 hips, knees, ankles
}
"""OpenPose keypoint index pairs (right, left) of the legs, per layout (keypoint count)."""
PERSON_BOX_PAD = (0.3, 0.35, 0.05)
"""Padding of the keypoints' box to the person's silhouette, as fractions of the box height: sideways
above the hips (arms), above (head above the sternum), below (shoes)."""
LEG_SIDE_PAD = 0.1
"""Sideways padding below the hips (legs), and of the trunk box, as a fraction of the box height."""
TRUNK_JOINTS = (0, 1, 4)
"""Sternum and hips: the trunk, whose depth is the person's."""
PERSON_DEPTH_BAND_M = 0.5
"""Pixels in the padded box within this of the trunk's median depth belong to the person."""
FLYING_DEPTH_RANGE = (0.5, 2.0)
"""Flying pixels take depths uniformly between these multiples of the person's median depth."""


def inject_fault(recording_dir: str | Path, out_dir: str | Path, fault: str, seed: int, *,
                 amount: float | None = None, overwrite: bool = False) -> Path:
    """Write a copy of `recording_dir` at `out_dir` damaged by `fault` (a key of FAULTS); returns `out_dir`.

    `seed` draws which frames, stretch, sensor or axis are hit; the same arguments give the same bytes.
    `amount` replaces FAULTS[fault].default. An existing non-empty `out_dir` is refused unless `overwrite`.
    """
    from pipeline.sources import open_recording

    if fault not in FAULTS:
        raise InputError(None, f"unknown fault {fault!r}; faults: {', '.join(FAULTS)}")
    try:
        size = FAULTS[fault].default if amount is None else float(amount)
    except (TypeError, ValueError):
        size = float("nan")
    if not np.isfinite(size) or size < 0 or (FAULTS[fault].unit.startswith("fraction") and size > 1):
        raise InputError(None, f"fault {fault}: amount {amount!r} is not a valid {FAULTS[fault].unit}")
    src, out = Path(recording_dir), Path(out_dir)
    if out.resolve() == src.resolve() or src.resolve() in out.resolve().parents:
        raise InputError(out, f"lies inside the recording {src}; write the faulty copy elsewhere")
    check_output_folder(out, overwrite)
    recording = open_recording(src)
    if recording.camera is not None:
        recording.camera.close()
    rng = np.random.default_rng([int(seed), list(FAULTS).index(fault)])
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = temporary_sibling(out, "partial")
    try:
        shutil.copytree(src, tmp)
        details = _APPLY[fault](recording, tmp, size, rng)
        _rename_recording(tmp, recording, fault, seed)
        record = {"fault": fault, "amount": size, "unit": FAULTS[fault].unit, "seed": int(seed),
                  "source": str(src), "source_id": recording.meta.id, **details}
        (tmp / FAULT_FILE).parent.mkdir(exist_ok=True)
        (tmp / FAULT_FILE).write_text(yaml.safe_dump(record, sort_keys=False, default_flow_style=None))
        reloaded = open_recording(tmp)  # the faulty copy is still a valid recording
        if reloaded.camera is not None:
            reloaded.camera.close()
        replace_folder(tmp, out, overwrite, "faults")
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    log.info("wrote %s: %s (%g %s) of %s, seed %d", out, fault, size, FAULTS[fault].unit, src, seed)
    return out


# --------------------------------------------------------------------------------------------------
# the copy


def _rename_recording(root: Path, recording: Recording, fault: str, seed: int) -> None:
    """Give the copy its own id in recording.yaml (rewritten from its validated content)."""
    import dataclasses

    from pipeline.core.recording import META_FILE, write_meta

    write_meta(root / META_FILE, dataclasses.replace(recording.meta, id=f"{recording.meta.id}+{fault}-s{seed}"))


def _need_frames(recording: Recording, fault: str) -> None:
    if recording.camera is not None or not recording.depth_files:
        raise RecordingError(recording.path, f"fault {fault} damages depth/ PNG frames; this recording's frames "
                                             f"are in a camera file")


def _stretch(t_s: np.ndarray, duration_s: float, rng: np.random.Generator) -> tuple[float, float]:
    """[start, end) of a `duration_s` stretch starting in the middle half of the times `t_s`."""
    t0, t1 = float(t_s[0]), float(t_s[-1])
    lo, hi = t0 + 0.25 * (t1 - t0), max(t0 + 0.25 * (t1 - t0), t0 + 0.75 * (t1 - t0) - duration_s)
    start = float(rng.uniform(lo, hi)) if hi > lo else lo
    return start, start + duration_s


def _frames_index(root: Path) -> tuple[np.ndarray, np.ndarray]:
    from pipeline.core.recording import FRAMES_FILE, read_frames_csv

    return read_frames_csv(root / FRAMES_FILE)


# --------------------------------------------------------------------------------------------------
# keypoints: OpenPose JSON per frame, or keypoints.csv


def _edit_keypoints(root: Path, index: np.ndarray, rows: np.ndarray,
                    edit_people: Callable[[np.ndarray], np.ndarray],
                    edit_table: Callable[[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]]) -> None:
    """Apply `edit_people` ((P, K, 3) -> (P, K, 3)) to the JSON of frames `index[rows]`, or `edit_table`
    ((n, 7, 2) uv, (n, 7) confidence -> edited) to those rows of keypoints.csv."""
    from pipeline.core.recording import (
        KEYPOINTS_CSV,
        KEYPOINTS_DIR,
        keypoints_json_name,
        read_keypoints_csv,
        read_openpose_json,
        write_keypoints_csv,
        write_openpose_json,
    )

    if (root / KEYPOINTS_DIR).is_dir():
        for i in index[rows]:
            path = root / KEYPOINTS_DIR / keypoints_json_name(int(i))
            people = read_openpose_json(path)
            write_openpose_json(path, list(edit_people(people.copy())) if len(people) else [])
    elif (root / KEYPOINTS_CSV).is_file():
        csv_index, keypoints = read_keypoints_csv(root / KEYPOINTS_CSV)
        uv, confidence = keypoints.uv_px.copy(), keypoints.confidence.copy()
        uv[rows], confidence[rows] = edit_table(uv[rows], confidence[rows])
        write_keypoints_csv(root / KEYPOINTS_CSV, csv_index, Keypoints2D(keypoints.t_s, uv, confidence))


# --------------------------------------------------------------------------------------------------
# the faults: each takes the loaded clean recording, the copy's folder, the amount and a generator,
# damages the copy, and returns what it did (plain YAML data for truth/fault.yaml)


def _dropped_frames(recording: Recording, root: Path, fraction: float, rng: np.random.Generator) -> dict:
    from pipeline.core.recording import (
        FRAMES_FILE,
        KEYPOINTS_CSV,
        KEYPOINTS_DIR,
        depth_png_name,
        keypoints_json_name,
        read_keypoints_csv,
        write_frames_csv,
        write_keypoints_csv,
    )

    _need_frames(recording, "dropped_frames")
    index, t_s = _frames_index(root)
    n_drop = int(round(fraction * len(index)))
    if n_drop >= len(index):
        raise InputError(None, f"fault dropped_frames: {fraction:g} of {len(index)} frames leaves none")
    drop = np.sort(rng.choice(len(index), n_drop, replace=False))
    keep = np.setdiff1d(np.arange(len(index)), drop)
    for i in index[drop]:
        for path in (root / "depth" / depth_png_name(int(i)), root / "color" / depth_png_name(int(i)),
                     root / KEYPOINTS_DIR / keypoints_json_name(int(i))):
            path.unlink(missing_ok=True)
    write_frames_csv(root / FRAMES_FILE, index[keep], t_s[keep])
    if (root / KEYPOINTS_CSV).is_file():
        csv_index, kp = read_keypoints_csv(root / KEYPOINTS_CSV)
        rows = np.isin(csv_index, index[keep])
        write_keypoints_csv(root / KEYPOINTS_CSV, csv_index[rows],
                            Keypoints2D(kp.t_s[rows], kp.uv_px[rows], kp.confidence[rows]))
    return {"dropped_frames": [int(i) for i in index[drop]]}


def _imu_dropout(recording: Recording, root: Path, duration_s: float, rng: np.random.Generator) -> dict:
    streams = _imu(recording)
    start, end = _stretch(np.sort(np.concatenate([s.t_s for s in streams])), duration_s, rng)
    kept = []
    for s in streams:
        keep = (s.t_s < start) | (s.t_s >= end)
        kept.append(ImuStream(s.sensor, s.t_s[keep], s.gyro_rad_s[keep], s.acc_m_s2[keep]))
    _write_imu(root, kept)
    return {"imu_t_s": [start, end], "removed_samples": {s.sensor: int(len(s.t_s) - len(k.t_s))
                                                         for s, k in zip(streams, kept)}}


def _occlusion(recording: Recording, root: Path, duration_s: float, rng: np.random.Generator) -> dict:
    from pipeline.core.recording import depth_png_name, read_depth_png, write_depth_png

    _need_frames(recording, "occlusion")
    index, t_s = _frames_index(root)
    start, end = _stretch(t_s, duration_s, rng)
    rows = np.flatnonzero((t_s >= start) & (t_s < end))
    for i in index[rows]:
        path = root / "depth" / depth_png_name(int(i))
        write_depth_png(path, np.zeros_like(read_depth_png(path)))

    def hide(people: np.ndarray) -> np.ndarray:
        return np.zeros_like(people)  # OpenPose writes (0, 0, 0) for a keypoint it does not see

    def hide_table(uv: np.ndarray, confidence: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return np.full_like(uv, np.nan), np.zeros_like(confidence)

    _edit_keypoints(root, index, rows, hide, hide_table)
    return {"t_s": [start, end], "frames": [int(i) for i in index[rows]]}


def _keypoint_swaps(recording: Recording, root: Path, fraction: float, rng: np.random.Generator) -> dict:
    from pipeline.core.skeleton import MIRROR

    _need_frames(recording, "keypoint_swaps")
    index, _ = _frames_index(root)
    rows = np.sort(rng.choice(len(index), int(round(fraction * len(index))), replace=False))

    def swap(people: np.ndarray) -> np.ndarray:
        out = people.copy()
        for right, left in LEG_SWAP_PAIRS[people.shape[1]]:
            out[:, [right, left]] = people[:, [left, right]]
        return out

    def swap_table(uv: np.ndarray, confidence: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return uv[:, list(MIRROR)], confidence[:, list(MIRROR)]

    _edit_keypoints(root, index, rows, swap, swap_table)
    return {"frames": [int(i) for i in index[rows]]}


def person_pixels(depth_m: np.ndarray, uv_px: np.ndarray, confidence: np.ndarray) -> np.ndarray:
    """(H, W) bool: the valid depth pixels that belong to the person whose joints are at `uv_px` (7, 2).

    The silhouette is the keypoints' box padded by PERSON_BOX_PAD (above the hips sideways for the arms
    and up for the head; below them only a little, to leave out the floor beside the feet); the person's
    depth is the median valid depth over the trunk (sternum and hips' box), and the pixels within
    PERSON_DEPTH_BAND_M of it are the person's. No detected trunk joint or no valid trunk depth: none.
    """
    height, width = depth_m.shape
    seen = (confidence > 0) & np.all(np.isfinite(uv_px), axis=1)
    mask = np.zeros(depth_m.shape, dtype=bool)
    trunk = seen & np.isin(np.arange(len(seen)), TRUNK_JOINTS)
    if not trunk.any():
        return mask
    uv = uv_px[seen]
    box_h = max(float(np.ptp(uv[:, 1])), 4.0)
    side, top, bottom = (p * box_h for p in PERSON_BOX_PAD)
    legs = LEG_SIDE_PAD * box_h
    hip_v = float(np.max(uv_px[trunk, 1]))

    def region(u0: float, u1: float, v0: float, v1: float) -> tuple[slice, slice]:
        c0, c1 = max(int(np.floor(u0)), 0), min(int(np.ceil(u1)), width - 1)
        r0, r1 = max(int(np.floor(v0)), 0), min(int(np.ceil(v1)), height - 1)
        return slice(r0, max(r1 + 1, r0)), slice(c0, max(c1 + 1, c0))

    core = depth_m[region(uv_px[trunk, 0].min() - legs, uv_px[trunk, 0].max() + legs,
                          uv_px[trunk, 1].min() - legs, hip_v)]
    core = core[core > 0]
    if not core.size:
        return mask
    z = float(np.median(core))
    upper = region(uv[:, 0].min() - side, uv[:, 0].max() + side, uv[:, 1].min() - top, hip_v)
    lower = region(uv[:, 0].min() - legs, uv[:, 0].max() + legs, hip_v, uv[:, 1].max() + bottom)
    for rows, cols in (upper, lower):
        box = depth_m[rows, cols]
        mask[rows, cols] |= (box > 0) & (np.abs(box - z) <= PERSON_DEPTH_BAND_M)
    return mask


def _flying_pixels(recording: Recording, root: Path, fraction: float, rng: np.random.Generator) -> dict:
    from pipeline.core.recording import depth_png_name, read_depth_png, write_depth_png

    _need_frames(recording, "flying_pixels")
    if recording.keypoints is None:
        raise RecordingError(recording.path, "fault flying_pixels finds the person by its keypoints; this "
                                             "recording has none")
    index, _ = _frames_index(root)
    scale = recording.meta.depth_scale_m
    changed = 0
    for k, i in enumerate(index):
        path = root / "depth" / depth_png_name(int(i))
        counts = read_depth_png(path)
        depth = counts * scale
        pixels = np.flatnonzero(person_pixels(depth, recording.keypoints.uv_px[k],
                                              recording.keypoints.confidence[k]))
        hit = pixels[rng.random(pixels.size) < fraction]
        if not hit.size:
            continue
        z = float(np.median(depth.ravel()[pixels]))
        flying = rng.uniform(FLYING_DEPTH_RANGE[0] * z, FLYING_DEPTH_RANGE[1] * z, hit.size)
        out = counts.ravel().copy()
        out[hit] = np.clip(np.round(flying / scale), 1, np.iinfo(np.uint16).max).astype(np.uint16)
        write_depth_png(path, out.reshape(counts.shape))
        changed += int(hit.size)
    return {"changed_pixels": changed}


def _clock_offset(recording: Recording, root: Path, offset_s: float, rng: np.random.Generator) -> dict:
    streams = _imu(recording)
    _write_imu(root, [ImuStream(s.sensor, s.t_s + offset_s, s.gyro_rad_s, s.acc_m_s2) for s in streams])

    def update(truth: dict) -> None:
        if isinstance(truth.get("clock_offset_s"), (int, float)):
            truth["clock_offset_s"] = float(truth["clock_offset_s"]) - offset_s  # t_camera = t_imu + offset

    _update_imu_truth(root, update)
    return {"imu_t_s_shift": offset_s}


def _imu_misaligned(recording: Recording, root: Path, angle_deg: float, rng: np.random.Generator) -> dict:
    from scipy.spatial.transform import Rotation

    streams = _imu(recording)
    k = int(rng.integers(len(streams)))
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    # the sensor is turned by R from its mounting: its readings are R^T times what it read before
    R = Rotation.from_rotvec(np.deg2rad(angle_deg) * axis).as_matrix()
    s = streams[k]
    turned = ImuStream(s.sensor, s.t_s, s.gyro_rad_s @ R, s.acc_m_s2 @ R)
    _write_imu(root, [turned if j == k else other for j, other in enumerate(streams)])

    def update(truth: dict) -> None:
        entry = (truth.get("sensors") or {}).get(s.sensor)
        if isinstance(entry, dict) and entry.get("R_link_sensor") is not None:
            entry["R_link_sensor"] = (np.asarray(entry["R_link_sensor"], dtype=float) @ R).tolist()

    _update_imu_truth(root, update)
    return {"sensor": s.sensor, "axis": axis.tolist(), "R_old_new": R.tolist()}


def _imu(recording: Recording) -> tuple[ImuStream, ...]:
    if not recording.imu:
        raise RecordingError(recording.path, "has no IMU streams to damage")
    return recording.imu


def _write_imu(root: Path, streams: list[ImuStream]) -> None:
    from pipeline.core.recording import IMU_FILE, write_imu_csv

    if not (root / IMU_FILE).is_file():
        raise RecordingError(root, "the IMU streams are in the camera file; IMU faults damage imu.csv")
    write_imu_csv(root / IMU_FILE, streams)


def _update_imu_truth(root: Path, update: Callable[[dict], None]) -> None:
    """Apply `update` to the simulator's truth/imu.yaml, where the recording has one."""
    path = root / "truth" / "imu.yaml"
    if not path.is_file():
        return
    truth = yaml.safe_load(path.read_text())
    if isinstance(truth, dict):
        update(truth)
        path.write_text(yaml.safe_dump(json.loads(json.dumps(truth)), sort_keys=False))


_APPLY = {
    "dropped_frames": _dropped_frames,
    "imu_dropout": _imu_dropout,
    "occlusion": _occlusion,
    "keypoint_swaps": _keypoint_swaps,
    "flying_pixels": _flying_pixels,
    "clock_offset": _clock_offset,
    "imu_misaligned": _imu_misaligned,
}
