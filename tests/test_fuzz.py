"""Fuzz the input parsers (issue 7): on random bytes and on mutated valid files, every parser either
returns a valid record or raises a koopgait error (pipeline.core.errors.KoopgaitError) whose one line names
the file, never another exception, and never hangs (each call gets TIME_LIMIT_S).

Hypothesis runs derandomized (a fixed sequence of examples, no example database), so the suite is
reproducible. The mutations are general (cells, lines, tokens, bytes); the extreme values that broke
parsers before (integers too large for a float, CSV fields over the csv module's limit, deep JSON
nesting, non-UTF-8 bytes, an alias bomb, NaN in a config, an overflowing gyro) each have an explicit test
at the bottom. The YAML parsers of configs and rigs are fuzzed again on UTF-8 text, so that more of the
mutations reach the YAML parser rather than the UTF-8 check.
"""

from __future__ import annotations

import contextlib
import math
import re
import signal
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from perception.noise import DepthNoiseModel, load_noise_model
from pipeline.core import recording as rio
from pipeline.core.config import Config, load_config
from pipeline.core.errors import KoopgaitError
from pipeline.core.records import (
    ACTIVITIES,
    FEET,
    GAIT_EVENT_KINDS,
    IMU_SENSORS,
    CameraIntrinsics,
    CameraPose,
    Contacts,
    GaitEvents,
    ImuPlacement,
    ImuStream,
    JointTrack,
    Keypoints2D,
    RecordingMeta,
)
from pipeline.simulator.recorder import read_rig

ROOT = Path(__file__).resolve().parents[1]
TIME_LIMIT_S = 10
MAX_EXAMPLES = 200
FUZZ = settings(max_examples=MAX_EXAMPLES, derandomize=True, database=None, deadline=None,
                report_multiple_bugs=False, suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])


class Hang(BaseException):
    """Raised by the alarm: a parser ran past TIME_LIMIT_S (BaseException, so no `except Exception` eats it)."""


@contextlib.contextmanager
def time_limit(seconds: int):
    def alarm(signum, frame):
        raise Hang(f"no answer within {seconds} s")

    previous = signal.signal(signal.SIGALRM, alarm)
    signal.alarm(seconds)
    try:
        yield
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, previous)


# --------------------------------------------------------------------------------------------------
# valid files to mutate


def _seed_files(folder: Path) -> dict[str, bytes]:
    """One small valid file per parser, written by koopgait's own writers (or shipped with it)."""
    intrinsics = CameraIntrinsics(16, 12, 20.0, 21.0, 8.0, 6.5)
    meta = RecordingMeta(id="fuzz-0001", test="tug", participant="P001", depth_intrinsics=intrinsics,
                         camera_pose=CameraPose(np.eye(3), np.array([0.0, -1.0, 1.0])),
                         imus=tuple(ImuPlacement(s, link) for s, link in zip(IMU_SENSORS, (1, 2, 4, 5))),
                         color_intrinsics=intrinsics, imu_clock_offset_s=0.01, course={"walk_length_m": 3.0})
    rio.write_meta(folder / "recording.yaml", meta)
    rng = np.random.default_rng(0)
    t = 0.1 + np.arange(6) / 120.0
    rio.write_imu_csv(folder / "imu.csv", [ImuStream(s, t, rng.normal(0, 0.3, (6, 3)),
                                                     np.array([0.0, 0.0, 9.81]) + rng.normal(0, 0.2, (6, 3)))
                                           for s in IMU_SENSORS])
    tt = np.arange(5) / 200.0
    joints = rng.normal(0.0, 0.5, (5, 7, 3))
    joints[2, 3] = np.nan
    rio.write_motion_csv(folder / "joints.csv", JointTrack(tt, joints, np.array([0, 0, 1, -1, 4], np.int8)))
    rio.write_frames_csv(folder / "frames.csv", np.array([0, 1, 2, 4]), np.array([0.0, 0.033, 0.067, 0.133]))
    person = np.column_stack([rng.uniform(0, 16, 25), rng.uniform(0, 12, 25), rng.uniform(0, 1, 25)])
    rio.write_openpose_json(folder / "keypoints.json", [person, person * [1, 1, 0.5]])
    rio.write_contacts_csv(folder / "contacts.csv", Contacts(tt, rng.random((5, 2)) < 0.5))
    rio.write_events_csv(folder / "events.csv", GaitEvents(np.array([0.1, 0.1, 0.4]), np.array(["r", "l", "r"]),
                                                          np.array(["heel_strike", "toe_off", "toe_off"])))
    uv = rng.uniform(0, 12, (4, 7, 2))
    conf = rng.uniform(0, 1, (4, 7))
    conf[1, 2] = 0.0
    uv[1, 2] = np.nan
    rio.write_keypoints_csv(folder / "keypoints.csv", np.array([0, 1, 2, 4]),
                            Keypoints2D(np.array([0.0, 0.033, 0.067, 0.133]), uv, conf))
    rio.write_depth_png(folder / "depth.png", rng.integers(0, 5000, (12, 16)).astype(np.uint16))
    files = {p.name: p.read_bytes() for p in folder.iterdir()}
    files["config.yaml"] = (ROOT / "configs" / "default.yaml").read_bytes()
    files["rig.yaml"] = (ROOT / "configs" / "rig_example.yaml").read_bytes()
    files["noise.yaml"] = (ROOT / "configs" / "depth_noise.yaml").read_bytes()
    return files


