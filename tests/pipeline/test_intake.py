"""koopgait import (and run with --imu): a RealSense .db3 written by librealsense and IMU export files written
from the vendors' documented layouts become a recording folder that loads; every bad input is one line naming
the file, a non-zero exit, and no recording folder left behind."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "perception"))

from test_imu_formats import dot_csv, motion, shimmer_csv  # noqa: E402
from test_readers import (COLOR_LENS, COLOR_TO_DEPTH_T_M, FRAME_T_MS, INTRINSICS, N_FRAMES, color_images,  # noqa: E402
                          depth_counts, people, write_db3)

from pipeline.cli import main  # noqa: E402
from pipeline.core import recording as rio  # noqa: E402
from pipeline.sources import open_recording  # noqa: E402

OFFSET_S = 5.0 - 4294.0
"""The DOT files' SampleTimeFine starts at 4294 s; the camera's frames at 5 s."""


@pytest.fixture(scope="module")
def inputs(tmp_path_factory):
    root = tmp_path_factory.mktemp("intake")
    db3 = write_db3(root / "walk.db3", depth_counts())
    g1, a1 = motion(10)
    g2, a2 = motion(11)
    dots = [dot_csv(root / "D4-22-CD-00-12-34.csv", g1, a1, mac="D4:22:CD:00:12:34"),
            dot_csv(root / "second.csv", g2, a2, mac="D4:22:CD:00:56:78")]
    imu_map = root / "map.yaml"
    imu_map.write_text("sensors:\n  D4:22:CD:00:12:34: r_shank\n  D4:22:CD:00:56:78: l_shank\n")
    keypoints = root / "kp"
    keypoints.mkdir()
    for i in range(N_FRAMES):
        rio.write_openpose_json(keypoints / rio.keypoints_json_name(i), people(i))
    return {"root": root, "db3": db3, "dots": dots, "map": imu_map,
            "keypoints": keypoints, "motion": ((g1, a1), (g2, a2))}


def run_cli(args: list[str], capsys) -> tuple[int, str, str]:
    code = main([str(a) for a in args])
    out, err = capsys.readouterr()
    return code, out, err


def test_import_writes_a_recording_that_loads(tmp_path, inputs, capsys):
    out = tmp_path / "rec-0001"
    before = {p: p.read_bytes() for p in [inputs["db3"], *inputs["dots"], inputs["map"]]}
    code, printed, err = run_cli(["import", inputs["db3"], "--imu", *inputs["dots"], "--imu-map", inputs["map"],
                                  "--test", "10mwt", "--participant", "P07", "--keypoints", inputs["keypoints"],
                                  "--imu-clock-offset", OFFSET_S, "--out", out], capsys)
    assert code == 0, err
    assert "IMUs r_shank, l_shank, camera linked, keypoints supplied" in printed
    assert (out / "camera.db3").stat().st_ino == inputs["db3"].stat().st_ino  # a hard link, not a copy
    assert {p: p.read_bytes() for p in before} == before  # the inputs are untouched
    meta = yaml.safe_load((out / "recording.yaml").read_text())
    assert meta["id"] == "rec-0001" and meta["participant"] == "P07" and meta["test"] == "10mwt"
    assert meta["depth_intrinsics"]["fx_px"] == pytest.approx(INTRINSICS.fx_px)
    assert meta["imu_clock_offset_s"] == pytest.approx(OFFSET_S)
    text = (out / "recording.yaml").read_text() + (out / "imu.csv").read_text()
    assert "D4:22" not in text and "DOT 3" not in text  # nothing of the vendor files' metadata
    recording = open_recording(out)
    assert recording.n_frames == N_FRAMES
    np.testing.assert_allclose(recording.depth_t_s, FRAME_T_MS / 1000, atol=1e-6)
    assert [s.sensor for s in recording.imu] == ["r_shank", "l_shank"]
    (g1, a1), (g2, a2) = inputs["motion"]
    np.testing.assert_allclose(recording.imu[0].gyro_rad_s, g1, atol=1e-6)
    np.testing.assert_allclose(recording.imu[1].acc_m_s2, a2, atol=1e-6)
    recording.camera.close()


def bad(tmp_path, inputs, capsys, **changes) -> tuple[int, str, Path]:
    out = tmp_path / "rec"
    args = {"camera": inputs["db3"], "--imu": inputs["dots"], "--imu-map": inputs["map"], "--test": "tug",
            "--participant": "P01", "--keypoints": inputs["keypoints"], "--out": out}
    args.update(changes)
    argv = ["import", "-q", args.pop("camera")]
    for key, value in args.items():
        if value is not None:
            argv += [key, *(value if isinstance(value, list) else [value])]
    code, _, err = run_cli(argv, capsys)
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert not out.exists()
    return code, lines[0], out


def test_import_takes_keypoints_in_colour_pixels(tmp_path, inputs, capsys):
    """--keypoints-in color: recording.yaml says so, with the camera file's colour lens and extrinsics that
    register them in the run; refused for a file without a colour stream, and without --keypoints."""
    db3 = write_db3(tmp_path / "colour.db3", depth_counts(), color=color_images(), color_lens=COLOR_LENS,
                    color_to_depth=True)
    out = tmp_path / "rec-0002"
    code, _, err = run_cli(["import", db3, "--imu", *inputs["dots"], "--imu-map", inputs["map"], "--test", "10mwt",
                            "--participant", "P07", "--keypoints", inputs["keypoints"], "--keypoints-in", "color",
                            "--imu-clock-offset", OFFSET_S, "--out", out], capsys)
    assert code == 0, err
    recording = open_recording(out)
    assert recording.meta.keypoints_in == "color"
    assert recording.meta.color_intrinsics.distortion == COLOR_LENS[0]
    np.testing.assert_allclose(recording.meta.color_to_depth.t_m, COLOR_TO_DEPTH_T_M, atol=1e-6)
    recording.camera.close()
    code, line, _ = bad(tmp_path, inputs, capsys, **{"--keypoints-in": "color"})
    assert code == 2 and "walk.db3: holds no colour stream to take the lens model of keypoints in colour" in line
    code, line, _ = bad(tmp_path, inputs, capsys, camera=db3, **{"--keypoints": None, "--keypoints-in": "color"})
    assert code == 2 and "--keypoints-in: color applies to keypoints given with --keypoints" in line


def test_import_bad_inputs(tmp_path, inputs, capsys):
    root = inputs["root"]
    odd = root / "odd.csv"
    odd.write_text("stamp,wx,wy,wz\n0,1,2,3\n")
    code, line, _ = bad(tmp_path, inputs, capsys, **{"--imu": [odd]})
    assert code == 2 and f"{odd}: not an IMU export" in line and "first line: 'stamp, wx, wy, wz'" in line
    g, a = motion(12)
    units = shimmer_csv(root / "units.csv", {"Shimmer_9": (g, a)}, gyro_unit="rpm")
    code, line, _ = bad(tmp_path, inputs, capsys, **{"--imu": [units]})
    assert code == 2 and "units.csv: Shimmer_9_Gyro_X_CAL: units 'rpm'; expected deg/s" in line
    stray = dot_csv(root / "stray.csv", g, a, mac="D4:22:CD:00:AB:CD")
    code, line, _ = bad(tmp_path, inputs, capsys, **{"--imu": [*inputs["dots"], stray]})
    assert code == 2 and "stray.csv: device 'D4:22:CD:00:AB:CD'" in line and "mapped to no segment" in line
    shimmer = shimmer_csv(root / "unix.csv", {"Shimmer_9": (g, a)})
    two_clocks = root / "two.yaml"
    two_clocks.write_text("sensors: {D4:22:CD:00:12:34: r_shank, '9': l_shank}\n")
    code, line, _ = bad(tmp_path, inputs, capsys, **{"--imu": [inputs["dots"][0], shimmer], "--imu-map": two_clocks})
    assert code == 2 and "the IMU clocks cannot be aligned: the sensors' sample times do not overlap" in line
    code, line, _ = bad(tmp_path, inputs, capsys, **{"--imu-clock-offset": "100"})
    assert code == 2 and "walk.db3: the IMU clocks cannot be aligned to the camera with the given offset 100 s" in line
    code, line, _ = bad(tmp_path, inputs, capsys, **{"--keypoints": None})
    assert code == 2 and ("walk.db3: has neither a colour nor a left infrared stream, and no keypoints were "
                          "supplied: record colour or infrared, or supply keypoints with --keypoints") in line
    code, line, _ = bad(tmp_path, inputs, capsys, **{"--participant": "Alice"})
    assert code == 2 and "--participant: 'Alice' could be a name" in line
    code, line, _ = bad(tmp_path, inputs, capsys, camera=inputs["map"])
    assert code == 2 and "map.yaml: expected a RealSense recording (.bag or .db3)" in line


def test_import_detects_on_colour_and_refuses_an_empty_scene(tmp_path, inputs, capsys):
    db3 = write_db3(tmp_path / "colour.db3", depth_counts(), color=color_images())
    code, line, _ = bad(tmp_path, inputs, capsys, camera=db3, **{"--keypoints": None})
    assert code == 2 and f"{db3}: no person found in any of its {N_FRAMES} frames" in line


def test_run_with_imu_imports_first(tmp_path, inputs, capsys):
    out = tmp_path / "out"
    args = ["run", inputs["db3"], "--imu", *inputs["dots"], "--imu-map", inputs["map"], "--test", "10mwt",
            "--participant", "P07", "--keypoints", inputs["keypoints"], "--imu-clock-offset", OFFSET_S,
            "--to", "perception"]
    # the synthetic depth holds no floor to measure the camera's pose from: refused, naming the cure
    code, _, err = run_cli(args + ["--out", tmp_path / "no-pose"], capsys)
    assert code == 2 and "has no camera_to_world, and no floor plane was found" in err
    rig = tmp_path / "rig.yaml"
    rig.write_text("camera:\n  position_m: [0.0, 0.0, 1.0]\n  yaw_deg: 0.0\n  pitch_deg: 0.0\n")
    code, printed, err = run_cli(args + ["--rig", rig, "--out", out], capsys)
    assert f"imported {out / 'recording'}: {N_FRAMES} frames, IMUs r_shank, l_shank" in printed
    assert (out / "recording" / "imu.csv").exists()
    assert code == 0, err
    assert f"output: {out / 'run'}" in printed  # the run reads the imported folder, writes beside it
    assert (out / "run" / "stages").is_dir()
    code, _, err = run_cli(["run", inputs["db3"], "--imu", *inputs["dots"], "--out", tmp_path / "o2"], capsys)
    assert code == 2 and "--imu: a camera file with --imu needs --test and --participant too" in err
