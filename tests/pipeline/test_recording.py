"""Recording-folder io: round trips of every writer/reader pair, atomic writing, and one test per
validation error (the message must name the file and the problem)."""

from __future__ import annotations

import csv
import dataclasses
import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

from pipeline.core import recording as rio
from pipeline.core.errors import InputError, RecordingError
from pipeline.core.records import (
    IMU_SENSORS,
    CameraIntrinsics,
    CameraPose,
    Contacts,
    Extrinsics,
    GaitEvents,
    ImuPlacement,
    ImuStream,
    JointTrack,
    Keypoints2D,
    RecordingMeta,
    Truth,
)
from pipeline.core.skeleton import BODY25, COCO18, N_JOINTS

HEIGHT, WIDTH = 12, 16
FRAME_T_S = 0.1 + np.arange(4) / 30.0
IMU_T_S = 0.05 + np.arange(40) / 120.0
"""All four sensors share these times, so imu.csv rows cycle r_thigh, r_shank, l_thigh, l_shank from row 2."""
TRUTH_T_S = np.arange(30) / 200.0


def rotation(rotvec) -> np.ndarray:
    return cv2.Rodrigues(np.asarray(rotvec, dtype=float))[0]


def make_meta(**changes) -> RecordingMeta:
    meta = RecordingMeta(
        id="sim-0001",
        test="10mwt",
        participant="P007",
        depth_intrinsics=CameraIntrinsics(WIDTH, HEIGHT, 20.0, 21.0, 8.0, 6.5),
        camera_pose=CameraPose(rotation([1.4, 0.1, -0.2]), np.array([0.0, -1.0, 1.0])),
        imus=tuple(ImuPlacement(s, link, rotation([0.1 * k, 0.0, 0.2]) if k % 2 else None)
                   for k, (s, link) in enumerate(zip(IMU_SENSORS, (1, 2, 4, 5)))),
        imu_clock_offset_s=0.012,
        course={"start_xy_m": [1.2, 0.0], "direction_deg": 0.0, "walk_length_m": 12.5, "timed_from_m": 2.0,
                "timed_to_m": 8.0},
    )
    return dataclasses.replace(meta, **changes)


def make_people(rng: np.random.Generator, n_people: int, n_keypoints: int = 25) -> list[np.ndarray]:
    people = []
    for _ in range(n_people):
        person = np.column_stack([rng.uniform(0, WIDTH, n_keypoints), rng.uniform(0, HEIGHT, n_keypoints),
                                  rng.uniform(0.2, 1.0, n_keypoints)])
        person[rng.random(n_keypoints) < 0.2] = 0.0  # OpenPose writes 0, 0, 0 for a missed keypoint
        people.append(person)
    return people


@dataclasses.dataclass(frozen=True)
class Sample:
    """Everything the `rec` fixture writes into a recording folder."""

    meta: RecordingMeta
    depth: list[np.ndarray]
    people: list[list[np.ndarray]]
    imu: tuple[ImuStream, ...]
    truth: Truth


@pytest.fixture
def sample() -> Sample:
    rng = np.random.default_rng(7)
    depth = [rng.integers(0, 12000, (HEIGHT, WIDTH)).astype(np.uint16) for _ in FRAME_T_S]
    people = [make_people(rng, 2), make_people(rng, 1), [], make_people(rng, 1, 18)]
    imu = tuple(ImuStream(s, IMU_T_S, rng.normal(0.0, 1.0, (len(IMU_T_S), 3)),
                          np.array([0.0, 0.0, 9.81]) + rng.normal(0.0, 0.5, (len(IMU_T_S), 3)))
                for s in IMU_SENSORS)
    joints = rng.normal(0.0, 1.0, (len(TRUTH_T_S), N_JOINTS, 3))
    joints[5:8, 2] = np.nan
    activity = np.zeros(len(TRUTH_T_S), dtype=np.int8)
    activity[20:] = 1
    activity[:3] = -1
    truth = Truth(
        joints=JointTrack(TRUTH_T_S, joints, activity),
        contacts=Contacts(TRUTH_T_S, rng.random((len(TRUTH_T_S), 2)) < 0.6),
        events=GaitEvents(np.array([0.01, 0.04, 0.04, 0.11]), np.array(["r", "l", "r", "l"]),
                          np.array(["heel_strike", "toe_off", "toe_off", "heel_strike"])),
    )
    return Sample(make_meta(), depth, people, imu, truth)


def write_sample(out: Path, sample: Sample, **writer_options) -> Path:
    with rio.RecordingWriter(out, **writer_options) as writer:
        writer.write_meta(sample.meta)
        for i, (t, depth, people) in enumerate(zip(FRAME_T_S, sample.depth, sample.people)):
            writer.add_frame(i, t, depth, people)
        writer.write_imu(sample.imu)
        writer.write_truth(sample.truth)
        writer.write_file("truth/imu.yaml", "r_thigh: {}\n")
    return out