with tempfile.TemporaryDirectory(prefix="koopgait-fuzz-seeds-") as _folder:
    SEEDS = _seed_files(Path(_folder))

TOKENS = ["", " ", "nan", "NaN", "-nan", "inf", "-inf", "Infinity", "1e308", "1e309", "-1e309", "1e-320", "0",
          "-0", "-1", "2", "1.5", "0x1F", "1_000", "٣", "１", "9" * 30, "-" + "9" * 19, "\t", "\x00", "\x7f", "é",
          "\u2028", "\ufeff", '"', '""', "'", ",", ";", "#", "[", "]", "{", "}", ":", "- x", "&a x", "*a", "*b",
          "!!python/object/apply:os.system ['true']", "!!binary AAAA", "~", "null", "yes", "no", "true", "2001-01-01",
          ".nan", ".inf", "-.inf", "[1, 2]", "[1, 2, 3]", "[[1, 0, 0], [0, 1, 0], [0, 0, 1]]", "{a: 1}", "{}", "[]",
          "?", "|", ">", "%", "@", "`", "r_thigh", "l_shank", "walking", "heel_strike", "r", "l", "1", "0.5",
          "version", "people", "pose_keypoints_2d", "x" * 1000]
"""Replacement cells/values: numbers in every spelling, YAML/JSON/CSV syntax, unicode, names the parsers
know. Not here (they have their own tests below): integers beyond a float, fields beyond 131072 chars."""


@st.composite
def mutated(draw, seed: bytes) -> bytes:
    """`seed` with 1-4 mutations: a cell or YAML value replaced, lines deleted/duplicated/swapped, bytes
    flipped/inserted, or the file cut short."""
    data = bytearray(seed)
    for _ in range(draw(st.integers(1, 4))):
        kind = draw(st.sampled_from(["cell", "value", "delete", "duplicate", "swap", "flip", "insert", "cut",
                                     "number"]))
        lines = bytes(data).split(b"\n")
        if kind in ("cell", "value", "delete", "duplicate", "swap") and lines:
            i = draw(st.integers(0, len(lines) - 1))
            token = draw(st.sampled_from(TOKENS) | st.text(max_size=12)).encode("utf-8", "surrogatepass")
            if kind == "cell":
                cells = lines[i].split(b",")
                cells[draw(st.integers(0, len(cells) - 1))] = token
                lines[i] = b",".join(cells)
            elif kind == "value":
                key, sep, _ = lines[i].partition(b": ")
                lines[i] = key + (sep or b": ") + token
            elif kind == "delete":
                del lines[i]
            elif kind == "duplicate":
                lines.insert(i, lines[i])
            else:
                j = draw(st.integers(0, len(lines) - 1))
                lines[i], lines[j] = lines[j], lines[i]
            data = bytearray(b"\n".join(lines))
        elif kind == "number":
            text = bytes(data).decode("utf-8", "replace")
            numbers = [m.span() for m in re.finditer(r"-?\d+(\.\d+)?(e-?\d+)?", text)]
            if numbers:
                a, b = numbers[draw(st.integers(0, len(numbers) - 1))]
                data = bytearray((text[:a] + draw(st.sampled_from(TOKENS)) + text[b:]).encode())
        elif kind == "flip" and data:
            i = draw(st.integers(0, len(data) - 1))
            data[i] ^= draw(st.integers(1, 255))
        elif kind == "insert":
            i = draw(st.integers(0, len(data)))
            data[i:i] = draw(st.binary(min_size=1, max_size=8))
        elif kind == "cut" and data:
            del data[draw(st.integers(0, len(data) - 1)):]
    return bytes(data)


