"""Bad inputs through the real command line (issue 7): one clear line, a non-zero exit, nothing half-written.

Every case damages a copy of a small shared recording (or writes a bad config, model, rig or stage
artifact), runs `python -m pipeline.cli ...` in a child process, and is checked twice:

- test_one_clear_line: exit code 2 (InputError), no traceback, exactly one `koopgait: error:` line, the
  last line of stderr (other lines may only be log records), which names the file and the problem and
  stays short; the child finishes within the case's time limit and below its memory limit.
- test_nothing_half_written: the output the command was asked to write is absent afterwards, or, where
  it existed before, byte-identical; no temporary leftovers beside it.

Each child runs once (a module cache); the two checks are separate tests, so a known bug in one stays
visible (xfail, strict) without hiding the other. tests/pipeline/test_recording.py covers the readers'
messages at the function level; here they are checked end to end, as a user meets them.
"""

from __future__ import annotations

import hashlib
import importlib.util
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import cv2
import numpy as np
import pytest

from pipeline.core import recording as rio
from pipeline.core.config import load_config
from pipeline.core.records import IMU_SENSORS, Contacts, GaitEvents, ImuStream, JointTrack
from pipeline.simulator.recorder import simulate_recording

ROOT = Path(__file__).resolve().parents[1]
SMALL = ["simulator.camera.width_px=212", "simulator.camera.height_px=120",
         "simulator.camera.fx_px=106", "simulator.camera.fy_px=106"]
BASE_FRAMES = 150
"""The shared recording is a simulated 4 m walk cut to its first 5 s."""
MAX_RSS_MB = 600
"""Peak resident memory of a child that stops at a bad input (the perception stage imports Open3D)."""
MAX_LINE = 2000
"""An error line longer than this is a dump, not a clear message (a list of the valid keys fits)."""
LOG_RECORD = re.compile(r"^(DEBUG|INFO|WARNING|ERROR|CRITICAL) [\w.]+: ")


# --------------------------------------------------------------------------------------------------
# the shared inputs