@pytest.fixture
def rec(tmp_path: Path, sample: Sample) -> Path:
    return write_sample(tmp_path / "rec", sample)


def assert_same(actual, expected, atol: float = 1e-6) -> None:
    """Recursive equality of records, sequences, mappings and arrays (floats to atol, NaN equal to NaN)."""
    if expected is None:
        assert actual is None
    elif dataclasses.is_dataclass(expected):
        assert type(actual) is type(expected)
        for f in dataclasses.fields(expected):
            assert_same(getattr(actual, f.name), getattr(expected, f.name), atol)
    elif isinstance(expected, (tuple, list)):
        assert len(actual) == len(expected)
        for a, e in zip(actual, expected):
            assert_same(a, e, atol)
    elif isinstance(expected, dict):
        assert actual.keys() == expected.keys()
        for key in expected:
            assert_same(actual[key], expected[key], atol)
    elif isinstance(expected, np.ndarray):
        assert actual.shape == expected.shape and actual.dtype.kind == expected.dtype.kind
        if expected.dtype.kind == "f":
            np.testing.assert_allclose(actual, expected, rtol=0, atol=atol, equal_nan=True)
        else:
            np.testing.assert_array_equal(actual, expected)
    else:
        assert actual == expected


def expected_keypoints(people_per_frame: list[list[np.ndarray]]) -> Keypoints2D:
    mapped = [rio.keypoints_to_joints(np.array(p) if p else np.zeros((0, 0, 3))) for p in people_per_frame]
    return Keypoints2D(FRAME_T_S, np.stack([uv for uv, _ in mapped]), np.stack([c for _, c in mapped]))


# --------------------------------------------------------------------------------------------------
# round trips


@pytest.mark.parametrize("meta", [
    make_meta(),
    make_meta(imus=(), course={}, color_intrinsics=CameraIntrinsics(32, 24, 30.0, 30.0, 16.0, 12.0),
              keypoints_in="color", test="tug", depth_scale_m=0.00025),
    make_meta(color_intrinsics=CameraIntrinsics(32, 24, 30.0, 30.0, 16.0, 12.0, "inverse_brown_conrady",
                                                (0.11, -0.21, 0.002, -0.001, 0.09)),
              color_to_depth=Extrinsics(np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]),
                                        np.array([-0.015, 0.0, 0.0003]))),
], ids=["depth-only", "with-color", "with-lens-and-extrinsics"])
def test_meta_round_trip(tmp_path, meta):
    rio.write_meta(tmp_path / "recording.yaml", meta)
    assert_same(rio.read_meta(tmp_path / "recording.yaml"), meta, atol=0)


def test_meta_accepts_4x4_pose_and_bare_link_names(tmp_path):
    meta = make_meta(imus=(ImuPlacement("r_shank", 2),))
    rio.write_meta(tmp_path / "recording.yaml", meta)
    edit_yaml(tmp_path, set_key("camera_to_world", meta.camera_pose.matrix.tolist()))
    edit_yaml(tmp_path, set_key("imus", {"r_shank": "r_shank"}))
    assert_same(rio.read_meta(tmp_path / "recording.yaml"), meta, atol=0)


def test_camera_to_world_is_optional(tmp_path):
    meta = make_meta()
    rio.write_meta(tmp_path / "recording.yaml", meta)
    edit_yaml(tmp_path, del_key("camera_to_world"))
    read = rio.read_meta(tmp_path / "recording.yaml")
    assert read.camera_pose is None
    rio.write_meta(tmp_path / "again.yaml", read)  # written back without it
    assert "camera_to_world" not in yaml.safe_load((tmp_path / "again.yaml").read_text())
    assert rio.read_meta(tmp_path / "again.yaml").camera_pose is None


def test_depth_png_round_trip(tmp_path, sample):
    rio.write_depth_png(tmp_path / "d.png", sample.depth[0])
    counts = rio.read_depth_png(tmp_path / "d.png", sample.meta.depth_intrinsics)
    assert counts.dtype == np.uint16
    np.testing.assert_array_equal(counts, sample.depth[0])


@pytest.mark.parametrize("n_people, n_keypoints", [(0, 25), (1, 25), (3, 25), (2, 18)])
def test_openpose_json_round_trip(tmp_path, n_people, n_keypoints):
    people = make_people(np.random.default_rng(3), n_people, n_keypoints)
    rio.write_openpose_json(tmp_path / "k.json", people)
    read = rio.read_openpose_json(tmp_path / "k.json")
    assert read.shape == ((n_people, n_keypoints, 3) if n_people else (0, 0, 3))
    np.testing.assert_array_equal(read, np.array(people).reshape(read.shape))