def inputs(seed: bytes):
    """Random bytes, random text, or a mutated valid file (most examples)."""
    return st.one_of(st.binary(max_size=600), st.text(max_size=300).map(lambda s: s.encode("utf-8", "surrogatepass")),
                     mutated(seed), mutated(seed), mutated(seed), mutated(seed))


def utf8_inputs(seed: bytes):
    """Valid UTF-8 only (as bytes): random text, or a mutated valid file with its bad bytes replaced."""
    return st.one_of(st.text(st.characters(codec="utf-8"), max_size=300),
                     mutated(seed).map(lambda b: b.decode("utf-8", "replace"))).map(lambda s: s.encode("utf-8"))


# --------------------------------------------------------------------------------------------------
# what a valid result is


def _increasing(t: np.ndarray, strict: bool = True) -> bool:
    step = np.diff(t)
    return bool(np.all(np.isfinite(t)) and np.all(step > 0 if strict else step >= 0))


def _finite(*arrays) -> bool:
    return all(np.all(np.isfinite(np.asarray(a, dtype=float))) for a in arrays)


def valid_meta(m) -> None:
    assert isinstance(m, RecordingMeta) and isinstance(m.id, str) and m.id.strip()
    assert m.test in ("10mwt", "tug", "5xsts", "gait4m", "fga", "free") and isinstance(m.participant, str)
    R = m.camera_pose.R_world_camera
    assert np.allclose(R.T @ R, np.eye(3), atol=1e-5) and _finite(m.camera_pose.t_world_camera_m)
    for c in (m.depth_intrinsics, m.color_intrinsics):
        if c is not None:
            assert c.width_px >= 1 and c.height_px >= 1 and c.fx_px > 0 and c.fy_px > 0
    assert math.isfinite(m.imu_clock_offset_s) and m.depth_scale_m > 0 and isinstance(m.course, dict)


def valid_imu(streams) -> None:
    assert isinstance(streams, tuple) and len({s.sensor for s in streams}) == len(streams)
    for s in streams:
        assert isinstance(s, ImuStream) and s.sensor in IMU_SENSORS and len(s.t_s) >= 2 and _increasing(s.t_s)
        assert s.gyro_rad_s.shape == s.acc_m_s2.shape == (len(s.t_s), 3) and _finite(s.gyro_rad_s, s.acc_m_s2)


def valid_motion(track) -> None:
    assert isinstance(track, JointTrack) and len(track.t_s) >= 2 and _increasing(track.t_s)
    j = track.joints_world_m
    assert j.shape == (len(track.t_s), 7, 3) and not np.any(np.isinf(j))
    assert np.array_equal(np.isnan(j).any(axis=2), np.isnan(j).all(axis=2))
    assert track.activity.shape == track.t_s.shape and np.all((track.activity >= -1) &
                                                               (track.activity < len(ACTIVITIES)))


def valid_frames(result) -> None:
    index, t_s = result
    assert index.dtype == np.int64 and len(index) >= 1 and np.all(index >= 0) and np.all(np.diff(index) > 0)
    assert len(t_s) == len(index) and _increasing(t_s)


def valid_people(people) -> None:
    assert people.ndim == 3 and people.shape[2] == 3 and (people.shape[0] == 0 or people.shape[1] in (18, 25))
    assert _finite(people) and np.all((people[..., 2] >= 0) & (people[..., 2] <= 1))


