"""Exports of a skeleton trajectory: motion CSV, joint sigma and angle CSVs, gait events, OpenSim TRC, C3D.

Each `*_bytes` function renders one file in memory, so the outputs stage can build every file before it
writes any, and then write each through `pipeline.core.errors.atomic_file`.

- joints.csv: the motion CSV (pipeline.core.recording.write_motion_csv): t_s, {joint}_{x,y,z} in metres, world
  frame z up, {joint}_sigma_m (the 3-D position sigma sqrt(sx^2 + sy^2 + sz^2) per joint, where the
  estimate has one) and the activity per keyframe where known. It reads back with `read_motion_csv` (and
  the sigmas with `read_joint_sigma`), so it is input to the simulator (--motion) and to model evaluation
  like any motion CSV.
- angles.csv: t_s, {name}_deg for pipeline.outputs.outcomes.ANGLE_NAMES (degrees; definitions there).
- events.csv: truth/events.csv's format, t_s, foot (r|l), event (heel_strike|toe_off).
- joints.trc: OpenSim / Motion Analysis TRC, tab-separated: PathFileType line, the header names and values
  (DataRate, CameraRate, NumFrames, NumMarkers, Units, OrigDataRate, OrigDataStartFrame, OrigNumFrames),
  marker names (the joint names) over X/Y/Z triplets, then Frame# (from 1), Time (s) and coordinates in
  the declared Units (mm or m); missing values are empty cells. Axes: opensim (X = world x, Y = world z
  up, Z = -world y) or world.
- joints.c3d (ezc3d): POINT group with the joint names as labels, UNITS, RATE; missing points NaN (the C3D
  residual -1); gait events in the EVENT group (context Right/Left, label Foot Strike / Foot Off), their
  times counted from the first frame (frame 1 is t_s[0]).

TRC and C3D need a constant frame rate: keyframes that are not evenly spaced (beyond 1 % of the median
interval) are resampled linearly onto a grid at the median rate.
"""

from __future__ import annotations

import csv
import io
import logging
import tempfile
from pathlib import Path

import numpy as np

from pipeline.core.records import GaitEvents, JointTrack
from pipeline.core.skeleton import JOINTS, N_JOINTS

log = logging.getLogger(__name__)

UNIT_SCALE = {"m": 1.0, "mm": 1000.0}
"""Export units per metre."""
TRC_AXES = {"world": np.eye(3), "opensim": np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])}
"""Rotation world -> TRC axes: p_trc = R p_world."""
UNEVEN_TOLERANCE = 0.01
"""Intervals deviating more than this fraction from the median count as uneven frames."""
C3D_EVENTS = {"heel_strike": "Foot Strike", "toe_off": "Foot Off"}
C3D_CONTEXT = {"r": "Right", "l": "Left"}


def _via_file(write, name: str) -> bytes:
    """Bytes a path-based writer `write(path)` produces, rendered in a private temporary folder."""
    with tempfile.TemporaryDirectory(prefix="koopgait-export-") as tmp:
        path = Path(tmp) / name
        write(path)
        return path.read_bytes()


def _table_bytes(header: list[str], columns: list[list[str]], delimiter: str = ",") -> bytes:
    buffer = io.StringIO()
    writer = csv.writer(buffer, delimiter=delimiter, lineterminator="\n")
    writer.writerow(header)
    writer.writerows(zip(*columns))
    return buffer.getvalue().encode()


def _cells(values: np.ndarray, form: str = "{:.9g}") -> list[str]:
    """Text cells of a column; NaN becomes an empty cell."""
    return ["" if v != v else form.format(v) for v in np.asarray(values, dtype=float).tolist()]