@pytest.mark.parametrize("n_keypoints, layout", [(25, BODY25), (18, COCO18)])
def test_keypoints_to_joints_takes_the_most_confident_person(n_keypoints, layout):
    faint, strong = make_people(np.random.default_rng(5), 2, n_keypoints)
    faint[:, 2] *= 0.1
    strong[layout[3]] = 0.0  # right ankle missed
    uv, confidence = rio.keypoints_to_joints(np.stack([faint, strong]))
    np.testing.assert_array_equal(confidence, strong[list(layout), 2])
    seen = confidence > 0
    np.testing.assert_array_equal(uv[seen], strong[list(layout), :2][seen])
    assert np.isnan(uv[3]).all() and np.isnan(uv[~seen]).all()


def test_keypoints_to_joints_without_people():
    uv, confidence = rio.keypoints_to_joints(np.zeros((0, 0, 3)))
    assert uv.shape == (7, 2) and np.isnan(uv).all()
    np.testing.assert_array_equal(confidence, np.zeros(7))


def no_activity(track: JointTrack) -> JointTrack:
    return dataclasses.replace(track, activity=np.full(len(track.t_s), -1, dtype=np.int8))


@pytest.mark.parametrize("write, read, pick", [
    (rio.write_imu_csv, rio.read_imu_csv, lambda s: s.imu),
    (rio.write_imu_csv, rio.read_imu_csv, lambda s: s.imu[1:3]),
    (rio.write_motion_csv, rio.read_motion_csv, lambda s: s.truth.joints),
    (rio.write_motion_csv, rio.read_motion_csv, lambda s: no_activity(s.truth.joints)),
    (rio.write_contacts_csv, rio.read_contacts_csv, lambda s: s.truth.contacts),
    (rio.write_events_csv, rio.read_events_csv, lambda s: s.truth.events),
    (rio.write_events_csv, rio.read_events_csv,
     lambda s: GaitEvents(np.zeros(0), np.zeros(0, dtype=str), np.zeros(0, dtype=str))),
], ids=["imu", "imu-two-sensors", "motion", "motion-no-activity", "contacts", "events", "events-empty"])
def test_csv_round_trip(tmp_path, sample, write, read, pick):
    record = pick(sample)
    write(tmp_path / "table.csv", record)
    assert_same(read(tmp_path / "table.csv"), record)


def test_motion_csv_without_activity_column(tmp_path, sample):
    track = no_activity(sample.truth.joints)
    rio.write_motion_csv(tmp_path / "m.csv", track)
    assert "activity" not in (tmp_path / "m.csv").read_text().splitlines()[0]


def test_frames_and_keypoints_csv_round_trip(tmp_path, sample):
    index = np.array([0, 1, 2, 5])
    rio.write_frames_csv(tmp_path / "frames.csv", index, FRAME_T_S)
    assert_same(rio.read_frames_csv(tmp_path / "frames.csv"), (index, FRAME_T_S))
    keypoints = expected_keypoints(sample.people)
    rio.write_keypoints_csv(tmp_path / "keypoints.csv", index, keypoints)
    assert_same(rio.read_keypoints_csv(tmp_path / "keypoints.csv"), (index, keypoints))


def test_recording_round_trip(rec, sample):
    loaded = rio.load_recording(rec)
    assert_same(loaded.meta, sample.meta, atol=0)
    assert_same(loaded.depth_t_s, FRAME_T_S)
    for i, counts in enumerate(sample.depth):
        np.testing.assert_array_equal(loaded.depth_m(i), counts.astype(np.float32) * np.float32(0.001))
    assert_same(loaded.keypoints, expected_keypoints(sample.people))
    assert_same(loaded.imu, sample.imu)
    assert_same(loaded.truth, sample.truth)
    assert (rec / "truth" / "imu.yaml").read_text() == "r_thigh: {}\n"


def test_recording_with_keypoints_csv(rec, sample):
    keypoints = expected_keypoints(sample.people)
    for path in (rec / "keypoints").iterdir():
        path.unlink()
    (rec / "keypoints").rmdir()
    rio.write_keypoints_csv(rec / "keypoints.csv", np.arange(4), keypoints)
    assert_same(rio.load_recording(rec).keypoints, keypoints)


def test_minimal_recording(tmp_path, sample):
    with rio.RecordingWriter(tmp_path / "rec") as writer:
        writer.write_meta(make_meta(imus=()))
        writer.add_frame(3, 0.5, sample.depth[0])
    loaded = rio.load_recording(tmp_path / "rec")
    assert loaded.n_frames == 1 and loaded.keypoints is None and loaded.imu == () and loaded.truth is None


# --------------------------------------------------------------------------------------------------
# atomic writing


def test_exception_inside_writer_leaves_nothing(tmp_path, sample):
    with pytest.raises(RuntimeError, match="simulator crashed"):
        with rio.RecordingWriter(tmp_path / "rec") as writer:
            writer.write_meta(sample.meta)
            writer.add_frame(0, 0.0, sample.depth[0], sample.people[0])
            raise RuntimeError("simulator crashed")
    assert list(tmp_path.iterdir()) == []


