"""The depth noise model (strict YAML, round trip) and its calibration from flat-wall frames, with the CLI."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import yaml

from pipeline.cli import main
from pipeline.core.config import DepthCameraConfig, load_config
from pipeline.core.errors import ConfigError, InputError
from pipeline.core.records import CameraIntrinsics, RecordingMeta
from pipeline.core.recording import RecordingWriter, load_recording
from pipeline.simulator.body import look_at_pose
from pipeline.simulator.depth_camera import noise_sigma_m
from pipeline.simulator.recorder import simulate_wall
from perception.calibrate import calibrate_depth_noise, plot_calibration
from perception.noise import DEFAULT_NOISE_MODEL, DepthNoiseModel, load_noise_model, save_noise_model

DEPTH = load_config(None).perception.depth
SMALL_CAMERA = ["simulator.camera.width_px=212", "simulator.camera.height_px=120",
                "simulator.camera.fx_px=106", "simulator.camera.fy_px=106"]
SYNTHETIC_K = CameraIntrinsics(160, 120, 100.0, 100.0, 80.0, 60.0)
CAMERA_HEIGHT_M = 1.0


# --- the model -------------------------------------------------------------------------------------------


def test_sigma_is_the_quadratic_and_nan_for_non_positive_depth():
    model = DepthNoiseModel(0.001, 0.002, 0.003)
    z = np.array([1.0, 2.0, 0.0, -1.0, np.nan])
    np.testing.assert_allclose(model.sigma_m(z), [0.006, 0.001 + 0.004 + 0.012, np.nan, np.nan, np.nan])
    assert model.sigma_m(10.0) == pytest.approx(0.001 + 0.02 + 0.3)
    assert isinstance(model.sigma_m(3.0), float)


@pytest.mark.parametrize("coefficients", [(-0.001, 0.0, 0.003), (0.0, 0.0, 0.0), (0.0, np.inf, 0.003)])
def test_a_model_that_is_no_noise_model_is_refused(coefficients):
    with pytest.raises(ValueError):
        DepthNoiseModel(*coefficients)


def test_round_trip(tmp_path):
    model = DepthNoiseModel(1.5e-4, 2.5e-4, 0.0041, range_m=(0.5, 9.75), source="D435 #123, 848x480")
    save_noise_model(model, tmp_path / "noise.yaml")
    assert load_noise_model(tmp_path / "noise.yaml") == model
    bare = DepthNoiseModel(0.0, 0.0, 0.0038)
    save_noise_model(bare, tmp_path / "bare.yaml")
    assert load_noise_model(tmp_path / "bare.yaml") == bare
    assert not list(tmp_path.glob(".*"))  # no temporary files left


def test_the_default_model_matches_the_simulated_d435():
    model = load_noise_model()
    assert load_noise_model(DEFAULT_NOISE_MODEL) == model
    z = np.linspace(1.0, 10.0, 19)
    np.testing.assert_allclose(model.sigma_m(z), noise_sigma_m(DepthCameraConfig(), z), rtol=0.03)


@pytest.mark.parametrize("text, problem", [
    ("a_m: 0.0\nb: 0.0\nc_per_m: 0.0038\nd: 1.0\n", "unknown key 'd'"),
    ("a_m: 0.0\nc_per_m: 0.0038\n", "missing key 'b'"),
    ("a_m: 0.0\nb: 0.0\nc_per_m: fast\n", "c_per_m must be a finite number"),
    ("a_m: 0.0\nb: -0.01\nc_per_m: 0.0038\n", "b must be >= 0"),
    ("a_m: 0.0\nb: true\nc_per_m: 0.0038\n", "b must be a finite number"),
    ("a_m: 0.0\nb: 0.0\nc_per_m: 0.0038\nrange_m: [5, 1]\n", "range_m must be two increasing"),
    ("a_m: 0.0\nb: 0.0\nc_per_m: 0.0038\nsource: 5\n", "source must be text"),
    ("- 0.0038\n", "expected a mapping"),
    ("a_m: [0.0\n", "not valid YAML"),
])
def test_strict_yaml_errors_name_the_file_and_the_problem(tmp_path, text, problem):
    path = tmp_path / "noise.yaml"
    path.write_text(text)
    with pytest.raises(ConfigError) as info:
        load_noise_model(path)
    assert problem in str(info.value) and str(path) in str(info.value)
    assert "\n" not in str(info.value)


def test_a_missing_model_file_is_one_clear_error(tmp_path):
    with pytest.raises(ConfigError, match="depth noise model not found"):
        load_noise_model(tmp_path / "absent.yaml")


def test_a_config_noise_model_path_is_read(tmp_path):
    save_noise_model(DepthNoiseModel(0.0, 0.0, 0.005), tmp_path / "mine.yaml")
    config = load_config(None, [f"perception.depth.noise_model={tmp_path / 'mine.yaml'}"]).perception.depth
    assert load_noise_model(config.noise_model).c_per_m == 0.005


# --- calibration ----------------------------------------------------------------------------------------------


def write_synthetic_walls(out, distances_m, sigma_m, seed: int = 0, frames_per_distance: int = 2) -> None:
    """Frames of a wall perpendicular to the optical axis at each distance, with the floor 1 m below a
    level camera, and independent Gaussian depth noise sigma_m(z) per pixel (uint16 mm)."""
    K = SYNTHETIC_K
    rng = np.random.default_rng(seed)
    v = (np.arange(K.height_px) - K.cy_px) / K.fy_px
    with np.errstate(divide="ignore"):
        floor_z = np.where(v > 0, CAMERA_HEIGHT_M / v, np.inf)[:, None] * np.ones((1, K.width_px))
    meta = RecordingMeta(id="walls", test="free", participant="none", depth_intrinsics=K,
                         camera_pose=look_at_pose(np.array([0.0, 0.0, CAMERA_HEIGHT_M]), 0.0, 0.0), imus=())
    with RecordingWriter(out) as writer:
        writer.write_meta(meta)
        frame = 0
        for distance in distances_m:
            ideal = np.minimum(floor_z, distance)
            for _ in range(frames_per_distance):
                z = ideal + sigma_m(ideal) * rng.standard_normal(ideal.shape)
                writer.add_frame(frame, frame / 30.0, np.clip(np.rint(z * 1000), 0, 65535).astype(np.uint16))
                frame += 1


def test_calibration_recovers_a_known_quadratic_from_wall_and_floor_frames(tmp_path):
    truth = DepthNoiseModel(0.003, 0.002, 0.003)
    write_synthetic_walls(tmp_path / "walls", [1, 2, 3, 4, 5, 6, 7, 8], truth.sigma_m)
    calibration = calibrate_depth_noise(load_recording(tmp_path / "walls"), DEPTH)
    z = np.linspace(1.0, 8.0, 15)
    np.testing.assert_allclose(calibration.model.sigma_m(z), truth.sigma_m(z), rtol=0.05)
    np.testing.assert_allclose(calibration.frame_plane_depth_m, np.repeat(np.arange(1.0, 9.0), 2), atol=0.01)
    assert calibration.model.range_m == pytest.approx((1.0, 8.0), abs=0.05)
    assert np.all(calibration.sigma_se_m < 0.05 * calibration.sigma_m)
    plot_calibration(calibration, tmp_path / "fit.png", reference=truth)
    assert (tmp_path / "fit.png").stat().st_size > 1000


def test_calibration_recovers_the_simulated_d435_within_10_percent(tmp_path):
    simulator = load_config(None, SMALL_CAMERA).simulator
    simulate_wall(tmp_path / "wall", [1, 2, 3, 4, 5, 6], 1, seed=3, config=simulator)
    calibration = calibrate_depth_noise(load_recording(tmp_path / "wall"), DEPTH)
    z = np.linspace(1.0, 6.0, 11)
    np.testing.assert_allclose(calibration.model.sigma_m(z), noise_sigma_m(simulator.camera, z), rtol=0.10)
    # the same frames give the same model, bit for bit (Open3D's threaded RANSAC did not: 4th digit of c)
    again = [calibrate_depth_noise(load_recording(tmp_path / "wall"), DEPTH).model for _ in range(3)]
    assert all(m == calibration.model for m in again)


def test_calibration_refuses_a_short_span(tmp_path):
    write_synthetic_walls(tmp_path / "walls", [3.0, 3.5], DepthNoiseModel(0.0, 0.0, 0.004).sigma_m)
    with pytest.raises(InputError, match=r"span plane depths 3\.00-3\.50 m, only 0\.50 m"):
        calibrate_depth_noise(load_recording(tmp_path / "walls"), DEPTH)


def test_calibration_refuses_frames_without_a_plane(tmp_path):
    K = SYNTHETIC_K
    rng = np.random.default_rng(1)
    meta = RecordingMeta(id="clutter", test="free", participant="none", depth_intrinsics=K,
                         camera_pose=look_at_pose(np.zeros(3), 0.0, 0.0), imus=())
    with RecordingWriter(tmp_path / "clutter") as writer:
        writer.write_meta(meta)
        for i in range(3):
            writer.add_frame(i, i / 30.0, rng.integers(500, 9000, (K.height_px, K.width_px)).astype(np.uint16))
    with pytest.raises(InputError, match=r"frames 0-2 hold no flat surface facing the camera that covers 50% of "
                                         r"their valid depth \(the largest: 0%\)"):
        calibrate_depth_noise(load_recording(tmp_path / "clutter"), DEPTH)


def test_cli_calibrate_depth_end_to_end(tmp_path, capsys):
    write_synthetic_walls(tmp_path / "walls", [1, 3, 5, 7], DepthNoiseModel(0.0, 0.0, 0.004).sigma_m, seed=2)
    out, plot = tmp_path / "noise.yaml", tmp_path / "noise.png"
    assert main(["calibrate-depth", str(tmp_path / "walls"), "--out", str(out), "--figure", str(plot)]) == 0
    assert "wrote" in capsys.readouterr().out
    model = load_noise_model(out)
    assert model.sigma_m(5.0) == pytest.approx(0.1, rel=0.05)
    assert plot.stat().st_size > 1000
    assert set(yaml.safe_load(out.read_text())) == {"a_m", "b", "c_per_m", "range_m", "source"}


@pytest.mark.parametrize("folder, problem", [
    ("missing", "not a folder"),
    ("short", "calibration needs at least 2 m"),
])
def test_cli_calibrate_depth_bad_input_is_one_line(tmp_path, capsys, folder, problem):
    write_synthetic_walls(tmp_path / "short", [2.0, 2.5], DepthNoiseModel(0.0, 0.0, 0.004).sigma_m)
    code = main(["calibrate-depth", str(tmp_path / folder), "--out", str(tmp_path / "noise.yaml")])
    err = capsys.readouterr().err
    assert code == 2 and problem in err and err.count("\n") == 1
    assert not (tmp_path / "noise.yaml").exists()


def test_calibration_config_overrides_reach_the_fit(tmp_path):
    write_synthetic_walls(tmp_path / "walls", [1, 2, 3], DepthNoiseModel(0.0, 0.0, 0.004).sigma_m)
    config = dataclasses.replace(DEPTH, calibration=dataclasses.replace(DEPTH.calibration, min_span_m=5.0))
    with pytest.raises(InputError, match="at least 5 m"):
        calibrate_depth_noise(load_recording(tmp_path / "walls"), config)


def test_calibration_refuses_noise_free_frames(tmp_path):
    write_synthetic_walls(tmp_path / "walls", [1, 3, 5], lambda z: 0.0 * z)
    with pytest.raises(InputError, match="no depth noise"):
        calibrate_depth_noise(load_recording(tmp_path / "walls"), DEPTH)


def test_model_for_another_focal_length():
    """Disparity noise stays in pixels: at a quarter of the focal length sigma_z is 4 times larger."""
    model = DepthNoiseModel(0.001, 0.002, 0.0038, (1.0, 10.0), "wall frames")
    quarter = model.for_focal_length(106.0)
    assert quarter.sigma_m(np.array([1.0, 5.0])) == pytest.approx(4 * model.sigma_m(np.array([1.0, 5.0])))
    assert quarter.range_m == model.range_m and "scaled from fx 424 px to 106 px" in quarter.source
    assert model.for_focal_length(424.0) == DepthNoiseModel(0.001, 0.002, 0.0038, (1.0, 10.0),
                                                             "wall frames (scaled from fx 424 px to 424 px)")
