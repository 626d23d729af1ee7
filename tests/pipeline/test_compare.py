"""`koopgait compare` on a small simulated walk: one perception, every method, tables, figures, compare.html."""

import base64
import csv
import dataclasses
import io
import json
import os
import re
import subprocess
import sys

import numpy as np
import pytest

from pipeline.compare import (FIGURE_FILES, METHODS, compare_csv, compare_html, comparison_figures,
                              method_estimates, method_samples, summarise)
from pipeline.core.config import load_config
from pipeline.outputs.evaluate import evaluate_estimate
from pipeline.core.recording import load_recording
from pipeline.simulator.recorder import simulate_recording

SMALL = ["simulator.camera.width_px=424", "simulator.camera.height_px=240",
         "simulator.camera.fx_px=212", "simulator.camera.fy_px=212"]


@pytest.fixture(scope="module")
def compared(tmp_path_factory):
    """A 4 m gait test at half resolution, through the real CLI."""
    from perception.noise import DepthNoiseModel, load_noise_model, save_noise_model

    root = tmp_path_factory.mktemp("compare")
    simulate_recording(root / "rec", "gait4m", 2, 0, load_config(None, SMALL).simulator)
    packaged = load_noise_model()  # for fx = 424 px; at half resolution sigma_z doubles
    save_noise_model(DepthNoiseModel(2 * packaged.a_m, 2 * packaged.b, 2 * packaged.c_per_m, source="test"),
                     root / "noise.yaml")
    done = subprocess.run([sys.executable, "-m", "pipeline.cli", "compare", str(root / "rec"), "--out",
                           str(root / "out"), "--set", f"perception.depth.noise_model={root / 'noise.yaml'}"],
                          capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    return root / "rec", root / "out", done.stdout


def test_perception_runs_once_and_every_method_has_its_outputs(compared):
    _, out, stdout = compared
    assert "stage perception" in (out / "run.log").read_text()
    for method in METHODS:
        assert method in stdout
        folder = out / method
        assert {"outcomes.json", "joints.csv", "report.html"} <= {p.name for p in folder.iterdir()}
        for stage in ("perception", "init"):  # the shared artifacts, not redone
            assert (folder / "stages" / f"{stage}.npz").read_bytes() == (out / "stages" / f"{stage}.npz").read_bytes()
        assert "stage perception" not in (folder / "run.log").read_text()
        assert load_config(folder / "config.yaml").fusion.method == method
    summary = json.loads((out / "compare.json").read_text())
    assert set(summary["timings_s"]) == {"perception", "init"}
    assert all(set(e["timings_s"]) == {"graph", "outputs"} for e in summary["methods"].values())


def test_outcomes_give_the_imu_mountings_the_graph_used(compared):
    """The graph methods' outcomes.json name each IMU's sensor-to-link rotation as calibrated, near the one the
    simulator drew; vision and ekf use no IMU calibration and have none."""
    import yaml
    from scipy.spatial.transform import Rotation

    rec, out, _ = compared
    drawn = yaml.safe_load((rec / "truth" / "imu.yaml").read_text())["sensors"]
    for method in METHODS:
        imus = json.loads((out / method / "outcomes.json").read_text()).get("imus")
        if method in ("vision", "ekf"):
            assert imus is None
            continue
        assert set(imus) == set(drawn)
        for sensor, cal in imus.items():
            assert cal["mounting"] == "calibrated" and cal["residual_rad"] > 0 and len(cal["gyro_bias_rad_s"]) == 3
            off = Rotation.from_matrix(np.asarray(cal["R_link_sensor"]) @ np.asarray(drawn[sensor]["R_link_sensor"]).T)
            assert off.magnitude() < np.deg2rad(20.0), (method, sensor)


def test_scores_are_the_evaluation_of_each_method(compared):
    rec, out, _ = compared
    recording = load_recording(rec)
    summary = json.loads((out / "compare.json").read_text())
    assert list(summary["methods"]) == list(METHODS) and summary["truth"]
    for method, (t, joints) in method_estimates(out).items():
        expected = evaluate_estimate(t, joints, recording.truth.joints, recording.meta.camera_pose)
        assert summary["methods"][method]["scores"] == json.loads(json.dumps(expected))
    form = {m: e["scores"]["form_error_m"] for m, e in summary["methods"].items()}
    assert all(f["median"] < 0.15 for f in form.values())
    assert form["koopman"]["median"] < form["vision"]["median"]  # the graph improves on back-projection
    assert summary["methods"]["koopman"]["scores"]["jumps"] <= summary["methods"]["vision"]["scores"]["jumps"]
    outcome = summary["methods"]["koopman"]["outcomes"]["gait_speed"]
    assert outcome["unit"] == "m/s" and outcome["error"] == pytest.approx(outcome["value"] - outcome["truth"], abs=1e-6)
    own = json.loads((out / "koopman" / "outcomes.json").read_text())["gait_speed"]["value"]
    assert outcome["value"] == own


def test_csv_has_one_row_per_method_matching_the_json(compared):
    _, out, _ = compared
    summary = json.loads((out / "compare.json").read_text())
    rows = list(csv.DictReader(io.StringIO((out / "compare.csv").read_text())))
    assert [r["method"] for r in rows] == list(METHODS)
    for row in rows:
        entry = summary["methods"][row["method"]]
        assert float(row["form_error_p95_m"]) == pytest.approx(entry["scores"]["form_error_m"]["p95"])
        assert int(row["jumps"]) == entry["scores"]["jumps"]
        assert float(row["gait_speed_error_m_s"]) == pytest.approx(entry["outcomes"]["gait_speed"]["error"])
        assert "depth_rmse_m_3-7m" in row and "jitter_p95_m_0-3m" in row


def _images(page: str) -> list[bytes]:
    sources = re.findall(r'<img[^>]* src="([^"]+)"', page)
    assert all(s.startswith("data:image/png;base64,") for s in sources)
    return [base64.b64decode(s.split(",", 1)[1]) for s in sources]


def test_figures_and_a_self_contained_page(compared):
    import matplotlib.image

    _, out, _ = compared
    for name in FIGURE_FILES.values():
        image = matplotlib.image.imread(out / name)
        assert image.shape[0] > 200 and image.std() > 0.01  # drawn, not blank
    page = (out / "compare.html").read_text()
    images = _images(page)
    assert sorted(images) == sorted((out / name).read_bytes() for name in FIGURE_FILES.values())
    assert "<script" not in page and not re.findall(r'(?:src|href)="(?!data:)', page)  # loads nothing
    assert "Fig. 4" in page and "koopman" in page and "gait speed" in page


def test_without_truth_only_what_needs_no_truth(compared):
    rec, out, _ = compared
    recording = dataclasses.replace(load_recording(rec), truth=None)
    outcomes = {m: json.loads((out / m / "outcomes.json").read_text()) for m in METHODS}
    timings = {"shared": {"perception": 1.0, "init": 0.1}} | {m: {"graph": 1.0, "outputs": 0.1} for m in METHODS}
    estimates = method_estimates(out)
    summary = summarise(recording, estimates, outcomes, timings, load_config(), method_samples(recording, estimates))
    assert not summary["truth"]
    for method, entry in summary["methods"].items():
        assert "form_error_m" not in entry["scores"] and "jitter_p95_m" in entry["scores"]["bins"]["0-3 m"]
        assert "truth" not in entry["outcomes"]["gait_speed"]
        assert entry["outcomes"]["gait_speed"]["value"] == outcomes[method]["gait_speed"]["value"]
    koopman, vision = (summary["methods"][m]["scores"] for m in ("koopman", "vision"))
    assert koopman["bins"]["3-7 m"]["jitter_p95_m"] < vision["bins"]["3-7 m"]["jitter_p95_m"]
    rows = list(csv.DictReader(io.StringIO(compare_csv(summary))))
    assert len(rows) == len(METHODS) and "form_error_median_m" not in rows[0]
    pngs = comparison_figures(recording, estimates, 60)
    assert set(pngs) == {"depth", "side_views"}  # Fig. 4 needs truth
    assert len(_images(compare_html(summary, pngs))) == 2


def test_a_bad_recording_is_one_line_and_leaves_nothing(tmp_path):
    done = subprocess.run([sys.executable, "-m", "pipeline.cli", "compare", str(tmp_path / "none"), "--out",
                           str(tmp_path / "out")], capture_output=True, text=True)
    assert done.returncode == 2
    assert len(done.stderr.strip().splitlines()) == 1 and "none" in done.stderr
    assert not os.path.exists(tmp_path / "out")


def test_vision_rows_without_a_skeleton_still_draw(compared):
    """Vision may have no complete skeleton at the side-view keyframes: its row says so instead of failing."""
    rec, out, _ = compared
    recording = load_recording(rec)
    estimates = method_estimates(out)
    t, joints = estimates["vision"]
    estimates["vision"] = (t, np.full_like(joints, np.nan))
    pngs = comparison_figures(recording, estimates, 60)
    assert set(pngs) == {"form_error", "depth", "side_views"}