def test_invalid_recording_is_not_written(tmp_path, sample):
    with pytest.raises(RecordingError) as error:
        with rio.RecordingWriter(tmp_path / "rec") as writer:
            writer.write_meta(sample.meta)
            writer.add_frame(0, 0.0, sample.depth[0])
    assert error.value.path == tmp_path / "rec" / "imu.csv"
    assert "imu.csv is missing (recording not written)" in str(error.value)
    assert list(tmp_path.iterdir()) == []


def test_existing_folder_is_refused(tmp_path, sample):
    (tmp_path / "rec").mkdir()
    (tmp_path / "rec" / "notes.txt").write_text("keep me")
    with pytest.raises(InputError, match="exists and is not empty"):
        rio.RecordingWriter(tmp_path / "rec")
    assert [p.name for p in tmp_path.iterdir()] == ["rec"]
    assert (tmp_path / "rec" / "notes.txt").read_text() == "keep me"


def test_empty_existing_folder_is_used(tmp_path, sample):
    (tmp_path / "rec").mkdir()
    rio.load_recording(write_sample(tmp_path / "rec", sample))


def test_overwrite_replaces_only_at_the_end(tmp_path, sample):
    old = write_sample(tmp_path / "rec", sample)  # a recording koopgait wrote
    before = {p: p.read_bytes() for p in old.rglob("*") if p.is_file()}
    with pytest.raises(RuntimeError):
        with rio.RecordingWriter(old, overwrite=True) as writer:
            writer.write_meta(sample.meta)
            raise RuntimeError
    assert {p: p.read_bytes() for p in old.rglob("*") if p.is_file()} == before
    write_sample(old, sample, overwrite=True)
    assert [p.name for p in tmp_path.iterdir()] == ["rec"]
    rio.load_recording(old)


def test_overwrite_never_replaces_a_folder_koopgait_did_not_write(tmp_path, sample):
    old = tmp_path / "rec"
    old.mkdir()
    (old / "notes.txt").write_text("a clinician's notes")
    with pytest.raises(InputError, match="holds files koopgait did not write"):
        write_sample(old, sample, overwrite=True)
    assert [p.name for p in old.iterdir()] == ["notes.txt"] and [p.name for p in tmp_path.iterdir()] == ["rec"]


@pytest.mark.parametrize("index, t_s", [(1, 0.5), (0, 0.4), (2, 0.2)])
def test_frames_must_increase(tmp_path, index, t_s):
    with rio.RecordingWriter(tmp_path / "rec") as writer:
        writer.add_frame(1, 0.2)
        with pytest.raises(ValueError, match="increasing index and t_s"):
            writer.add_frame(index, t_s)
        writer.abort()
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("relpath", ["../escape.txt", "/tmp/escape.txt"])
def test_write_file_stays_inside(tmp_path, relpath):
    writer = rio.RecordingWriter(tmp_path / "rec")
    with pytest.raises(ValueError, match="relative path inside"):
        writer.write_file(relpath, "x")
    writer.abort()


# --------------------------------------------------------------------------------------------------
# validation: each case corrupts a valid recording one way


def edit_yaml(rec: Path, edit) -> None:
    data = yaml.safe_load((rec / "recording.yaml").read_text())
    edit(data)
    (rec / "recording.yaml").write_text(yaml.safe_dump(data))


def set_key(path: str, value):
    """An edit that sets a dotted key of recording.yaml."""
    *parents, last = path.split(".")

    def edit(data):
        for key in parents:
            data = data[key]
        data[last] = value

    return edit


def del_key(key: str):
    return lambda data: data.pop(key)


def edit_csv(rec: Path, relpath: str, edit) -> None:
    """`edit(rows)` changes the rows in place; rows[r - 1] is spreadsheet row r (the header is row 1)."""
    with (rec / relpath).open(newline="") as f:
        rows = list(csv.reader(f))
    edit(rows)
    with (rec / relpath).open("w", newline="") as f:
        csv.writer(f, lineterminator="\n").writerows(rows)


def set_cell(row: int, column: str, value: str):
    def edit(rows):
        rows[row - 1][rows[0].index(column)] = value
    return edit


def copy_cell(row: int, column: str, from_row: int):
    return lambda rows: set_cell(row, column, rows[from_row - 1][rows[0].index(column)])(rows)


def drop_column(column: str):
    def edit(rows):
        k = rows[0].index(column)
        for row in rows:
            del row[k]
    return edit


def scale_columns(prefix: str, factor: float):
    def edit(rows):
        for k, name in enumerate(rows[0]):
            if name.startswith(prefix):
                for row in rows[1:]:
                    row[k] = str(float(row[k]) * factor)
    return edit