def motion_csv_bytes(t_s: np.ndarray, joints_m: np.ndarray, activity: np.ndarray | None = None,
                     joint_sigma_m: np.ndarray | None = None) -> bytes:
    """joints.csv: the motion CSV of t_s (K,), joints_m (K, 7, 3), activity codes (K,) (-1 unknown) and, when
    given, per-axis sigmas (K, 7, 3) written as one 3-D sigma per joint."""
    from pipeline.core.recording import write_motion_csv

    activity = np.full(len(t_s), -1, np.int8) if activity is None else np.asarray(activity, dtype=np.int8)
    track = JointTrack(np.asarray(t_s, dtype=float), np.asarray(joints_m, dtype=float), activity)
    sigma = None
    if joint_sigma_m is not None:
        sigma = np.sqrt(np.sum(np.asarray(joint_sigma_m, dtype=float) ** 2, axis=-1))
    return _via_file(lambda path: write_motion_csv(path, track, sigma), "joints.csv")


def angles_csv_bytes(t_s: np.ndarray, angles_rad: np.ndarray, names: tuple[str, ...]) -> bytes:
    """angles.csv: t_s and one column per angle, `{name}_deg` (angles given in radians (K, A))."""
    from pipeline.core.recording import TIME_FORMAT

    degrees = np.rad2deg(np.asarray(angles_rad, dtype=float))
    return _table_bytes(["t_s", *(f"{n}_deg" for n in names)],
                        [_cells(t_s, TIME_FORMAT), *(_cells(c, "{:.4f}") for c in degrees.T)])


def events_csv_bytes(events: GaitEvents) -> bytes:
    """events.csv in truth/events.csv's format."""
    from pipeline.core.recording import write_events_csv

    return _via_file(lambda path: write_events_csv(path, events), "events.csv")