def _readers_test_module():
    """tests/perception/test_readers.py, for its real .db3 writer and its librealsense 2.55 .bag."""
    spec = importlib.util.spec_from_file_location("_koopgait_test_readers",
                                                  ROOT / "tests" / "perception" / "test_readers.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules.setdefault(spec.name, module)
    spec.loader.exec_module(module)
    return module


def _trim(rec: Path, n_frames: int) -> None:
    """Cut a recording folder to its first `n_frames` camera frames (IMU and truth to the same time)."""
    index, t_s = rio.read_frames_csv(rec / rio.FRAMES_FILE)
    end = t_s[n_frames - 1] + 0.05
    for i in index[n_frames:]:
        (rec / "depth" / rio.depth_png_name(int(i))).unlink()
        (rec / rio.KEYPOINTS_DIR / rio.keypoints_json_name(int(i))).unlink()
    rio.write_frames_csv(rec / rio.FRAMES_FILE, index[:n_frames], t_s[:n_frames])
    streams = rio.read_imu_csv(rec / rio.IMU_FILE)
    rio.write_imu_csv(rec / rio.IMU_FILE, [ImuStream(s.sensor, s.t_s[s.t_s < end], s.gyro_rad_s[s.t_s < end],
                                                     s.acc_m_s2[s.t_s < end]) for s in streams])
    joints = rio.read_motion_csv(rec / rio.JOINTS_FILE)
    keep = joints.t_s < end
    rio.write_motion_csv(rec / rio.JOINTS_FILE, JointTrack(joints.t_s[keep], joints.joints_world_m[keep],
                                                           joints.activity[keep]))
    contacts = rio.read_contacts_csv(rec / rio.CONTACTS_FILE)
    keep = contacts.t_s < end
    rio.write_contacts_csv(rec / rio.CONTACTS_FILE, Contacts(contacts.t_s[keep], contacts.contact[keep]))
    events = rio.read_events_csv(rec / rio.EVENTS_FILE)
    keep = events.t_s < end
    rio.write_events_csv(rec / rio.EVENTS_FILE, GaitEvents(events.t_s[keep], events.foot[keep], events.kind[keep]))
    (rec / "truth" / "keypoint_errors.csv").unlink(missing_ok=True)


@dataclass(frozen=True)
class Inputs:
    """What the cases start from: a valid recording, its perception artifact, camera files, a noise model."""

    base: Path
    perceived: Path
    noise: Path
    db3: Path
    bag: Path
    readers: object


@pytest.fixture(scope="module")
def inputs(tmp_path_factory) -> Inputs:
    from perception.noise import load_noise_model, save_noise_model
    from pipeline.run import process_recording

    root = tmp_path_factory.mktemp("bad-inputs")
    base = root / "base"
    simulate_recording(base, "gait4m", 3, 0, load_config(None, SMALL).simulator)
    _trim(base, BASE_FRAMES)
    rio.load_recording(base)
    noise = root / "noise.yaml"
    save_noise_model(load_noise_model().for_focal_length(106), noise)
    perceived = root / "perceived"
    process_recording(base, perceived, load_config(None, [f"perception.depth.noise_model={noise}"]),
                      to_stage="perception")
    readers = _readers_test_module()
    db3 = readers.write_db3(root / "depth.db3", readers.depth_counts())
    bag = readers.realsense_255_bag(root)
    return Inputs(base, perceived, noise, db3, bag, readers)


# --------------------------------------------------------------------------------------------------
# the cases


@dataclass
class Setup:
    """One case's folder: `copy()` gives a fresh copy of the shared recording; `out` is the output path."""

    inputs: Inputs
    folder: Path

    @property
    def out(self) -> Path:
        return self.folder / "outputs" / "out"

    def copy(self, name: str = "rec") -> Path:
        return Path(shutil.copytree(self.inputs.base, self.folder / name))

    def run(self, rec: Path, *extra: str) -> list[str]:
        """argv of `koopgait run REC --out OUT --to perception` with the test's noise model."""
        return ["run", str(rec), "--out", str(self.out), "--to", "perception",
                "--set", f"perception.depth.noise_model={self.inputs.noise}", *extra]


@dataclass(frozen=True)
class Case:
    name: str
    build: Callable[[Setup], tuple[list[str], Path]]
    """Makes the bad input; returns the command line and the file the message must name."""
    problem: str
    """Text the error line must hold."""
    limit_s: float = 60.0
    """The child must be done within this (it is killed 3 s later)."""
    quick_as: str | None = None
    """A case running the same command on a small file: this one may take at most 40% and 0.3 s longer
    (it must stop at the start of its big file; both pay the same start-up)."""
    max_rss_mb: float = MAX_RSS_MB
    line_bug: str | None = None
    """xfail reason of test_one_clear_line (a known bug elsewhere)."""
    write_bug: str | None = None
    """xfail reason of test_nothing_half_written."""


def _lines(path: Path) -> list[str]:
    return path.read_text().splitlines()


def _write_lines(path: Path, lines: list[str]) -> None:
    path.write_text("\n".join(lines) + "\n")


def _set_cell(path: Path, row: int, column: str, value: str) -> None:
    """Spreadsheet `row` (the header is row 1) of CSV `path`: set `column` to `value`."""
    lines = _lines(path)
    k = lines[0].split(",").index(column)
    cells = lines[row - 1].split(",")
    cells[k] = value
    lines[row - 1] = ",".join(cells)
    _write_lines(path, lines)


def _replace(path: Path, old: str, new: str) -> None:
    """Replace the first `old` in the text file `path` (which must hold it) by `new`."""
    text = path.read_text()
    assert old in text, (path, old)
    path.write_text(text.replace(old, new, 1))


def _edit_imu(path: Path, gyro: float = 1.0, acc: float = 1.0, drop: str | None = None) -> None:
    streams = [ImuStream(s.sensor, s.t_s, s.gyro_rad_s * gyro, s.acc_m_s2 * acc)
               for s in rio.read_imu_csv(path) if s.sensor != drop]
    rio.write_imu_csv(path, streams)


def _file_case(relpath: str, edit: Callable[[Path], object], names: str | None = None
               ) -> Callable[[Setup], tuple[list[str], Path]]:
    """`koopgait run` on a copy of the recording whose `relpath` (a file or folder) `edit` changed (or
    removed); the message must name `names` (default: relpath; "." the recording folder)."""
    def build(s: Setup):
        rec = s.copy()
        edit(rec / relpath)
        return s.run(rec), rec / (relpath if names is None else names)
    return build


def _imu_case(edit: Callable[[Path], object]) -> Callable[[Setup], tuple[list[str], Path]]:
    return _file_case(rio.IMU_FILE, edit)


def _swap_first_times(path: Path) -> None:
    """Rows 2 and 6 of imu.csv are r_thigh's first two samples (four sensors share each time)."""
    lines = _lines(path)
    a, b = lines[1].split(","), lines[5].split(",")
    a[0], b[0] = b[0], a[0]
    lines[1], lines[5] = ",".join(a), ",".join(b)
    _write_lines(path, lines)


def _duplicate_row(path: Path, row: int) -> None:
    lines = _lines(path)
    _write_lines(path, lines[:row] + [lines[row - 1]] + lines[row:])


def _huge_imu(path: Path) -> None:
    """About 500 000 rows (a 17-minute session), the 3rd with a NaN: the error needs only the start."""
    lines = _lines(path)
    _write_lines(path, lines[:2] + ["0.000000,r_shank,nan,0,0,0,0,9.81"] + lines[1:] * (500_000 // len(lines)))


def _epoch_clock_without_motion(path: Path) -> None:
    """Sample times in Unix epoch seconds and a gyro reading zero: nothing aligns the IMU with the camera."""
    streams = [ImuStream(s.sensor, s.t_s + 1.7e9, 0.0 * s.gyro_rad_s, s.acc_m_s2) for s in rio.read_imu_csv(path)]
    rio.write_imu_csv(path, streams)


def _eight_bit(path: Path) -> None:
    counts = rio.read_depth_png(path)
    cv2.imwrite(str(path), (counts // 40).clip(0, 255).astype(np.uint8))


def _in_metres(depth: Path) -> None:
    for png in sorted(depth.glob("*.png")):
        rio.write_depth_png(png, np.round(rio.read_depth_png(png) / 1000.0).astype(np.uint16))


def _truncate(path: Path, fraction: float = 0.5) -> None:
    data = path.read_bytes()
    path.write_bytes(data[: int(len(data) * fraction)])


def _alias_bomb(path: Path) -> None:
    """A 1 kB recording.yaml whose participant is an aliased list of a million strings ('billion laughs')."""
    levels = ["  l0: &l0 [x, x, x, x, x, x, x, x, x, x]"]
    levels += [f"  l{i}: &l{i} [" + ", ".join([f"*l{i - 1}"] * 10) + "]" for i in range(1, 6)]
    text = re.sub(r"^participant: .*\n", "", path.read_text(), flags=re.M)
    text = re.sub(r"^course:\n(  .*\n)*", "course:\n" + "\n".join(levels) + "\n", text, flags=re.M)
    path.write_text(text + "participant: *l5\n")


def _recording_case(name: str, edit: Callable[[Path], object], relpath: str, problem: str,
                    names: str | None = None, **kw) -> Case:
    return Case(name, _file_case(relpath, edit, names), problem, **kw)


def _yaml(old: str, new: str) -> Callable[[Path], None]:
    return lambda path: _replace(path, old, new)


def _case_db3(s: Setup):
    rec = s.inputs.readers.make_folder(s.folder / "rec", s.inputs.db3)
    _truncate(rec / "camera.db3")
    return s.run(rec), rec / "camera.db3"


def _case_bag(s: Setup):
    rec = s.inputs.readers.make_folder(s.folder / "rec", s.inputs.bag)
    _truncate(rec / "camera.bag")
    return s.run(rec), rec / "camera.bag"


def _case_empty_folder(s: Setup):
    (s.folder / "empty").mkdir()
    return s.run(s.folder / "empty"), s.folder / "empty" / rio.META_FILE


def _config_file(s: Setup, text: str | bytes) -> Path:
    path = s.folder / "config.yaml"
    path.write_bytes(text if isinstance(text, bytes) else text.encode())
    return path


def _case_config_unknown_key(s: Setup):
    path = _config_file(s, "fusion:\n  methd: koopman\n")
    return s.run(s.inputs.base, "--config", str(path)), path


def _case_config_not_utf8(s: Setup):
    path = _config_file(s, b"fusion:\n  method: \xff\xfe\n")
    return s.run(s.inputs.base, "--config", str(path)), path


def _case_config_huge_int(s: Setup):
    path = _config_file(s, "perception:\n  depth:\n    voxel_size_m: " + "9" * 400 + "\n")
    return s.run(s.inputs.base, "--config", str(path)), path


def _options_case(*options: str) -> Callable[[Setup], tuple[list[str], Path]]:
    """`koopgait run` on the good recording with bad `options`: the message must name the first option."""
    def build(s: Setup):
        return s.run(s.inputs.base, *options), Path(options[0])
    return build


def _case_noise_model_missing(s: Setup):
    missing = s.folder / "no-such-noise.yaml"
    return s.run(s.inputs.base, "--set", f"perception.depth.noise_model={missing}"), missing


def _koopman_variant(s: Setup, change: Callable[[dict], None] | None) -> Path:
    """A copy of the shipped Koopman artifact with its header changed (or truncated, for None)."""
    from learning.train import KOOPMAN_MODEL

    path = s.folder / "koopman.npz"
    if change is None:
        path.write_bytes(KOOPMAN_MODEL.read_bytes()[:5000])
        return path
    with np.load(KOOPMAN_MODEL, allow_pickle=False) as data:
        arrays = {k: data[k] for k in data.files}
    header = json.loads(str(arrays.pop("header")))
    change(header)
    np.savez(path, header=np.array(json.dumps(header)), **arrays)
    return path


def _models_case(change: Callable[[dict], None] | None, contact: bool = False):
    def build(s: Setup):
        from learning.train import CONTACT_MODEL

        model = CONTACT_MODEL if contact else _koopman_variant(s, change)
        csv = s.inputs.base / rio.JOINTS_FILE
        return ["models", "evaluate", str(csv), "--koopman", str(model), "--json", str(s.out)], model
    return build


def _case_motion_inf(s: Setup):
    csv = s.folder / "motion.csv"
    shutil.copy(s.inputs.base / rio.JOINTS_FILE, csv)
    _set_cell(csv, 5, "r_knee_z", "inf")
    return ["models", "evaluate", str(csv), "--json", str(s.out)], csv


def _stage_case(kind: str):
    def build(s: Setup):
        s.out.mkdir(parents=True)
        stages = s.out / "stages"
        stages.mkdir()
        perception = stages / "perception.npz"
        shutil.copy(s.inputs.perceived / "stages" / "perception.npz", perception)
        if kind == "other_recording":
            rec = s.copy("other")
            _replace(rec / rio.META_FILE, "id: gait4m-P003-s0", "id: gait4m-P004-s0")
        else:
            rec = s.inputs.base
            _truncate(perception)
        argv = ["run", str(rec), "--out", str(s.out), "--from", "init", "--to", "init"]
        return argv, perception
    return build


def _case_stage_missing(s: Setup):
    return ["run", str(s.inputs.base), "--out", str(s.out), "--from", "init", "--to", "init"], \
        s.out / "stages" / "perception.npz"


def _case_run_into_existing_output(s: Setup):
    """A bad recording run into a finished output folder, with another config: the folder must stay as it was."""
    shutil.copytree(s.inputs.perceived, s.out)
    rec = s.copy()
    _set_cell(rec / rio.IMU_FILE, 9, "gyro_y", "nan")
    return s.run(rec, "--method", "vision"), rec / rio.IMU_FILE


def _case_evaluate_other_truth(s: Setup):
    run_out = s.folder / "run"
    shutil.copytree(s.inputs.perceived, run_out)
    shutil.copy(s.inputs.perceived / "stages" / "perception.npz", run_out / "stages" / "graph.npz")
    argv = ["evaluate", str(run_out), "--truth", str(s.inputs.base), "--json", str(s.out)]
    return argv, run_out / "stages" / "graph.npz"


def _case_evaluate_other_recording(s: Setup):
    from pipeline.core.stages import save_stage

    run_out = s.folder / "run"
    truth = rio.read_motion_csv(s.inputs.base / rio.JOINTS_FILE)
    save_stage(run_out, "graph", {"t_s": truth.t_s, "joints_m": truth.joints_world_m}, "0", "gait4m-P003-s0",
               {"method": "vision"})
    other = s.copy("other")
    _replace(other / rio.META_FILE, "id: gait4m-P003-s0", "id: gait4m-P004-s0")
    return ["evaluate", str(run_out), "--truth", str(other), "--json", str(s.out)], run_out


def _case_simulate_bad_motion(s: Setup):
    csv = s.folder / "motion.csv"
    shutil.copy(s.inputs.base / rio.JOINTS_FILE, csv)
    lines = _lines(csv)
    lines[3], lines[4] = lines[4], lines[3]
    _write_lines(csv, lines)
    return ["simulate", "--motion", str(csv), "--out", str(s.out)] + [f"--set={o}" for o in SMALL], csv


def _case_simulate_rig_not_utf8(s: Setup):
    rig = s.folder / "rig.yaml"
    rig.write_bytes(b"camera: {position_m: [0, 0, 1], yaw_deg: \xb0}\n")
    return ["simulate", "--test", "gait4m", "--rig", str(rig), "--out", str(s.out)] + [f"--set={o}" for o in SMALL], rig


def _case_simulate_into_existing(s: Setup):
    s.out.mkdir(parents=True)
    (s.out / "notes.txt").write_text("someone's data\n")
    return ["simulate", "--test", "gait4m", "--out", str(s.out)] + [f"--set={o}" for o in SMALL], s.out


def _case_calibrate_empty(s: Setup):
    (s.folder / "wall").mkdir()
    return ["calibrate-depth", str(s.folder / "wall"), "--out", str(s.out)], s.folder / "wall" / rio.META_FILE


def _case_not_a_folder(s: Setup):
    return s.run(s.inputs.base / rio.IMU_FILE), s.inputs.base / rio.IMU_FILE


def _fifo(path: Path) -> None:
    """A FIFO with no writer in place of `path`: open() on it would block forever."""
    path.unlink()
    os.mkfifo(path)


def _dev_zero(path: Path) -> None:
    """A symlink to /dev/zero in place of `path`: its st_size is 0 and reading it never ends."""
    path.unlink()
    path.symlink_to("/dev/zero")


def _case_config_out_of_range(s: Setup):
    path = _config_file(s, "perception:\n  depth:\n    sor_neighbors: -5\n")
    return s.run(s.inputs.base, "--config", str(path)), path


def _case_config_fifo(s: Setup):
    path = s.folder / "config.yaml"
    os.mkfifo(path)
    return s.run(s.inputs.base, "--config", str(path)), path


def _inspect_case(relpath: str, edit: Callable[[Path], object], *extra: str
                  ) -> Callable[[Setup], tuple[list[str], Path]]:
    """`koopgait inspect` on a copy of the recording whose `relpath` `edit` changed."""
    def build(s: Setup):
        rec = s.copy()
        edit(rec / relpath)
        return ["inspect", str(rec), *extra], rec / relpath
    return build


def _flip_middle_byte(path: Path) -> None:
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF
    path.write_bytes(bytes(data))


def _case_model_nan(s: Setup):
    """A copy of the shipped Koopman artifact with a NaN in its first float array."""
    from learning.train import KOOPMAN_MODEL

    with np.load(KOOPMAN_MODEL, allow_pickle=False) as data:
        arrays = {k: data[k] for k in data.files}
    name = next(k for k in sorted(arrays) if arrays[k].dtype.kind == "f" and arrays[k].size)
    arrays[name] = arrays[name].copy()
    arrays[name].flat[0] = np.nan
    path = s.folder / "koopman.npz"
    np.savez(path, **arrays)
    return ["models", "evaluate", str(s.inputs.base / rio.JOINTS_FILE), "--koopman", str(path), "--json",
            str(s.out)], path


def _case_calibrate_walking(s: Setup):
    return ["calibrate-depth", str(s.inputs.base), "--out", str(s.out)], s.inputs.base


CASES = [
    # recording.yaml
    Case("empty_folder", _case_empty_folder, "missing; every recording folder needs a recording.yaml"),
    Case("not_a_folder", _case_not_a_folder, "not a folder"),
    _recording_case("yaml_not_a_mapping", lambda p: p.write_text("- id\n- test\n"), rio.META_FILE,
                    "expected a mapping of keys at the top level"),
    _recording_case("yaml_syntax", lambda p: p.write_text(p.read_text() + "id: [unclosed\n"), rio.META_FILE,
                    "not valid YAML"),
    _recording_case("yaml_unknown_key", lambda p: p.write_text(p.read_text() + "colour_intrinsics: {}\n"),
                    rio.META_FILE, "unknown key colour_intrinsics"),
    _recording_case("yaml_missing_key", lambda p: p.write_text(re.sub(r"^participant:.*\n", "", p.read_text(),
                                                                      flags=re.M)),
                    rio.META_FILE, "missing key participant"),
    _recording_case("yaml_version", _yaml("version: 1", "version: 2"), rio.META_FILE,
                    "version: found 2; this koopgait reads version 1"),
    _recording_case("yaml_wrong_test", _yaml("test: gait4m", "test: marathon"), rio.META_FILE,
                    "test: 'marathon' is not one of"),
    _recording_case("yaml_not_a_rotation", _yaml("- [-1.0, -0.0, 0.0]", "- [-2.0, -0.0, 0.0]"), rio.META_FILE,
                    "not a proper rotation"),
    _recording_case("yaml_huge_int", _yaml("depth_scale_m: 0.001", "depth_scale_m: " + "9" * 400), rio.META_FILE,
                    "depth_scale_m: expected a finite number"),
    _recording_case("yaml_alias_bomb", _alias_bomb, rio.META_FILE, "participant: expected non-empty text"),
    _recording_case("yaml_50_MB", lambda p: p.write_text(p.read_text() + ("# " + "x" * 98 + "\n") * 500_000),
                    rio.META_FILE, "50.5 MB; expected a small YAML file (at most 1 MB)", quick_as="yaml_version"),
    # imu.csv
    Case("imu_nan", _imu_case(lambda p: _set_cell(p, 9, "gyro_y", "nan")), "row 9: NaN in gyro_y"),
    Case("imu_inf", _imu_case(lambda p: _set_cell(p, 12, "acc_z", "-inf")), "row 12: inf in acc_z"),
    Case("imu_time_backwards", _imu_case(_swap_first_times), "t_s not increasing for sensor r_thigh"),
    Case("imu_time_duplicated", _imu_case(lambda p: _duplicate_row(p, 6)), "duplicated t_s"),
    Case("imu_g_units", _imu_case(lambda p: _edit_imu(p, acc=1 / 9.81)), "looks like g units, expected m/s^2"),
    Case("imu_deg_s", _imu_case(lambda p: _edit_imu(p, gyro=180 / np.pi)), "looks like deg/s, expected rad/s"),
    Case("imu_missing_sensor", _imu_case(lambda p: _edit_imu(p, drop="l_shank")),
         "no samples for l_shank, listed in recording.yaml"),
    Case("imu_missing_file", _imu_case(Path.unlink), "imu.csv is missing"),
    Case("imu_wrong_columns", _imu_case(lambda p: _replace(p, "gyro_x", "gx")), "missing columns gyro_x"),
    Case("imu_500k_rows", _imu_case(_huge_imu), "row 3: NaN in gyro_x", quick_as="imu_nan",
         max_rss_mb=250),
    Case("imu_epoch_clock_no_motion", _imu_case(_epoch_clock_without_motion),
         "(1.7e+09 s apart: one clock counts from the Unix epoch), and the motion does not align them"),
    # truth/joints.csv
    _recording_case("truth_partial_nan", lambda p: _set_cell(p, 5, "sternum_x", ""), rio.JOINTS_FILE,
                    "row 5: sternum has some but not all of sternum_x"),
    _recording_case("truth_inf", lambda p: _set_cell(p, 7, "r_knee_z", "inf"), rio.JOINTS_FILE,
                    "row 7: inf in r_knee_z"),
    _recording_case("truth_time_duplicated", lambda p: _duplicate_row(p, 4), rio.JOINTS_FILE,
                    "duplicated t_s"),
    _recording_case("contacts_without_joints", Path.unlink, rio.JOINTS_FILE,
                    "missing, but truth/contacts.csv is present"),
    # depth/frames.csv and the depth PNGs
    _recording_case("frames_nan", lambda p: _set_cell(p, 5, "t_s", "nan"), rio.FRAMES_FILE, "row 5: NaN in t_s"),
    _recording_case("frames_time_duplicated", lambda p: _set_cell(p, 6, "t_s", _lines(p)[4].split(",")[1]),
                    rio.FRAMES_FILE, "row 6: duplicated t_s"),
    _recording_case("frames_index_backwards", lambda p: _set_cell(p, 3, "index", "0"), rio.FRAMES_FILE,
                    "expected increasing frame indices"),
    _recording_case("depth_png_missing", Path.unlink, f"depth/{rio.depth_png_name(7)}", "depth/000007.png is missing",
                    names=rio.FRAMES_FILE),
    _recording_case("depth_png_8_bit", _eight_bit, "depth/000000.png", "8-bit image: wrong units"),
    _recording_case("depth_png_in_metres", _in_metres, "depth", "median valid depth is"),
    _recording_case("depth_png_corrupt", lambda p: p.write_bytes(b"\x89PNG\r\n\x1a\n" + bytes(range(256)) * 4),
                    "depth/000000.png", "unreadable or corrupt image (damaged chunk header at byte 8)"),
    _recording_case("depth_png_truncated_later", _truncate, "depth/000100.png",
                    "unreadable or corrupt image (truncated inside chunk 'IDAT')"),
    _recording_case("depth_png_wrong_size", lambda p: rio.write_depth_png(p, np.full((50, 100), 1000, np.uint16)),
                    f"depth/{rio.depth_png_name(0)}", "image is 100x50 px but recording.yaml depth_intrinsics say "
                                                      "212x120"),
    # keypoints
    _recording_case("keypoints_json_truncated", _truncate, "keypoints/000003_keypoints.json", "not valid JSON"),
    _recording_case("keypoints_json_nan", lambda p: p.write_text(re.sub(r'"pose_keypoints_2d": \[[^,]+,',
                                                                        '"pose_keypoints_2d": [NaN,', p.read_text())),
                    "keypoints/000010_keypoints.json", "holds NaN or inf"),
    _recording_case("keypoints_json_missing", Path.unlink, f"{rio.KEYPOINTS_DIR}/{rio.keypoints_json_name(4)}",
                    "keypoints/000004_keypoints.json is missing", names=rio.KEYPOINTS_DIR),
    _recording_case("keypoints_absent", shutil.rmtree, rio.KEYPOINTS_DIR, "no keypoints", names="."),
    # camera files
    Case("camera_db3_truncated", _case_db3, "truncated"),
    Case("camera_bag_truncated", _case_bag, "truncated or damaged bag"),
    # configs
    Case("config_unknown_key", _case_config_unknown_key, "unknown key fusion.methd"),
    Case("config_set_unknown_key", _options_case("--set", "perception.depth.nosie_model=x.yaml"),
         "--set: unknown key perception.depth.nosie_model"),
    # options that become config overrides: their errors name the option, not --set
    Case("cli_imus_unknown", _options_case("--imus", "r_shank,r_foot"),
         "--imus: unknown IMU 'r_foot'; valid: r_thigh, r_shank, l_thigh, l_shank, or 'none'"),
    Case("cli_imus_not_yaml", _options_case("--imus", "r_shank]"), "--imus: unknown IMU 'r_shank]'"),
    Case("cli_imus_empty_name", _options_case("--imus", "r_shank,,l_shank"), "--imus: 'r_shank,,l_shank' has an "
                                                                               "empty name"),
    Case("cli_imus_repeated", _options_case("--imus", "r_shank,r_shank"), "--imus: repeated IMU 'r_shank'"),
    Case("cli_workers_zero", _options_case("--workers", "0"), "--workers: must be at least 1, found 0"),
    Case("config_not_utf8", _case_config_not_utf8, "not UTF-8 text (byte 0xff at offset 18)"),
    Case("config_huge_int", _case_config_huge_int, "voxel_size_m: expected a finite number"),
    Case("noise_model_missing", _case_noise_model_missing, "depth noise model not found"),
    # models
    Case("model_wrong_kind", _models_case(None, contact=True), "holds a 'contact' model; expected a 'koopman' model"),
    Case("model_wrong_version", _models_case(lambda h: h.update(version=99)), "koopman model format version 99"),
    Case("model_wrong_skeleton", _models_case(lambda h: h.update(skeleton_hash="0123abcd")),
         "koopman model trained for skeleton '0123abcd'"),
    Case("model_truncated", _models_case(None), "not a koopgait model file"),
    Case("motion_csv_inf", _case_motion_inf, "row 5: inf in r_knee_z"),
    # stage artifacts
    Case("stage_from_other_recording", _stage_case("other_recording"), "comes from recording 'gait4m-P003-s0', "
                                                                        "not 'gait4m-P004-s0'"),
    Case("stage_truncated", _stage_case("truncated"), "not a readable stage artifact"),
    Case("stage_missing", _case_stage_missing, "no perception artifact here"),
    Case("stage_wrong_kind_for_evaluate", _case_evaluate_other_truth, "holds stage 'perception', expected 'graph'"),
    Case("evaluate_other_recording", _case_evaluate_other_recording,
         "was made from recording 'gait4m-P003-s0', not 'gait4m-P004-s0'"),
    Case("run_into_existing_output", _case_run_into_existing_output, "row 9: NaN in gyro_y"),
    # simulate and calibrate-depth
    Case("simulate_motion_time_backwards", _case_simulate_bad_motion, "t_s not increasing"),
    Case("simulate_rig_not_utf8", _case_simulate_rig_not_utf8, "not UTF-8 text (byte 0xb0 at offset 41)"),
    Case("simulate_into_existing_folder", _case_simulate_into_existing, "exists and is not empty"),
    Case("calibrate_empty_folder", _case_calibrate_empty, "missing; every recording folder needs a recording.yaml"),
    Case("calibrate_walking_recording", _case_calibrate_walking, "frames 0-4 hold no flat surface facing the camera "
                                                                 "that covers 50% of their valid depth", limit_s=15),
    # FIFOs and devices: refused from os.stat, before any open (a FIFO with no writer blocks open forever)
    _recording_case("yaml_fifo", _fifo, rio.META_FILE, "is a FIFO, not a regular file", limit_s=10),
    _recording_case("yaml_dev_zero", _dev_zero, rio.META_FILE, "is a device, not a regular file", limit_s=10),
    _recording_case("imu_fifo", _fifo, rio.IMU_FILE, "is a FIFO, not a regular file", limit_s=10),
    _recording_case("imu_dev_zero", _dev_zero, rio.IMU_FILE, "is a device, not a regular file", limit_s=10),
    _recording_case("depth_png_fifo", _fifo, f"depth/{rio.depth_png_name(0)}", "is a FIFO, not a regular file",
                    limit_s=10),
    _recording_case("depth_png_dev_zero", _dev_zero, f"depth/{rio.depth_png_name(0)}",
                    "is a device, not a regular file", limit_s=10),
    _recording_case("frames_csv_fifo", _fifo, rio.FRAMES_FILE, "is a FIFO, not a regular file", limit_s=10),
    _recording_case("keypoints_json_fifo", _fifo, f"{rio.KEYPOINTS_DIR}/{rio.keypoints_json_name(2)}",
                    "is a FIFO, not a regular file", limit_s=10),
    Case("config_fifo", _case_config_fifo, "is a FIFO, not a regular file", limit_s=10),
    # config ranges
    Case("config_set_rate_zero", _options_case("--set", "perception.imu.rate_hz=0"),
         "--set: perception.imu.rate_hz = 0: must be > 0"),
    Case("config_set_sor_negative", _options_case("--set", "perception.depth.sor_neighbors=-5"),
         "--set: perception.depth.sor_neighbors = -5: must be an integer >= 1"),
    Case("config_set_max_points_negative", _options_case("--set", "perception.depth.max_points=-1"),
         "perception.depth.max_points = -1: must be an integer >= 0"),
    Case("config_set_probability", _options_case("--set", "fusion.graph.contact_min_probability=1.5"),
         "fusion.graph.contact_min_probability = 1.5: must be in [0, 1]"),
    Case("config_file_out_of_range", _case_config_out_of_range,
         "perception.depth.sor_neighbors = -5: must be an integer >= 1"),
    Case("model_nan", _case_model_nan, "holds NaN or Inf"),
    # inspect checks every depth frame run would read (the first is checked by every command)
    Case("inspect_depth_png_text", _inspect_case("depth/000100.png", lambda p: p.write_text("not a png\n")),
         "unreadable or corrupt image (no PNG signature)", limit_s=15),
    Case("inspect_depth_png_dev_zero", _inspect_case("depth/000100.png", _dev_zero), "is a device, not a regular file",
         limit_s=15),
    Case("inspect_depth_png_fifo", _inspect_case("depth/000100.png", _fifo), "is a FIFO, not a regular file",
         limit_s=15),
    Case("inspect_depth_png_truncated", _inspect_case("depth/000100.png", _truncate),
         "truncated: it does not end in an IEND chunk", limit_s=15),
    Case("inspect_depth_png_8_bit", _inspect_case("depth/000100.png", _eight_bit), "8-bit image: wrong units",
         limit_s=15),
    Case("inspect_depth_png_wrong_size", _inspect_case("depth/000100.png", lambda p: rio.write_depth_png(
        p, np.full((50, 100), 1000, np.uint16))), "image is 100x50 px but recording.yaml depth_intrinsics say 212x120",
         limit_s=15),
    Case("inspect_deep_depth_png_damaged", _inspect_case("depth/000100.png", _flip_middle_byte, "--deep"),
         "CRC error in chunk 'IDAT'", limit_s=15),
    Case("inspect_keypoints_json_truncated", _inspect_case("keypoints/000120_keypoints.json", _truncate),
         "not valid JSON", limit_s=15),
]


# --------------------------------------------------------------------------------------------------
# running a case


@dataclass(frozen=True)
class Outcome:
    returncode: int
    stdout: str
    stderr: str
    seconds: float
    max_rss_mb: float
    killed: bool
    message_path: Path
    before: dict[str, str] | None
    """Digest of every file under the output path before the run (None: it did not exist)."""
    after: dict[str, str] | None
    leftovers: list[str]
    """Entries beside the output path that were not there before."""
    log_before: str | None = None
    log_after: str | None = None
    """The last line of OUT/run.log before and after the run."""


FAILURE_RECORD = ("run.log", "koopgait.json", ".koopgait.lock")
"""What a failed command may write into its output folder: its log, ending with the error, the folder's
manifest and its lock (pipeline.core.outdir). A folder holding nothing else counts as absent."""


def _digest(path: Path) -> dict[str, str] | None:
    """Every file under the output path with its hash, the failure record left out (None: nothing there)."""
    if not path.exists():
        return None
    if path.is_file():
        return {".": hashlib.sha256(path.read_bytes()).hexdigest()}
    files = {p.relative_to(path).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest() if p.is_file() else "dir"
             for p in sorted(path.rglob("*")) if p.relative_to(path).as_posix() not in FAILURE_RECORD}
    return files or None


def _log_tail(path: Path) -> str | None:
    log = path / "run.log"
    return log.read_text().strip().splitlines()[-1] if log.is_file() and log.read_text().strip() else None


def _peak_rss_mb(pid: int) -> float | None:
    """VmHWM of a running process (its own peak since exec; ru_maxrss would include the forked parent)."""
    try:
        status = Path(f"/proc/{pid}/status").read_text()
    except OSError:
        return None
    match = re.search(r"^VmHWM:\s+(\d+) kB", status, flags=re.M)
    return None if match is None else int(match.group(1)) / 1024


def run_cli(argv: list[str], kill_after_s: float) -> tuple[int, str, str, float, float, bool]:
    """`python -m pipeline.cli ARGV` in a child: exit code, stdout, stderr, seconds, peak RSS (MB), killed."""
    with tempfile.TemporaryFile() as out, tempfile.TemporaryFile() as err:
        start = time.monotonic()
        proc = subprocess.Popen([sys.executable, "-m", "pipeline.cli", *argv], cwd=ROOT, stdout=out, stderr=err)
        peak, killed = [0.0], [False]
        done = threading.Event()

        def watch() -> None:  # sample the child's memory high-water mark; kill it when it runs too long
            while not done.wait(0.02):
                rss = _peak_rss_mb(proc.pid)
                if rss is not None:
                    peak[0] = max(peak[0], rss)
                if time.monotonic() - start > kill_after_s and not killed[0]:
                    killed[0] = True
                    proc.kill()

        watcher = threading.Thread(target=watch, daemon=True)
        watcher.start()
        try:
            proc.wait()
        finally:
            done.set()
            watcher.join()
        seconds = time.monotonic() - start
        out.seek(0)
        err.seek(0)
        return (proc.returncode, out.read().decode(errors="replace"), err.read().decode(errors="replace"),
                seconds, peak[0], killed[0])


def _run_case(case: Case, inputs, tmp_path_factory) -> Outcome:
    """The case's command on a fresh copy of its inputs."""
    setup = Setup(inputs, tmp_path_factory.mktemp(case.name))
    argv, message_path = case.build(setup)
    out = Path(argv[argv.index("--out") + 1]) if "--out" in argv else setup.out
    if "--json" in argv:
        out = Path(argv[argv.index("--json") + 1])
    out.parent.mkdir(parents=True, exist_ok=True)
    siblings = set(os.listdir(out.parent))
    before, log_before = _digest(out), _log_tail(out)
    rc, stdout, stderr, seconds, rss, killed = run_cli(argv, case.limit_s + 3.0)
    leftovers = sorted(set(os.listdir(out.parent)) - siblings - {out.name})
    return Outcome(rc, stdout, stderr, seconds, rss, killed, message_path, before, _digest(out), leftovers,
                   log_before, _log_tail(out))


@pytest.fixture(scope="module")
def outcomes(inputs, tmp_path_factory):
    """case name -> Outcome, each case run once, on first use."""
    cache: dict[str, Outcome] = {}

    def get(case: Case) -> Outcome:
        if case.name not in cache:
            cache[case.name] = _run_case(case, inputs, tmp_path_factory)
        return cache[case.name]
    return get


@pytest.fixture(scope="module")
def seconds_again(inputs, tmp_path_factory):
    """case -> the seconds of one more run of it (a timing that a busy machine stalled, measured again)."""
    return lambda case: _run_case(case, inputs, tmp_path_factory).seconds


def _params(bug_field: str):
    return [pytest.param(c, id=c.name, marks=[pytest.mark.xfail(strict=True, reason=getattr(c, bug_field))]
                         if getattr(c, bug_field) else []) for c in CASES]


def test_there_are_enough_cases():
    assert len(CASES) >= 30 and len({c.name for c in CASES}) == len(CASES)


@pytest.mark.parametrize("case", _params("line_bug"))
def test_one_clear_line(case, outcomes, seconds_again):
    o = outcomes(case)
    assert not o.killed, f"still running after {o.seconds:.1f} s: {o.stderr[-500:]}"
    assert "Traceback" not in o.stderr, o.stderr[-3000:]
    lines = [line for line in o.stderr.splitlines() if line.strip()]
    errors = [line for line in lines if line.startswith("koopgait: error: ")]
    assert len(errors) == 1 and lines[-1] == errors[0], o.stderr[-3000:]
    assert all(LOG_RECORD.match(line) for line in lines[:-1]), o.stderr[-3000:]
    line = errors[0]
    assert len(line) <= MAX_LINE, f"{len(line)} characters: {line[:300]}..."
    assert str(o.message_path) in line, line
    assert case.problem in line, line
    assert o.returncode == 2, (o.returncode, line)
    assert o.seconds <= case.limit_s, f"{o.seconds:.1f} s for: {line}"
    if case.quick_as is not None:
        quick = next(c for c in CASES if c.name == case.quick_as)
        big, small = o.seconds, outcomes(quick).seconds
        if big > 1.4 * small + 0.3:  # one stalled run on a shared machine: the faster of two runs of each
            big, small = min(big, seconds_again(case)), min(small, seconds_again(quick))
        assert big <= 1.4 * small + 0.3, f"{big:.2f} s against {small:.2f} s for: {line}"
    assert o.max_rss_mb <= case.max_rss_mb, f"{o.max_rss_mb:.0f} MB for: {line}"


@pytest.mark.parametrize("case", _params("write_bug"))
def test_nothing_half_written(case, outcomes):
    o = outcomes(case)
    assert o.returncode != 0
    assert o.after == o.before, (f"output changed: before {o.before and sorted(o.before)}, "
                                 f"after {o.after and sorted(o.after)}")
    assert not o.leftovers, o.leftovers
    if o.log_after != o.log_before:  # a run that got as far as its output folder: its log ends with the error
        assert "ERROR" in o.log_after and "failed" in o.log_after, o.log_after


def test_a_bad_method_names_the_option(inputs, tmp_path):
    """--method is checked by the parser against the methods (its usage error, exit 2), never as --set."""
    rc, _, stderr, _, _, _ = run_cli(Setup(inputs, tmp_path).run(inputs.base, "--method", "kooopman"), 30.0)
    assert rc == 2 and not (tmp_path / "outputs").exists()
    assert stderr.strip().splitlines()[-1] == ("koopgait run: error: argument --method: invalid choice: 'kooopman' "
                                               "(choose from 'vision', 'ekf', 'baseline', 'cv', 'koopman')")


@pytest.mark.parametrize("imus, expected", [("none", ()), (" r_shank , l_shank", ("r_shank", "l_shank")),
                                            ("r_thigh,r_shank,l_thigh,l_shank", IMU_SENSORS)])
def test_good_imus_and_method_override_set(imus, expected):
    import argparse

    from pipeline.cli import _fusion_overrides

    args = argparse.Namespace(set=["fusion.imus=[r_thigh]", "fusion.method=vision"], method="ekf", imus=imus)
    fusion = load_config(None, _fusion_overrides(args)).fusion
    assert (fusion.imus, fusion.method) == (expected, "ekf")


# --------------------------------------------------------------------------------------------------
# faulty but valid recordings (pipeline.faults): each fault does what it says, and the pipeline copes


@pytest.fixture(scope="module")
def faulty(inputs, tmp_path_factory):
    """fault name -> (its copy of the shared recording, truth/fault.yaml as read back)."""
    import yaml

    from pipeline.faults import FAULT_FILE, FAULTS, inject_fault

    root = tmp_path_factory.mktemp("faulty")
    copies = {}
    for fault in FAULTS:
        path = inject_fault(inputs.base, root / fault, fault, seed=1)
        copies[fault] = (path, yaml.safe_load((path / FAULT_FILE).read_text()))
    return copies


def _legs_swapped(clean, faulty_keypoints, k: int) -> bool:
    from pipeline.core.skeleton import MIRROR

    a, b = clean.keypoints, faulty_keypoints
    return (np.array_equal(a.confidence[k, list(MIRROR)], b.confidence[k])
            and np.allclose(a.uv_px[k, list(MIRROR)], b.uv_px[k], equal_nan=True))


def test_each_fault_does_what_it_says(inputs, faulty):
    from scipy.spatial.transform import Rotation

    from pipeline.faults import person_pixels

    clean = rio.load_recording(inputs.base)
    loaded = {fault: rio.load_recording(path) for fault, (path, _) in faulty.items()}
    for fault, rec in loaded.items():
        assert rec.meta.id == f"{clean.meta.id}+{fault}-s1" and faulty[fault][1]["fault"] == fault

    rec, info = loaded["dropped_frames"], faulty["dropped_frames"][1]
    dropped = np.asarray(info["dropped_frames"])
    assert len(dropped) == round(0.2 * BASE_FRAMES) and rec.n_frames == BASE_FRAMES - len(dropped)
    assert not np.isin(dropped, [int(p.stem) for p in rec.depth_files]).any()
    assert not any((faulty["dropped_frames"][0] / rio.KEYPOINTS_DIR / rio.keypoints_json_name(int(i))).exists()
                   for i in dropped)

    rec, info = loaded["imu_dropout"], faulty["imu_dropout"][1]
    start, end = info["imu_t_s"]
    assert end - start == pytest.approx(1.0)
    for before, after in zip(clean.imu, rec.imu):
        gone = (before.t_s >= start) & (before.t_s < end)
        assert 110 <= gone.sum() <= 130 and not np.any((after.t_s >= start) & (after.t_s < end))
        np.testing.assert_array_equal(after.t_s, before.t_s[~gone])

    rec, info = loaded["occlusion"], faulty["occlusion"][1]
    hidden = np.isin(np.arange(BASE_FRAMES), info["frames"])
    assert 29 <= hidden.sum() <= 31
    assert np.all(rec.keypoints.confidence[hidden] == 0) and np.any(rec.keypoints.confidence[~hidden] > 0)
    assert all(not rec.depth_m(k).any() for k in np.flatnonzero(hidden))
    np.testing.assert_array_equal(rec.depth_m(0), clean.depth_m(0))

    rec, info = loaded["keypoint_swaps"], faulty["keypoint_swaps"][1]
    swapped = set(info["frames"])
    assert len(swapped) == round(0.05 * BASE_FRAMES)
    assert all(_legs_swapped(clean, rec.keypoints, k) for k in swapped)
    same = [k for k in range(BASE_FRAMES) if k not in swapped]
    np.testing.assert_array_equal(rec.keypoints.confidence[same], clean.keypoints.confidence[same])

    rec = loaded["flying_pixels"]
    changed = person = 0
    for k in range(0, BASE_FRAMES, 10):
        before, after = clean.depth_m(k), rec.depth_m(k)
        mask = person_pixels(before, clean.keypoints.uv_px[k], clean.keypoints.confidence[k])
        assert np.array_equal(before[~mask], after[~mask])  # only the person's pixels change
        changed += np.count_nonzero(before[mask] != after[mask])
        person += mask.sum()
    assert person > 1000 and 0.08 < changed / person < 0.12

    rec = loaded["clock_offset"]
    for before, after in zip(clean.imu, rec.imu):
        np.testing.assert_allclose(after.t_s - before.t_s, 0.05, atol=2e-6)
        np.testing.assert_array_equal(after.gyro_rad_s, before.gyro_rad_s)

    rec, info = loaded["imu_misaligned"], faulty["imu_misaligned"][1]
    for before, after in zip(clean.imu, rec.imu):
        if before.sensor != info["sensor"]:
            np.testing.assert_array_equal(after.acc_m_s2, before.acc_m_s2)
            continue
        R = np.asarray(info["R_old_new"])
        np.testing.assert_allclose(after.gyro_rad_s, before.gyro_rad_s @ R, atol=1e-6)
        np.testing.assert_allclose(after.acc_m_s2, before.acc_m_s2 @ R, atol=1e-5)
        assert np.rad2deg(Rotation.from_matrix(R).magnitude()) == pytest.approx(20.0)


def test_fault_refusals_leave_nothing(inputs, tmp_path):
    from pipeline.core.errors import InputError
    from pipeline.faults import inject_fault

    with pytest.raises(InputError, match="unknown fault 'rain'; faults: dropped_frames"):
        inject_fault(inputs.base, tmp_path / "x", "rain", 0)
    with pytest.raises(InputError, match="leaves none"):
        inject_fault(inputs.base, tmp_path / "x", "dropped_frames", 0, amount=1.0)
    (tmp_path / "kept").mkdir()
    (tmp_path / "kept" / "notes.txt").write_text("mine\n")
    with pytest.raises(InputError, match="exists and is not empty"):
        inject_fault(inputs.base, tmp_path / "kept", "occlusion", 0)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["kept"]
    assert [p.name for p in (tmp_path / "kept").iterdir()] == ["notes.txt"]


@pytest.mark.parametrize("fault", ["dropped_frames", "occlusion", "imu_dropout"])
def test_pipeline_completes_on_a_faulty_recording(inputs, faulty, tmp_path, fault):
    """The graph runs to the end on the faulty copy (the others, and the scores: benchmarks/bench_faults.py)."""
    from pipeline.run import process_recording
    from pipeline.core.stages import load_stage

    config = load_config(None, [f"perception.depth.noise_model={inputs.noise}"])
    process_recording(faulty[fault][0], tmp_path, config, to_stage="graph")
    graph = load_stage(tmp_path, "graph")
    assert np.isfinite(graph.arrays["joints_m"]).all()