def keep_rows(n: int):
    return lambda rows: rows.__delitem__(slice(n + 1, None))


def drop_sensor(sensor: str):
    return lambda rows: rows.__setitem__(slice(None), [r for r in rows if r[1] != sensor])


def write_bytes(rec: Path, relpath: str, content: bytes) -> None:
    (rec / relpath).write_bytes(content)


def damage_png(rec: Path, relpath: str, keep: int | None = None) -> None:
    """Cut the PNG to its first `keep` bytes, or (keep None) flip a byte of its image data."""
    data = bytearray((rec / relpath).read_bytes())
    if keep is None:
        data[data.index(b"IDAT") + 4] ^= 0xFF
    (rec / relpath).write_bytes(bytes(data[:keep]))


def write_json(rec: Path, relpath: str, data) -> None:
    (rec / relpath).write_text(json.dumps(data))


def keypoint_values(n: int, fill: float = 0.5) -> dict:
    return {"version": 1.3, "people": [{"pose_keypoints_2d": [fill] * n}]}


R_CAMERA = make_meta().camera_pose.R_world_camera
KP = "keypoints/000001_keypoints.json"
PNG = "depth/000000.png"
Y, F, I, J = "recording.yaml", "depth/frames.csv", "imu.csv", "truth/joints.csv"