def valid_contacts(c) -> None:
    assert isinstance(c, Contacts) and _increasing(c.t_s) and c.contact.shape == (len(c.t_s), len(FEET))
    assert c.contact.dtype == bool


def valid_events(e) -> None:
    assert isinstance(e, GaitEvents) and _increasing(e.t_s, strict=False)
    assert len(e.foot) == len(e.kind) == len(e.t_s)
    assert set(e.foot.tolist()) <= set(FEET) and set(e.kind.tolist()) <= set(GAIT_EVENT_KINDS)


def valid_keypoints(result) -> None:
    index, k = result
    assert isinstance(k, Keypoints2D) and len(index) == len(k.t_s) and _increasing(k.t_s) and np.all(index >= 0)
    assert k.uv_px.shape == (len(index), 7, 2) and k.confidence.shape == (len(index), 7)
    assert np.all((k.confidence >= 0) & (k.confidence <= 1))
    seen = k.confidence > 0
    assert _finite(k.uv_px[seen]) and np.all(np.isnan(k.uv_px[~seen]))


def valid_config(c) -> None:
    assert isinstance(c, Config)


def valid_pose(pose) -> None:
    assert isinstance(pose, CameraPose)
    R = pose.R_world_camera
    assert np.allclose(R.T @ R, np.eye(3), atol=1e-6) and _finite(pose.t_world_camera_m)


def valid_noise(m) -> None:
    assert isinstance(m, DepthNoiseModel) and min(m.a_m, m.b, m.c_per_m) >= 0 and _finite(m.a_m, m.b, m.c_per_m)
    assert m.range_m is None or 0 <= m.range_m[0] < m.range_m[1]


def valid_png(counts) -> None:
    assert counts.dtype == np.uint16 and counts.ndim == 2


@dataclass(frozen=True)
class Target:
    parse: Callable[[Path], object]
    valid: Callable[[object], None]
    seed: str
    """Key of SEEDS: the valid file the mutations start from."""


TARGETS = {
    "read_meta": Target(rio.read_meta, valid_meta, "recording.yaml"),
    "read_imu_csv": Target(rio.read_imu_csv, valid_imu, "imu.csv"),
    "read_motion_csv": Target(rio.read_motion_csv, valid_motion, "joints.csv"),
    "read_frames_csv": Target(rio.read_frames_csv, valid_frames, "frames.csv"),
    "read_openpose_json": Target(rio.read_openpose_json, valid_people, "keypoints.json"),
    "read_contacts_csv": Target(rio.read_contacts_csv, valid_contacts, "contacts.csv"),
    "read_events_csv": Target(rio.read_events_csv, valid_events, "events.csv"),
    "read_keypoints_csv": Target(rio.read_keypoints_csv, valid_keypoints, "keypoints.csv"),
    "read_depth_png": Target(rio.read_depth_png, valid_png, "depth.png"),
    "load_config": Target(load_config, valid_config, "config.yaml"),
    "read_rig": Target(read_rig, valid_pose, "rig.yaml"),
    "load_noise_model": Target(load_noise_model, valid_noise, "noise.yaml"),
}


def check(target: Target, path: Path) -> None:
    """The contract: a valid record, or one KoopgaitError line naming the file; anything else fails."""
    try:
        with time_limit(TIME_LIMIT_S):
            result = target.parse(path)
    except KoopgaitError as exc:
        message = str(exc)
        assert "\n" not in message and str(path) in message, message
        return
    target.valid(result)


