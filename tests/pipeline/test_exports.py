"""Exports round-trip: motion CSV through read_motion_csv, TRC parsed back, C3D through ezc3d."""

import csv
import io
import re

import numpy as np
import pytest

from pipeline.outputs import exports
from pipeline.core.errors import RecordingError
from pipeline.outputs.outcomes import ANGLE_NAMES
from pipeline.core.recording import JOINT_COLUMNS, read_events_csv, read_joint_sigma, read_motion_csv
from pipeline.core.records import ACTIVITIES, GaitEvents
from pipeline.core.skeleton import JOINTS


@pytest.fixture
def track():
    rng = np.random.default_rng(0)
    t = np.arange(90) / 30.0
    joints = rng.uniform(-2.0, 12.0, (90, 7, 3))
    joints[10, 3] = np.nan  # a missed joint
    activity = np.repeat(np.arange(-1, len(ACTIVITIES)), 15).astype(np.int8)
    return t, joints, activity


@pytest.fixture
def events():
    return GaitEvents(np.array([0.5, 0.8, 1.1, 1.4]), np.array(["r", "l", "r", "l"]),
                      np.array(["heel_strike", "toe_off", "toe_off", "heel_strike"]))


def _write(tmp_path, name, data):
    path = tmp_path / name
    path.write_bytes(data)
    return path


def test_joints_csv_reads_back_as_a_motion_csv(tmp_path, track):
    t, joints, activity = track
    back = read_motion_csv(_write(tmp_path, "joints.csv", exports.motion_csv_bytes(t, joints, activity)))
    assert np.allclose(back.t_s, t, atol=1e-6)
    assert np.allclose(back.joints_world_m, joints, rtol=1e-8, equal_nan=True)
    assert np.isnan(back.joints_world_m[10, 3]).all() and np.isfinite(back.joints_world_m[10, 2]).all()
    assert np.array_equal(back.activity, activity)
    unlabelled = read_motion_csv(_write(tmp_path, "plain.csv", exports.motion_csv_bytes(t, joints)))
    assert not unlabelled.has_activity


def test_sigma_columns_and_angle_table(tmp_path, track):
    t, joints, activity = track
    sigma = np.full((len(t), 7, 3), 0.02)
    sigma[:, 2] = [0.03, 0.04, 0.12]
    path = _write(tmp_path, "joints.csv", exports.motion_csv_bytes(t, joints, activity, sigma))
    rows = list(csv.DictReader(io.StringIO(path.read_text())))
    assert list(rows[0]) == ["t_s", *JOINT_COLUMNS, *(f"{j}_sigma_m" for j in JOINTS), "activity"]
    assert float(rows[5]["r_knee_sigma_m"]) == pytest.approx(0.13)
    assert float(rows[5]["sternum_sigma_m"]) == pytest.approx(0.02 * np.sqrt(3))
    back = read_joint_sigma(path)
    assert back.shape == (len(t), 7) and back[5, 2] == pytest.approx(0.13)
    assert np.allclose(read_motion_csv(path).joints_world_m, joints, rtol=1e-8, equal_nan=True)
    assert read_joint_sigma(_write(tmp_path, "plain.csv", exports.motion_csv_bytes(t, joints))) is None
    angles = np.deg2rad(np.arange(len(t) * 4, dtype=float).reshape(-1, 4))
    rows = list(csv.DictReader(io.StringIO(exports.angles_csv_bytes(t, angles, ANGLE_NAMES).decode())))
    assert list(rows[0]) == ["t_s", "r_hip_flexion_deg", "r_knee_flexion_deg", "l_hip_flexion_deg",
                             "l_knee_flexion_deg"]
    assert float(rows[3]["l_hip_flexion_deg"]) == pytest.approx(14.0)


@pytest.mark.parametrize("damage, problem", [
    (lambda rows: [r[:-1] for r in rows], "has some sigma columns but not l_foot_sigma_m"),
    (lambda rows: rows[:3] + [rows[3][:-1] + ["-0.1"]] + rows[4:], "row 4: l_foot_sigma_m is negative"),
    (lambda rows: rows[:3] + [rows[3][:-1] + ["x"]] + rows[4:], "row 4: l_foot_sigma_m is 'x'; expected a number"),
])
def test_bad_sigma_columns(tmp_path, track, damage, problem):
    t, joints, _ = track
    text = exports.motion_csv_bytes(t, joints, None, np.full((len(t), 7, 3), 0.01)).decode()
    rows = [line.split(",") for line in text.splitlines()]
    path = tmp_path / "joints.csv"
    path.write_text("\n".join(",".join(r) for r in damage(rows)) + "\n")
    with pytest.raises(RecordingError, match=re.escape(problem)) as error:
        read_motion_csv(path)
    assert str(path) in str(error.value)