CASES = [
    # recording.yaml
    (lambda r: (r / Y).unlink(), Y, "missing; every recording folder needs a recording.yaml"),
    (lambda r: (r / Y).write_text("id: [unclosed\n"), Y, "not valid YAML"),
    (lambda r: (r / Y).write_text(""), Y, "empty file"),
    (lambda r: edit_yaml(r, set_key("colour_intrinsics", {})), Y, "unknown key colour_intrinsics; valid keys"),
    (lambda r: edit_yaml(r, set_key("depth_intrinsics.f_px", 3.0)), Y, "unknown key depth_intrinsics.f_px"),
    (lambda r: edit_yaml(r, del_key("participant")), Y, "missing key participant"),
    (lambda r: edit_yaml(r, set_key("test", "walk")), Y, "test: 'walk' is not one of 10mwt, tug"),
    (lambda r: edit_yaml(r, set_key("id", 12)), Y, "id: expected non-empty text, found 12 (quote it"),
    (lambda r: edit_yaml(r, set_key("version", 2)), Y, "version: found 2; this koopgait reads version 1"),
    (lambda r: edit_yaml(r, set_key("depth_intrinsics.fx_px", -20.0)), Y,
     "depth_intrinsics.fx_px: expected a positive number, found -20.0"),
    (lambda r: edit_yaml(r, set_key("depth_intrinsics.width_px", "wide")), Y,
     "depth_intrinsics.width_px: expected an integer, found 'wide'"),
    (lambda r: edit_yaml(r, set_key("depth_intrinsics.cx_px", 99.0)), Y, "principal point 99 lies outside"),
    (lambda r: edit_yaml(r, set_key("depth_intrinsics.distortion", "brown_conrady")), Y,
     "unknown key depth_intrinsics.distortion; valid keys here: width_px"),
    (lambda r: edit_yaml(r, set_key("color_intrinsics", {"width_px": 32, "height_px": 24, "fx_px": 30.0,
                                                         "fy_px": 30.0, "cx_px": 16.0, "cy_px": 12.0,
                                                         "distortion": "ftheta"})), Y,
     "color_intrinsics.distortion: 'ftheta' is not one of none, brown_conrady"),
    (lambda r: edit_yaml(r, set_key("color_to_depth", {"R": (1.01 * np.eye(3)).tolist(), "t_m": [0, 0, 0]})), Y,
     "color_to_depth.R: not a proper rotation"),
    (lambda r: edit_yaml(r, set_key("camera_to_world.R_world_camera", (1.01 * R_CAMERA).tolist())), Y,
     "camera_to_world.R_world_camera: not a proper rotation"),
    (lambda r: edit_yaml(r, set_key("camera_to_world.R_world_camera", (-R_CAMERA).tolist())), Y,
     "det = -1; expected orthonormal with det +1"),
    (lambda r: edit_yaml(r, set_key("camera_to_world.t_world_camera_m", [1.0, 2.0])), Y,
     "camera_to_world.t_world_camera_m: expected 3 finite numbers"),
    (lambda r: edit_yaml(r, set_key("camera_to_world", np.eye(4)[[0, 1, 2, 2]].tolist())), Y,
     "last row of the 4x4 matrix is [0.0, 0.0, 1.0, 0.0]; expected [0, 0, 0, 1]"),
    (lambda r: edit_yaml(r, set_key("imus.r_arm", "r_thigh")), Y, "imus.r_arm: 'r_arm' is not one of r_thigh"),
    (lambda r: edit_yaml(r, set_key("imus.r_thigh.link", "thigh")), Y,
     "imus.r_thigh.link: 'thigh' is not one of r_pelvis, r_thigh"),
    (lambda r: edit_yaml(r, set_key("imus.r_shank.R_link_sensor", np.diag([1.0, 1.0, 2.0]).tolist())), Y,
     "imus.r_shank.R_link_sensor: not a proper rotation"),
    (lambda r: edit_yaml(r, set_key("keypoints_in", "color")), Y,
     "keypoints_in: is color but recording.yaml has no"),
    # every mapping is strict: course (read by the outcomes) too
    (lambda r: edit_yaml(r, set_key("course.timed_form_m", 2.0)), Y,
     "unknown key course.timed_form_m; valid keys here: start_xy_m, direction_deg, walk_length_m, timed_from_m, "
     "timed_to_m, chair_xy_m, walk_out_m, stands, scene, distances_m"),
    (lambda r: edit_yaml(r, lambda data: data["course"].pop("timed_to_m")), Y,
     "course: has start_xy_m, direction_deg, timed_from_m but not timed_to_m; the timed walk's line needs all"),
    (lambda r: edit_yaml(r, set_key("course.timed_from_m", 9.0)), Y, "course.timed_from_m: 9 is not before "
                                                                      "timed_to_m 8"),
    (lambda r: edit_yaml(r, set_key("course.start_xy_m", [1.0])), Y, "course.start_xy_m: expected 2 finite numbers"),
    (lambda r: edit_yaml(r, set_key("course.stands", 0)), Y, "course.stands: expected an integer >= 1, found 0"),
    (lambda r: edit_yaml(r, set_key("course", [2.0, 8.0])), Y, "course: expected a mapping, found [2.0, 8.0]"),
    (lambda r: edit_yaml(r, set_key("imus.r_thigh.R_link", np.eye(3).tolist())), Y,
     "unknown key imus.r_thigh.R_link; valid keys here: link, R_link_sensor"),
    (lambda r: edit_yaml(r, set_key("camera_to_world.t_world_camera", [0.0, 0.0, 1.0])), Y,
     "unknown key camera_to_world.t_world_camera; valid keys here: R_world_camera, t_world_camera_m"),
    # depth/frames.csv and depth PNGs
    (lambda r: (r / "depth/000002.png").unlink(), F, "4 frames listed but depth/000002.png is missing"),
    (lambda r: (r / F).write_text(""), F, "empty file; expected a header row index,t_s"),
    (lambda r: edit_csv(r, F, keep_rows(0)), F, "0 data rows below the header; expected at least 1"),
    (lambda r: edit_csv(r, F, drop_column("t_s")), F, "missing columns t_s; expected index,t_s"),
    (lambda r: edit_csv(r, F, set_cell(4, "t_s", "0.1")), F,
     "row 4: t_s not increasing (0.100000 after 0.133333)"),
    (lambda r: edit_csv(r, F, copy_cell(3, "t_s", 2)), F, "row 3: duplicated t_s 0.100000"),
    (lambda r: edit_csv(r, F, set_cell(3, "index", "0")), F, "row 3: index 0 after 0; expected increasing"),
    (lambda r: edit_csv(r, F, set_cell(3, "index", "1.5")), F, "row 3: index is '1.5'; expected a non-negative"),
    (lambda r: cv2.imwrite(str(r / PNG), np.zeros((HEIGHT, WIDTH), np.uint8)), PNG, "8-bit image: wrong units"),
    (lambda r: cv2.imwrite(str(r / PNG), np.zeros((HEIGHT, WIDTH, 3), np.uint16)), PNG, "3 channels; expected"),
    (lambda r: write_bytes(r, PNG, b"\x89PNG\r\n\x1a\n garbage"), PNG, "unreadable or corrupt image"),
    (lambda r: write_bytes(r, PNG, b""), PNG, "empty file; expected a single-channel 16-bit depth PNG"),
    (lambda r: damage_png(r, PNG), PNG, "unreadable or corrupt image (CRC error in chunk 'IDAT')"),
    (lambda r: damage_png(r, PNG, keep=60), PNG, "unreadable or corrupt image (truncated inside chunk 'IDAT')"),
    (lambda r: write_bytes(r, PNG, b"GIF89a" + bytes(50)), PNG, "unreadable or corrupt image (no PNG signature)"),
    (lambda r: cv2.imwrite(str(r / PNG), np.zeros((HEIGHT, WIDTH - 1), np.uint16)), PNG,
     "image is 15x12 px but recording.yaml depth_intrinsics say 16x12"),
    # keypoints
    (lambda r: (r / KP).write_text("{"), KP, "not valid JSON"),
    (lambda r: write_json(r, KP, {"version": 1.3}), KP, 'no "people" list'),
    (lambda r: write_json(r, KP, {"people": [{"face_keypoints_2d": []}]}), KP,
     'people[0] has no "pose_keypoints_2d"'),
    (lambda r: write_json(r, KP, keypoint_values(74)), KP, "has 74 values, not a multiple of 3"),
    (lambda r: write_json(r, KP, keypoint_values(60)), KP, "has 20 keypoints; expected 25 (BODY_25), 18 (COCO-18), 17 (COCO-17)"),
    (lambda r: write_json(r, KP, keypoint_values(75, float("nan"))), KP, "holds NaN or inf"),
    (lambda r: write_json(r, KP, keypoint_values(75, 1.5)), KP, "has confidence 1.5; expected values in [0, 1]"),
    (lambda r: (r / "keypoints/000003_keypoints.json").unlink(), "keypoints",
     "lists 4 frames but keypoints/000003_keypoints.json is missing"),
    (lambda r: (r / "keypoints.csv").write_text("index,t_s\n"), ".",
     "both keypoints/ and keypoints.csv are present"),
    # imu.csv
    (lambda r: (r / I).unlink(), I,
     "recording.yaml lists IMUs r_thigh,r_shank,l_thigh,l_shank but imu.csv is missing"),
    (lambda r: (r / I).write_text(""), I, "empty file; expected a header row t_s,sensor,gyro_x"),
    (lambda r: edit_csv(r, I, drop_column("acc_z")), I, "missing columns acc_z"),
    (lambda r: edit_csv(r, I, lambda rows: rows[0].__setitem__(0, "time")), I, "missing columns t_s"),
    (lambda r: edit_csv(r, I, lambda rows: rows[5].append("1.0")), I, "row 6: 9 fields; expected 8"),
    (lambda r: edit_csv(r, I, drop_sensor("l_shank")), I,
     "no samples for l_shank, listed in recording.yaml; found r_thigh, r_shank, l_thigh"),
    (lambda r: edit_csv(r, I, set_cell(5, "gyro_y", "nan")), I, "row 5: NaN in gyro_y"),
    (lambda r: edit_csv(r, I, set_cell(5, "gyro_y", "")), I, "row 5: gyro_y is empty; expected a number"),
    (lambda r: edit_csv(r, I, set_cell(5, "acc_x", "fast")), I, "row 5: acc_x is 'fast'; expected a number"),
    (lambda r: edit_csv(r, I, set_cell(7, "sensor", "r_arm")), I, "row 7: sensor 'r_arm' is not one of r_thigh"),
    (lambda r: (edit_csv(r, I, set_cell(9, "t_s", "x")), edit_csv(r, I, set_cell(5, "acc_z", "y"))), I,
     "row 5: acc_z is 'y'; expected a number"),
    (lambda r: edit_csv(r, I, set_cell(5, "gyro_x", "x" * 200)), I,
     f"row 5: gyro_x is '{'x' * 27}...{'x' * 28}'; expected a number"),
    (lambda r: edit_csv(r, I, set_cell(6, "gyro_x", "1e200")), I,
     "sensor r_thigh: gyro magnitude p99 inf is beyond any gyroscope's range"),
    (lambda r: edit_csv(r, I, set_cell(6, "gyro_x", "1e309")), I, "row 6: inf in gyro_x"),
    (lambda r: write_bytes(r, I, (r / I).read_bytes().replace(b"r_shank", b"r_sh\xe4nk", 1)), I,
     "not a text file (not UTF-8)"),
    (lambda r: edit_csv(r, I, set_cell(4, "acc_y", "1" * 200_000)), I, "row 4: field larger than field limit"),
    (lambda r: edit_csv(r, I, set_cell(11, "t_s", "0.001")), I,
     "row 11: t_s not increasing for sensor r_shank (0.001000 after 0.058333)"),
    (lambda r: edit_csv(r, I, copy_cell(11, "t_s", 7)), I, "row 11: duplicated t_s 0.058333 for sensor r_shank"),
    (lambda r: edit_csv(r, I, scale_columns("acc_", 1 / 9.81)), I,
     "sensor r_thigh: acc magnitude median 1.01 looks like g units, expected m/s^2"),
    (lambda r: edit_csv(r, I, scale_columns("acc_", 0.3)), I, "is far from gravity (9.81)"),
    (lambda r: edit_csv(r, I, scale_columns("gyro_", 57.3)), I, "looks like deg/s, expected rad/s"),
    # truth
    (lambda r: edit_csv(r, J, drop_column("r_knee_y")), J, "missing columns r_knee_y; expected t_s,sternum_x"),
    (lambda r: edit_csv(r, J, set_cell(3, "activity", "running")), J, "row 3: activity 'running' is not one of"),
    (lambda r: edit_csv(r, J, set_cell(4, "r_knee_x", "")), J,
     "row 4: r_knee has some but not all of r_knee_x, r_knee_y, r_knee_z"),
    (lambda r: edit_csv(r, J, keep_rows(1)), J, "1 data rows below the header; expected at least 2"),
    (lambda r: edit_csv(r, J, set_cell(4, "t_s", "0.001")), J,
     "row 4: t_s not increasing (0.001000 after 0.005000)"),
    (lambda r: edit_csv(r, J, set_cell(4, "l_foot_z", "inf")), J, "row 4: inf in l_foot_z"),
    (lambda r: (r / J).unlink(), J, "missing, but truth/contacts.csv is present"),
    (lambda r: edit_csv(r, "truth/contacts.csv", set_cell(2, "r_contact", "2")), "truth/contacts.csv",
     "row 2: r_contact '2' is not one of 0, 1"),
    (lambda r: edit_csv(r, "truth/events.csv", set_cell(3, "foot", "x")), "truth/events.csv",
     "row 3: foot 'x' is not one of r, l"),
    (lambda r: edit_csv(r, "truth/events.csv", set_cell(2, "event", "stomp")), "truth/events.csv",
     "row 2: event 'stomp' is not one of heel_strike, toe_off"),
    (lambda r: edit_csv(r, "truth/events.csv", set_cell(3, "t_s", "0.0")), "truth/events.csv",
     "row 3: t_s decreasing (0.000000 after 0.010000)"),
]


