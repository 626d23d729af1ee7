"""The stage runner on a small simulated recording: perception artifact, resume, refusals."""

import subprocess
import sys

import numpy as np
import pytest

from pipeline.config import load_config
from pipeline.errors import InputError, NotImplementedStageError
from pipeline.recording import load_recording
from pipeline.run import load_perception, process_recording
from pipeline.simulator.recorder import simulate_recording
from pipeline.stages import load_stage

SMALL = ["simulator.camera.width_px=424", "simulator.camera.height_px=240",
         "simulator.camera.fx_px=212", "simulator.camera.fy_px=212"]


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    out = tmp_path_factory.mktemp("run") / "tug"
    simulate_recording(out, "tug", 2, 0, load_config(None, SMALL).simulator)
    return out


@pytest.fixture(scope="module")
def perceived(recording, tmp_path_factory):
    out = tmp_path_factory.mktemp("out")
    config = load_config(None, ["perception.depth.noise_model=" + str(_half_resolution_noise(tmp_path_factory))])
    result = process_recording(recording, out, config, to_stage="perception")
    return out, result


def _half_resolution_noise(tmp_path_factory):
    """The packaged noise model is for fx = 424 px; at half resolution sigma_z doubles (c doubles)."""
    from perception.noise import load_noise_model, save_noise_model, DepthNoiseModel

    model = load_noise_model()
    path = tmp_path_factory.mktemp("noise") / "noise.yaml"
    save_noise_model(DepthNoiseModel(2 * model.a_m, 2 * model.b, 2 * model.c_per_m, source="test"), path)
    return path


def test_perception_artifact_and_outputs(perceived, recording):
    out, result = perceived
    assert result.stages == ("perception",) and result.timings_s["perception"] > 0
    assert (out / "config.yaml").is_file() and (out / "run.log").is_file()
    assert load_config(out / "config.yaml") == load_config(None, [
        "perception.depth.noise_model=" + load_config(out / "config.yaml").perception.depth.noise_model])
    art = load_stage(out, "perception")
    rec = load_recording(recording)
    assert art.header["recording_id"] == rec.meta.id
    assert art.arrays["uv_px"].shape == (rec.n_frames, 7, 2)
    p = load_perception(out)
    assert p.imu is not None and p.imu.sensors == ("r_thigh", "r_shank", "l_thigh", "l_shank")
    # the perceived joints lie near the truth (TUG stays within ~6 m of the camera)
    truth = rec.truth.joints
    k = np.searchsorted(truth.t_s, rec.depth_t_s).clip(0, len(truth.t_s) - 1)
    error = np.linalg.norm(p.vision_world_m - truth.joints_world_m[k], axis=-1)
    assert np.mean(np.isfinite(error)) > 0.85
    assert np.nanmedian(error) < 0.12  # 3.5 px at fx 212 px and 3.5 m is 6 cm sideways, plus 2 cm offsets


def test_clock_offset_recovered_on_a_near_recording(perceived, recording):
    import yaml

    out, _ = perceived
    p = load_perception(out)
    true = yaml.safe_load((recording / "truth" / "imu.yaml").read_text())["clock_offset_s"]
    assert p.imu.offset_estimated
    assert p.imu.clock_offset_s == pytest.approx(true, abs=0.01)


def test_unbuilt_and_inconsistent_stage_spans_are_refused(recording, tmp_path):
    config = load_config()
    with pytest.raises(NotImplementedStageError, match="stage init is not built yet"):
        process_recording(recording, tmp_path / "o", config, to_stage="graph")
    with pytest.raises(InputError, match="--from graph comes after --to perception"):
        process_recording(recording, tmp_path / "o", config, from_stage="graph", to_stage="perception")


def test_cli_run_reports_bad_input_in_one_line(tmp_path):
    done = subprocess.run([sys.executable, "-m", "pipeline.cli", "run", str(tmp_path / "none"), "--out",
                           str(tmp_path / "o"), "--to", "perception"], capture_output=True, text=True)
    assert done.returncode == 2
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and "not a folder" in lines[0]