def uniform_frames(t_s: np.ndarray, joints_m: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """Frames at a constant rate: (t_s (F,), joints (F, 7, 3), rate_hz). Evenly spaced keyframes pass
    unchanged; others are interpolated linearly at the median rate (NaN next to a missing sample)."""
    t_s = np.asarray(t_s, dtype=float)
    joints_m = np.asarray(joints_m, dtype=float)
    if len(t_s) < 2:
        raise ValueError(f"{len(t_s)} keyframes; an export needs at least 2")
    dt = np.diff(t_s)
    step = float(np.median(dt))
    rate = 1.0 / step
    if np.max(np.abs(dt - step)) <= UNEVEN_TOLERANCE * step:
        return t_s, joints_m, rate
    grid = t_s[0] + step * np.arange(int(np.floor((t_s[-1] - t_s[0]) / step + 1e-9)) + 1)
    flat = joints_m.reshape(len(t_s), -1)
    resampled = np.stack([np.interp(grid, t_s, flat[:, c]) for c in range(flat.shape[1])], -1)
    log.info("export: %d uneven keyframes resampled to %d frames at %.3f Hz", len(t_s), len(grid), rate)
    return grid, resampled.reshape(len(grid), N_JOINTS, 3), rate


def trc_bytes(t_s: np.ndarray, joints_m: np.ndarray, units: str = "mm", axes: str = "opensim",
              name: str = "joints.trc") -> bytes:
    """joints.trc (module docstring) from t_s (K,) and joints_m (K, 7, 3) in metres, world frame."""
    t, joints, rate = uniform_frames(t_s, joints_m)
    values = joints @ TRC_AXES[axes].T * UNIT_SCALE[units]
    n = len(t)
    lines = [
        f"PathFileType\t4\t(X/Y/Z)\t{name}",
        "DataRate\tCameraRate\tNumFrames\tNumMarkers\tUnits\tOrigDataRate\tOrigDataStartFrame\tOrigNumFrames",
        f"{rate:.6g}\t{rate:.6g}\t{n}\t{N_JOINTS}\t{units}\t{rate:.6g}\t1\t{n}",
        "\t".join(["Frame#", "Time", *(f"{joint}\t\t" for joint in JOINTS)]).rstrip("\t"),
        "\t".join(["", "", *(f"{a}{j + 1}" for j in range(N_JOINTS) for a in "XYZ")]),
    ]
    form = "{:.6f}" if units == "mm" else "{:.9f}"
    columns = [[str(i + 1) for i in range(n)], _cells(t, "{:.6f}")]
    columns += [_cells(c, form) for c in values.reshape(n, -1).T]
    lines += ["\t".join(row) for row in zip(*columns)]
    return ("\n".join(lines) + "\n").encode()


def read_trc(path: str | Path, axes: str = "opensim") -> tuple[np.ndarray, np.ndarray, dict]:
    """Read a TRC this module wrote with `axes` -> t_s (F,), joints (F, 7, 3) in metres in the world
    frame, and the header (DataRate, Units, ... as text, plus 'markers')."""
    from pipeline.core.errors import InputError

    path = Path(path)
    lines = path.read_text(encoding="utf-8").splitlines()
    if len(lines) < 5 or not lines[0].startswith("PathFileType"):
        raise InputError(path, "not a TRC file (expected a PathFileType line and four more header lines)")
    header = dict(zip(lines[1].split("\t"), lines[2].split("\t")))
    markers = [m for m in lines[3].split("\t")[2:] if m]
    header["markers"] = markers
    if markers != list(JOINTS) or header.get("Units") not in UNIT_SCALE:
        raise InputError(path, f"markers {markers} in {header.get('Units')!r}; expected {list(JOINTS)} in m or mm")
    rows = [line.split("\t") for line in lines[5:] if line.strip()]
    data = np.array([[float(c) if c else np.nan for c in row] for row in rows]).reshape(len(rows), -1)
    coords = data[:, 2:2 + 3 * N_JOINTS].reshape(len(rows), N_JOINTS, 3) / UNIT_SCALE[header["Units"]]
    return data[:, 1], coords @ TRC_AXES[axes], header


def c3d_bytes(t_s: np.ndarray, joints_m: np.ndarray, units: str = "mm", events: GaitEvents | None = None
              ) -> bytes:
    """joints.c3d (module docstring) from t_s (K,) and joints_m (K, 7, 3) in metres, world frame."""
    import ezc3d

    t, joints, rate = uniform_frames(t_s, joints_m)
    c3d = ezc3d.c3d()
    c3d["parameters"]["POINT"]["RATE"]["value"] = np.array([rate])
    c3d["parameters"]["POINT"]["LABELS"]["value"] = list(JOINTS)
    c3d["parameters"]["POINT"]["UNITS"]["value"] = [units]
    points = np.ones((4, N_JOINTS, len(t)))
    points[:3] = np.transpose(joints * UNIT_SCALE[units], (2, 1, 0))
    c3d["data"]["points"] = points
    if events is not None:
        for t_event, foot, kind in zip(events.t_s, events.foot, events.kind):
            seconds = float(t_event - t[0])
            c3d.add_event([int(seconds // 60), seconds % 60], context=C3D_CONTEXT[str(foot)],
                          label=C3D_EVENTS[str(kind)])

    def write(path: Path) -> None:
        c3d.write(str(path))

    return _via_file(write, "joints.c3d")


def read_c3d(path: str | Path) -> tuple[np.ndarray, np.ndarray, list[str], str]:
    """Read a C3D -> t_s (F,) from 0 at its rate, points (F, N, 3) in metres, labels, units as written."""
    import ezc3d

    c3d = ezc3d.c3d(str(path))
    rate = float(c3d["parameters"]["POINT"]["RATE"]["value"][0])
    units = str(c3d["parameters"]["POINT"]["UNITS"]["value"][0]).strip()
    points = np.transpose(c3d["data"]["points"][:3], (2, 1, 0)) / UNIT_SCALE[units]
    labels = [str(label).strip() for label in c3d["parameters"]["POINT"]["LABELS"]["value"]]
    return np.arange(points.shape[0]) / rate, points, labels, units