@pytest.mark.parametrize("corrupt, relpath, problem", CASES, ids=[f"{c[1]}:{c[2][:40]}" for c in CASES])
def test_validation_error(rec, corrupt, relpath, problem):
    corrupt(rec)
    with pytest.raises(RecordingError) as error:
        rio.load_recording(rec)
    assert error.value.path == (rec / relpath if relpath != "." else rec)
    assert str(error.value) == f"{error.value.path}: {error.value.problem}"
    assert problem in error.value.problem


KEYPOINT_CSV_CASES = [
    (set_cell(2, "r_hip_conf", "1.2"), "row 2: r_hip_conf is 1.2; expected a confidence in [0, 1]"),
    (set_cell(3, "l_knee_u", ""), "row 3: l_knee_u/l_knee_v empty but l_knee_conf > 0"),
    (set_cell(5, "index", "9"), "frame 9 is not in depth/frames.csv"),
    (keep_rows(3), "no row for frame 3"),
    (set_cell(3, "t_s", "0.15"), "frame 1: t_s 0.150000 differs from depth/frames.csv (0.133333)"),
]


@pytest.mark.parametrize("edit, problem", KEYPOINT_CSV_CASES, ids=[c[1][:40] for c in KEYPOINT_CSV_CASES])
def test_keypoints_csv_validation_error(rec, edit, problem):
    confident = Keypoints2D(FRAME_T_S, np.ones((4, N_JOINTS, 2)), np.full((4, N_JOINTS), 0.9))
    rio.write_keypoints_csv(rec / "keypoints.csv", np.arange(4), confident)
    for path in (rec / "keypoints").iterdir():
        path.unlink()
    (rec / "keypoints").rmdir()
    edit_csv(rec, "keypoints.csv", edit)
    with pytest.raises(RecordingError) as error:
        rio.load_recording(rec)
    assert error.value.path == rec / "keypoints.csv"
    assert problem in error.value.problem