def test_events_csv_reads_back(tmp_path, events):
    back = read_events_csv(_write(tmp_path, "events.csv", exports.events_csv_bytes(events)))
    assert np.allclose(back.t_s, events.t_s) and np.array_equal(back.foot, events.foot)
    assert np.array_equal(back.kind, events.kind)


@pytest.mark.parametrize("units, axes", [("mm", "opensim"), ("m", "world")])
def test_trc_header_and_values(tmp_path, track, units, axes):
    t, joints, _ = track
    text = exports.trc_bytes(t, joints, units, axes).decode()
    lines = text.splitlines()
    assert lines[0].split("\t")[:3] == ["PathFileType", "4", "(X/Y/Z)"]
    header = dict(zip(lines[1].split("\t"), lines[2].split("\t")))
    assert float(header["DataRate"]) == pytest.approx(30.0) and header["Units"] == units
    assert int(header["NumFrames"]) == len(t) == len(lines) - 5 and int(header["NumMarkers"]) == 7
    names = lines[3].split("\t")
    assert names[:2] == ["Frame#", "Time"] and [n for n in names[2:] if n] == list(JOINTS)
    assert names.index("r_hip") == 2 + 3  # each name heads its X/Y/Z triplet
    assert lines[4].split("\t")[2:5] == ["X1", "Y1", "Z1"] and lines[4].split("\t")[-1] == "Z7"
    first = lines[5].split("\t")
    scale = 1000.0 if units == "mm" else 1.0
    y_column = joints[0, 0, 2] if axes == "opensim" else joints[0, 0, 1]  # OpenSim: Y up = world z
    assert first[0] == "1" and float(first[3]) == pytest.approx(scale * y_column, rel=1e-8)
    back_t, back, meta = exports.read_trc(_write(tmp_path, "j.trc", text.encode()), axes)
    assert np.allclose(back_t, t, atol=1e-6) and meta["markers"] == list(JOINTS)
    assert np.allclose(back, joints, atol=1e-8, equal_nan=True)
    assert lines[15].split("\t")[2 + 9:2 + 12] == ["", "", ""]  # frame 11: r_foot missing -> empty cells


def test_c3d_round_trip_through_ezc3d(tmp_path, track, events):
    import ezc3d

    t, joints, _ = track
    path = _write(tmp_path, "joints.c3d", exports.c3d_bytes(t, joints, "mm", events))
    c3d = ezc3d.c3d(str(path))
    point = c3d["parameters"]["POINT"]
    assert point["LABELS"]["value"] == list(JOINTS) and point["UNITS"]["value"] == ["mm"]
    assert point["RATE"]["value"][0] == pytest.approx(30.0)
    data = c3d["data"]["points"]
    assert data.shape == (4, 7, len(t))
    assert np.allclose(data[:3].transpose(2, 1, 0) / 1000.0, joints, atol=1e-5, equal_nan=True)
    assert np.isnan(data[:3, 3, 10]).all()
    event = c3d["parameters"]["EVENT"]
    assert event["USED"]["value"][0] == 4
    assert list(event["LABELS"]["value"]) == ["Foot Strike", "Foot Off", "Foot Off", "Foot Strike"]
    assert list(event["CONTEXTS"]["value"]) == ["Right", "Left", "Right", "Left"]
    assert np.allclose(event["TIMES"]["value"][1], events.t_s, atol=1e-5)
    back_t, back, labels, units = exports.read_c3d(path)
    assert labels == list(JOINTS) and units == "mm" and np.allclose(back_t, t - t[0], atol=1e-6)
    assert np.allclose(back, joints, atol=1e-5, equal_nan=True)


def test_uneven_keyframes_are_resampled_to_a_constant_rate():
    t = np.cumsum(np.r_[0.0, np.full(29, 1 / 30)])
    t[15:] += 1 / 30  # one dropped frame
    joints = np.repeat(t[:, None, None], 7, 1).repeat(3, 2)  # coordinates equal to time
    grid, resampled, rate = exports.uniform_frames(t, joints)
    assert rate == pytest.approx(30.0) and len(grid) == 31
    assert np.allclose(np.diff(grid), 1 / 30) and np.allclose(resampled[:, 0, 0], grid)
    same_t, same, _ = exports.uniform_frames(t[:15], joints[:15])
    assert same_t is t[:15] or np.array_equal(same_t, t[:15])
