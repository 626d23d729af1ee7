"""`koopgait bench`: a tiny run through the CLI (the quick suite cut to one 4 m gait test), the suites, and
the markdown section it maintains."""

import json
import subprocess
import sys

import numpy as np
import pytest

from pipeline.bench import (BENCH_END, BENCH_START, SMALL_CAMERA, SUITES, parse_numbers, suite_named,
                            update_markdown)
from pipeline.compare import METHODS, method_estimates
from pipeline.core.config import load_config
from pipeline.core.errors import InputError
from pipeline.simulator.depth_camera import noise_sigma_m


@pytest.fixture(scope="module")
def bench(tmp_path_factory):
    root = tmp_path_factory.mktemp("bench")
    md = root / "BENCHMARKS.md"
    md.write_text(f"# Benchmarks\n\nbefore\n\n{BENCH_START}\nold numbers\n{BENCH_END}\n\n## After\n\nafter\n")
    done = subprocess.run([sys.executable, "-m", "pipeline.cli", "bench", "--quick", "--tests", "gait4m",
                           "--workers", "2", "--out", str(root / "out"), "--update-benchmarks", str(md)],
                          capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    return root / "out", md, done.stdout


def test_bench_json_holds_every_part_of_the_study(bench):
    out, _, stdout = bench
    summary = json.loads((out / "bench.json").read_text())
    assert "bench quick (custom" in stdout and "koopman" in stdout
    assert summary["suite"]["tests"] == ["gait4m"] and summary["suite"]["participants"] == [1001]
    assert list(summary["recordings"]) == ["gait4m-p1001"] and summary["workers"] == 2
    assert summary["command"].startswith("koopgait bench --quick --out ")
    assert summary["machine"]["cores"] >= 1 and summary["machine"]["python"].startswith("3.")
    form = {m: summary["methods"][m]["form_error_m"] for m in METHODS}
    assert all(0 < f["median"] < 0.15 for f in form.values())
    assert form["koopman"]["median"] < form["vision"]["median"]
    assert summary["methods"]["koopman"]["bins"]["0-3 m"]["depth_rmse_m"] < 0.1
    speed = summary["outcomes"]["koopman"]["gait_speed"]
    assert speed["n"] == 1 and speed["missing"] == 0 and speed["max_abs_error"] < 0.1 and speed["target"] == 0.02
    walking = next(r for r in summary["priors"]["one_step"] if r["activity"] == "walking")
    assert walking["windows"] > 100 and walking["koopman_cm"] < walking["constant_position_cm"]
    assert summary["priors"]["stgcn"]["accuracy"] > 0.8
    estimated = summary["priors"]["one_step_on_estimates"]
    assert estimated["method"] == "baseline"
    walking_from_estimates = next(r for r in estimated["rows"] if r["activity"] == "walking")
    assert walking_from_estimates["windows"] > 100
    assert walking_from_estimates["koopman_cm"] > walking["koopman_cm"]  # the estimate's own error comes in
    calibration = summary["calibration"]
    simulator_c = noise_sigma_m(load_config(None, list(SMALL_CAMERA)).simulator.camera, 1.0)
    assert calibration["simulator_c_per_m"] == pytest.approx(simulator_c)
    assert calibration["c_per_m"] == pytest.approx(simulator_c, rel=0.15)
    stages = summary["speed"]
    assert {"simulate", "perception", "init", "graph (koopman)", "outputs (vision)"} <= set(stages)
    assert all(v["median_s"] > 0 and v["median_ratio"] > 0 for v in stages.values())


def test_pooled_numbers_agree_with_the_recordings_compare(bench):
    out, _, _ = bench
    summary = json.loads((out / "bench.json").read_text())
    compared = json.loads((out / "runs" / "gait4m-p1001" / "compare.json").read_text())
    for method in METHODS:  # one recording: the pooled scores are its own
        assert summary["methods"][method] == compared["methods"][method]["scores"]
    assert (out / "noise_model.yaml").is_file()
    assert load_config(out / "runs" / "gait4m-p1001" / "config.yaml").perception.depth.noise_model == \
        str(out / "noise_model.yaml")  # the suite's perception uses its own wall calibration


def test_priors_from_estimates_score_the_baseline_against_the_truth(bench):
    """Constant position from the baseline's estimates, recomputed here: mean |x^_k - x_{k+1}| over the windows
    k-1 .. k+1 of one true activity."""
    from pipeline.outputs.evaluate import truth_at
    from pipeline.core.records import ACTIVITIES
    from pipeline.sources import open_recording

    out, _, _ = bench
    summary = json.loads((out / "bench.json").read_text())
    t_s, joints = method_estimates(out / "runs" / "gait4m-p1001")["baseline"]
    truth = open_recording(out / "recordings" / "gait4m-p1001").truth.joints
    target = truth_at(truth, t_s)
    label = truth.activity[np.abs(truth.t_s[None, :] - t_s[:, None]).argmin(axis=1)]
    ok = np.isfinite(joints).all(axis=(1, 2)) & np.isfinite(target).all(axis=(1, 2))
    for row in summary["priors"]["one_step_on_estimates"]["rows"]:
        code = ACTIVITIES.index(row["activity"])
        k = np.arange(1, len(t_s) - 1)
        k = k[(label[k - 1] == code) & (label[k] == code) & (label[k + 1] == code) & ok[k - 1] & ok[k] & ok[k + 1]]
        assert row["windows"] == len(k)
        error = np.linalg.norm(joints[k] - target[k + 1], axis=-1).mean()
        assert row["constant_position_cm"] == pytest.approx(100 * error, rel=1e-6)


def test_markdown_section_figures_and_the_rest_of_the_file(bench):
    out, md, _ = bench
    text = md.read_text()
    assert text.startswith("# Benchmarks\n\nbefore\n\n" + BENCH_START)
    assert text.endswith(BENCH_END + "\n\n## After\n\nafter\n") and "old numbers" not in text
    section = text[text.index(BENCH_START):text.index(BENCH_END) + len(BENCH_END)] + "\n"
    assert section == (out / "bench.md").read_text().replace("](", "](benchmarks/figures/")
    for needle in ("| koopman |", "depth RMSE", "ST-GCN", "const. velocity", "gait speed (<= 0.02 m/s)",
                   "Depth noise calibration", "| perception |", " cores (", "Python 3."):
        assert needle in section
    import matplotlib.image

    for name in ("fig4_form_error.png", "fig5_centroid_depth.png", "fig6_side_views.png"):
        assert f"](benchmarks/figures/{name})" in section
        assert (md.parent / "benchmarks" / "figures" / name).read_bytes() == (out / name).read_bytes()
        assert matplotlib.image.imread(out / name).std() > 0.01


def test_update_markdown_appends_replaces_and_refuses_broken_markers(tmp_path):
    path = tmp_path / "B.md"
    path.write_text("# B\n")
    update_markdown(path, f"{BENCH_START}\none\n{BENCH_END}\n")
    assert path.read_text() == f"# B\n\n{BENCH_START}\none\n{BENCH_END}\n"
    update_markdown(path, f"{BENCH_START}\ntwo\n{BENCH_END}\n")
    assert path.read_text() == f"# B\n\n{BENCH_START}\ntwo\n{BENCH_END}\n"
    path.write_text(f"# B\n{BENCH_START}\nno end\n")
    with pytest.raises(InputError, match="expected one"):
        update_markdown(path, f"{BENCH_START}\nthree\n{BENCH_END}\n")
    assert path.read_text() == f"# B\n{BENCH_START}\nno end\n"


def test_suites_and_their_options():
    full = SUITES["full"]
    assert len(full.participants) >= 6 and set(full.tests) == {"10mwt", "tug", "5xsts"} and not full.camera
    held_out = load_config().learning.data.held_out_participants
    assert all(held_out[0] <= p <= held_out[1] for p in full.participants + SUITES["quick"].participants)
    assert len(full.recordings()) == 18 and full.recordings()[0] == ("10mwt-p1001", "10mwt", 1001)
    assert suite_named("quick") == SUITES["quick"]
    custom = suite_named("full", tests="tug", participants=(1001, 1002))
    assert custom.recordings() == [("tug-p1001", "tug", 1001), ("tug-p1002", "tug", 1002)]
    assert "custom" in custom.name
    with pytest.raises(InputError, match="unknown test 'walk'"):
        suite_named("quick", tests="walk")
    assert parse_numbers("1001, 1002") == (1001, 1002)
    with pytest.raises(InputError, match="--participants"):
        parse_numbers("one")


def test_cli_refuses_bad_options_in_one_line(tmp_path):
    for args in (["--workers", "0"], ["--tests", "walk"], ["--participants", "-1"]):
        done = subprocess.run([sys.executable, "-m", "pipeline.cli", "bench", "--quick", "--out", str(tmp_path / "o"),
                               *args], capture_output=True, text=True)
        assert done.returncode == 2, args
        assert len(done.stderr.strip().splitlines()) == 1, done.stderr
    assert not (tmp_path / "o").exists()