@pytest.mark.parametrize("chunk_rows", [1, 3, 1000])
def test_csv_is_checked_in_chunks_as_it_streams(tmp_path, sample, monkeypatch, chunk_rows):
    """Whatever the chunk size: the same records, and a bad cell reported at its spreadsheet row (blank
    lines count as rows)."""
    monkeypatch.setattr(rio, "CHUNK_ROWS", chunk_rows)
    path = tmp_path / "imu.csv"
    rio.write_imu_csv(path, sample.imu)
    assert_same(rio.read_imu_csv(path), sample.imu)
    lines = path.read_text().splitlines()
    lines.insert(4, "")
    lines[10] = lines[10].replace(lines[10].split(",")[2], "nan", 1)
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(RecordingError, match=r"imu.csv: row 11: NaN in gyro_x; expected a finite number$"):
        rio.read_imu_csv(path)


def test_not_a_folder(tmp_path):
    with pytest.raises(RecordingError, match="not a folder; expected a recording folder"):
        rio.load_recording(tmp_path / "nowhere")


def test_missing_frames_without_camera_file(rec):
    (rec / "depth" / "frames.csv").unlink()
    with pytest.raises(RecordingError, match=r"frames.csv: missing; expected depth/frames.csv"):
        rio.load_recording(rec)


@pytest.mark.parametrize("camera_file", ["camera.bag", "camera.db3"])
def test_camera_files_are_opened_through_sources(rec, camera_file):
    (rec / "depth" / "frames.csv").unlink()
    (rec / camera_file).write_bytes(b"")
    with pytest.raises(RecordingError, match=f"{camera_file}: the camera frames are in this file: open the "
                                             "folder with pipeline.sources.open_recording"):
        rio.load_recording(rec)