@pytest.fixture(scope="module")
def folder(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("fuzz")


def test_the_seeds_are_valid(folder):
    for target in TARGETS.values():
        path = folder / f"seed-{target.seed}"
        path.write_bytes(SEEDS[target.seed])
        target.valid(target.parse(path))


def _fuzz(name: str, utf8: bool = False):
    """The fuzz test of TARGETS[name] on any bytes; with utf8, the same contract on valid UTF-8 text only."""
    target = TARGETS[name]
    tag = "_utf8" if utf8 else ""

    def fuzz(folder, data):
        path = folder / f"{name}{tag}-{target.seed}"
        path.write_bytes(data)
        check(target, path)

    fuzz.__name__ = fuzz.__qualname__ = f"test_fuzz_{name}{tag}"
    return FUZZ(given(data=(utf8_inputs if utf8 else inputs)(SEEDS[target.seed]))(fuzz))


TEXT_TARGETS = ("load_config", "read_rig")
"""The parsers fuzzed on valid UTF-8 text too (test_fuzz_{name}_utf8), beside every target on any bytes."""

for _name, _utf8 in [*((name, False) for name in TARGETS), *((name, True) for name in TEXT_TARGETS)]:
    _test = _fuzz(_name, _utf8)  # test_fuzz_{name}[_utf8], a module-level test pytest collects
    globals()[_test.__name__] = _test


# --------------------------------------------------------------------------------------------------
# extreme values, one explicit test each


HUGE = "9" * 400
"""An integer YAML / JSON / CSV accept as a number but no float holds (OverflowError on conversion)."""


def _edit(seed: str, old: str, new: str) -> bytes:
    text = SEEDS[seed].decode()
    assert old in text, (seed, old)
    return text.replace(old, new, 1).encode()


def _field_too_large(seed: str) -> bytes:
    lines = SEEDS[seed].decode().splitlines()
    return ("\n".join([lines[0], lines[1] + "x" * 200_000, *lines[2:]]) + "\n").encode()


def _nested(depth: int) -> bytes:
    return ("[" * depth + "]" * depth).encode()


def _noise_with_huge_a() -> bytes:
    text = SEEDS["noise.yaml"].decode()
    return re.sub(r"^a_m: .*$", f"a_m: {HUGE}", text, count=1, flags=re.M).encode()


TOO_BIG = "<an integer of about 400 digits>"
EXTREMES = [  # (test id, parser, file content, the problem the error must state; None: a valid result)
    ("meta_huge_scalar", "read_meta",
     lambda: _edit("recording.yaml", "depth_scale_m: 0.001", f"depth_scale_m: {HUGE}"),
     f"depth_scale_m: expected a finite number, found {TOO_BIG}"),
    ("meta_huge_in_array", "read_meta",
     lambda: _edit("recording.yaml", "t_world_camera_m: [0.0", f"t_world_camera_m: [{HUGE}"),
     f"camera_to_world.t_world_camera_m: expected 3 finite numbers (nested lists of finite numbers), found [{TOO_BIG}"),
    ("config_huge_float", "load_config", lambda: f"fusion:\n  graph:\n    huber_k: {HUGE}\n".encode(),
     f"fusion.graph.huber_k: expected a finite number, found {TOO_BIG}"),
    ("noise_huge", "load_noise_model", _noise_with_huge_a, f"a_m must be a finite number, found {TOO_BIG}"),
    ("rig_beyond_int64", "read_rig", lambda: _edit("rig.yaml", "[4.0, -4.0, 1.0]", "[20000000000000000000, -4.0, 1.0]"),
     None),
    ("rig_huge", "read_rig", lambda: _edit("rig.yaml", "[4.0, -4.0, 1.0]", f"[{HUGE}, -4.0, 1.0]"),
     "camera.position_m must be three numbers"),
    ("openpose_huge", "read_openpose_json",
     lambda: re.sub(rb"\[[-0-9.e]+,", b"[" + HUGE.encode() + b",", SEEDS["keypoints.json"], count=1),
     "people[0].pose_keypoints_2d holds an integer too large for a float"),
    ("openpose_5000_digits", "read_openpose_json",
     lambda: re.sub(rb"\[[-0-9.e]+,", b"[" + b"9" * 5000 + b",", SEEDS["keypoints.json"], count=1),
     "not valid JSON (Exceeds the limit (4300 digits)"),
    ("openpose_deep_nesting", "read_openpose_json", lambda: _nested(100_000), "not valid JSON (nested too deeply)"),
    ("frames_index_beyond_int64", "read_frames_csv", lambda: _edit("frames.csv", "\n1,", "\n" + "9" * 30 + ","),
     "row 3: index is '" + "9" * 30 + "'; expected a non-negative integer (at most 18 digits)"),
    *((f"{seed.split('.')[0]}_field_too_large", name, (lambda seed=seed: _field_too_large(seed)),
       "row 2: field larger than field limit (131072)")
      for name, seed in (("read_imu_csv", "imu.csv"), ("read_motion_csv", "joints.csv"),
                         ("read_frames_csv", "frames.csv"), ("read_contacts_csv", "contacts.csv"),
                         ("read_events_csv", "events.csv"), ("read_keypoints_csv", "keypoints.csv"))),
    ("meta_not_utf8", "read_meta", lambda: SEEDS["recording.yaml"].replace(b"P001", b"P\xff01"),
     "not UTF-8 text (byte 0xff at offset"),
    ("config_not_utf8", "load_config", lambda: b"fusion:\n  method: \x80\n", "not UTF-8 text (byte 0x80 at offset 18)"),
    ("rig_not_utf8", "read_rig", lambda: b"camera: {position_m: [0, 0, 1], yaw_deg: \xb0}\n",
     "not UTF-8 text (byte 0xb0 at offset 41)"),
    ("meta_bad_date", "read_meta", lambda: _edit("recording.yaml", "participant: P001", "participant: 2001-13-45"),
     "not valid YAML (a value that cannot be read: month must be in 1..12)"),
    ("config_deep_nesting", "load_config", lambda: _nested(10_000), "not valid YAML"),
]


@pytest.mark.parametrize("name, data, problem", [pytest.param(name, make, problem, id=case)
                                                 for case, name, make, problem in EXTREMES])
def test_extreme_value(folder, name, data, problem):
    path = folder / f"extreme-{name}"
    path.write_bytes(data())
    check(TARGETS[name], path)
    if problem is not None:
        with pytest.raises(KoopgaitError) as info:
            TARGETS[name].parse(path)
        assert problem in str(info.value) and len(str(info.value)) < 1000, str(info.value)[:2000]


@pytest.mark.parametrize("depth", [6, 8])
def test_alias_bomb_message_is_bounded(folder, depth):
    """A small recording.yaml whose bad value is an aliased structure (6 levels: a million strings, 8: a
    hundred million) gives a short message, at once: the value is quoted without building its repr."""
    levels = "\n".join(["  l0: &l0 [x, x, x, x, x, x, x, x, x, x]"] +
                       [f"  l{i}: &l{i} [" + ", ".join([f"*l{i - 1}"] * 10) + "]" for i in range(1, depth)])
    text = re.sub(r"^participant: .*\n", "", SEEDS["recording.yaml"].decode(), flags=re.M)
    text = re.sub(r"^course:.*\n(  .*\n)*", "course:\n" + levels + "\n", text, flags=re.M)
    path = folder / "bomb.yaml"
    path.write_text(text + f"participant: *l{depth - 1}\n")
    with time_limit(2), pytest.raises(KoopgaitError) as info:
        rio.read_meta(path)
    assert "participant: expected non-empty text, found [[[" in str(info.value)
    assert len(str(info.value)) < 500, f"{len(str(info.value))} characters"


@pytest.mark.parametrize("value", [".nan", ".inf", "-.inf"])
def test_config_refuses_nan(folder, value):
    path = folder / "nan.yaml"
    path.write_text(f"fusion:\n  graph:\n    huber_k: {value}\n")
    with pytest.raises(KoopgaitError, match="fusion.graph.huber_k: expected a finite number"):
        load_config(path)


def test_imu_units_check_sees_overflowing_gyro(folder):
    """A gyro of 1e200 rad/s is finite, but its norm overflows to inf (the p99 of infs was NaN, which
    passed the check)."""
    path = folder / "imu-1e200.csv"
    text = SEEDS["imu.csv"].decode().splitlines()
    rows = [text[0]] + [",".join(line.split(",")[:2] + ["1e200"] + line.split(",")[3:]) for line in text[1:]]
    path.write_text("\n".join(rows) + "\n")
    with pytest.raises(KoopgaitError, match="gyro magnitude p99 inf is beyond any gyroscope's range"):
        rio.read_imu_csv(path)
