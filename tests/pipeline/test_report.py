"""The outputs stage on a small simulated recording: every file, the report in headless Chromium, and
atomic writes (a failure leaves no half-written or partial output)."""

import contextlib
import dataclasses
import json
from html import escape
import re
import shutil
import subprocess

import numpy as np
import pytest

from pipeline.core.config import config_hash, load_config
from pipeline.core.records import ACTIVITIES
from pipeline.core.errors import InputError
from pipeline.outputs.evaluate import truth_at
from pipeline.outputs.outcomes import outcome_definitions
from pipeline.outputs.stage import OUTPUT_FILES, calibrated_sigmas, write_outputs
from pipeline.core.recording import load_recording, read_events_csv, read_joint_sigma, read_motion_csv
from pipeline.simulator.recorder import simulate_recording
from pipeline.core.stages import save_stage

SMALL = ["simulator.camera.width_px=424", "simulator.camera.height_px=240",
         "simulator.camera.fx_px=212", "simulator.camera.fy_px=212"]
CHROMIUM_FLAGS = ("--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                  "--disable-background-networking", "--disable-component-update", "--disable-sync")
FIGURES_WITH_TRUTH = 5


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    path = tmp_path_factory.mktemp("rec") / "gait4m"
    simulate_recording(path, "gait4m", 2, 0, load_config(None, SMALL).simulator)
    return load_recording(path)


def _stages(recording, out, recording_id=None):
    """graph and init artifacts made from the truth plus 1 cm noise (no perception or fusion run)."""
    rng = np.random.default_rng(0)
    t = recording.depth_t_s
    truth = recording.truth
    joints = truth_at(truth.joints, t) + rng.normal(0.0, 0.01, (len(t), 7, 3))
    k = np.clip(np.searchsorted(truth.joints.t_s, t), 0, len(truth.joints.t_s) - 1)
    contact = np.clip(truth.contacts.contact[k].astype(float) + rng.normal(0, 0.1, (len(t), 2)), 0, 1)
    rid = recording_id or recording.meta.id
    save_stage(out, "init", {"t_s": t, "joints_m": joints, "joint_sigma_m": np.full((len(t), 7, 3), 0.02),
                             "contact_probability": contact}, "test", rid)
    save_stage(out, "graph", {"t_s": t, "joints_m": joints, "activity": truth.joints.activity[k]}, "test", rid,
               {"method": "koopman"})


@pytest.fixture(scope="module")
def outputs(recording, tmp_path_factory):
    out = tmp_path_factory.mktemp("out")
    _stages(recording, out)
    return out, write_outputs(recording, out, load_config())


def _outputs_in(folder):
    return sorted(p.name for p in folder.iterdir() if p.name != "stages")


def test_every_output_is_written(outputs, recording):
    out, paths = outputs
    assert [p.name for p in paths] == list(OUTPUT_FILES) and all(p.parent == out for p in paths)
    assert _outputs_in(out) == sorted(OUTPUT_FILES)
    joints = read_motion_csv(out / "joints.csv")
    assert joints.joints_world_m.shape == (recording.n_frames, 7, 3) and joints.has_activity
    assert np.allclose(read_joint_sigma(out / "joints.csv"), 0.02 * np.sqrt(3))  # the init stage's sigmas
    events = read_events_csv(out / "events.csv")
    assert np.sum(events.kind == "heel_strike") >= 6
    outcomes = json.loads((out / "outcomes.json").read_text())
    assert outcomes["recording_id"] == recording.meta.id and outcomes["method"] == "koopman"
    assert outcomes["config_hash"] == config_hash(load_config().outputs)
    assert outcomes["gait_speed"]["unit"] == "m/s" and outcomes["events"]["source"] == "contacts"
    assert {"cadence", "step_length", "step_width"} <= set(outcomes) and "tug_time" not in outcomes
    assert outcomes["definitions"] == outcome_definitions("gait4m", load_config().outputs)
    assert {k for k, v in outcomes.items() if isinstance(v, dict) and "value" in v} <= set(outcomes["definitions"])
    assert (out / "joints.trc").read_text().startswith("PathFileType\t4\t(X/Y/Z)")
    assert (out / "joints.c3d").stat().st_size > 1000
    assert not list(out.glob(".*partial"))


def test_report_is_one_self_contained_file(outputs):
    out, _ = outputs
    html = (out / "report.html").read_text()
    sources = re.findall(r'<img[^>]* src="([^"]+)"', html)
    assert len(sources) == FIGURES_WITH_TRUTH
    assert all(s.startswith("data:image/png;base64,") for s in sources)
    assert "<script" not in html and "http://" not in html and "https://" not in html
    assert "gait speed" in html and "truth" in html
    definitions = json.loads((out / "outcomes.json").read_text())["definitions"]
    table = html[html.index("<h3>Definitions</h3>"):html.index("<h2>", html.index("<h3>Definitions</h3>"))]
    for name in ("gait_speed", "cadence", "step_length", "step_width", "events"):
        assert escape(definitions[name]["definition"]) in table and escape(definitions[name]["source"]) in table


def _chromium() -> str:
    path = next((shutil.which(n) for n in ("chromium", "chromium-browser") if shutil.which(n)), None)
    if path is None:
        pytest.skip("chromium is not installed (Debian: apt-get install chromium)")
    return path


def _run_chromium(chromium, tmp_path, *args):
    profile = tmp_path / f"profile-{len(list(tmp_path.iterdir()))}"
    done = subprocess.run([chromium, *CHROMIUM_FLAGS, f"--user-data-dir={profile}", *args],
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr[-2000:]
    return done.stdout


CHECK_SCRIPT = """<script>window.addEventListener('load', function () {
  var images = Array.prototype.slice.call(document.images);
  var drawn = images.filter(function (i) { return i.complete && i.naturalWidth > 0; }).length;
  var marker = document.createElement('p');
  marker.id = 'figure-check';
  marker.textContent = 'figures drawn ' + drawn + ' of ' + images.length;
  document.body.appendChild(marker);
});</script>"""


def test_report_renders_in_headless_chromium(outputs, tmp_path):
    chromium = _chromium()
    out, _ = outputs
    page = tmp_path / "check.html"  # a copy with a script that counts the decoded images
    page.write_text((out / "report.html").read_text().replace("</body>", CHECK_SCRIPT + "</body>"))
    dom = _run_chromium(chromium, tmp_path, "--dump-dom", page.as_uri())
    assert f"figures drawn {FIGURES_WITH_TRUTH} of {FIGURES_WITH_TRUTH}" in dom
    shot = tmp_path / "report.png"
    _run_chromium(chromium, tmp_path, "--window-size=1100,2400", "--hide-scrollbars",
                  f"--screenshot={shot}", (out / "report.html").as_uri())
    import matplotlib.image

    pixels = matplotlib.image.imread(shot)[..., :3]
    drawn = np.any(pixels < 0.9, axis=-1)
    assert drawn.mean() > 0.02  # not a blank page
    rows = np.flatnonzero(drawn.any(axis=1))
    assert rows[-1] - rows[0] > 1500  # content all the way down: the figures, not only the text


def test_a_failure_before_writing_leaves_the_folder_as_it_was(recording, tmp_path, monkeypatch):
    import pipeline.outputs.report

    _stages(recording, tmp_path)

    def broken(*args, **kwargs):
        raise RuntimeError("figure failed")

    monkeypatch.setattr(pipeline.outputs.report, "render_report", broken)
    with pytest.raises(RuntimeError, match="figure failed"):
        write_outputs(recording, tmp_path, load_config())
    assert _outputs_in(tmp_path) == []
    monkeypatch.undo()
    write_outputs(recording, tmp_path, load_config())
    before = {name: (tmp_path / name).read_bytes() for name in OUTPUT_FILES}
    monkeypatch.setattr(pipeline.outputs.report, "render_report", broken)
    with pytest.raises(RuntimeError):
        write_outputs(recording, tmp_path, load_config())
    assert {name: (tmp_path / name).read_bytes() for name in OUTPUT_FILES} == before


def test_a_crash_while_writing_leaves_no_half_file(recording, tmp_path, monkeypatch):
    import pipeline.core.errors
    import pipeline.outputs.stage

    _stages(recording, tmp_path)
    real = pipeline.core.errors.atomic_file

    @contextlib.contextmanager
    def crashing(path, mode="w"):
        with real(path, mode) as f:
            if path.name == "outcomes.json":
                f.write(b'{"half": ')
                raise OSError("disk full")
            yield f

    monkeypatch.setattr(pipeline.outputs.stage, "atomic_file", crashing)
    with pytest.raises(OSError, match="disk full"):
        write_outputs(recording, tmp_path, load_config())
    written = _outputs_in(tmp_path)
    assert "outcomes.json" not in written and not [n for n in written if "partial" in n]
    assert written == sorted(OUTPUT_FILES[:OUTPUT_FILES.index("outcomes.json")])
    for name in written:  # the files before the crash are whole
        assert (tmp_path / name).stat().st_size > 0


def test_options_stale_files_and_refusals(recording, tmp_path):
    _stages(recording, tmp_path)
    write_outputs(recording, tmp_path, load_config())
    paths = write_outputs(recording, tmp_path, load_config(None, ["outputs.report=false",
                                                                  "outputs.export_units=m"]))
    assert "report.html" not in [p.name for p in paths] and not (tmp_path / "report.html").exists()
    assert "\tm\t" in (tmp_path / "joints.trc").read_text().splitlines()[2]
    other = tmp_path / "other"
    _stages(recording, other, recording_id="someone-else")
    with pytest.raises(InputError, match="comes from recording 'someone-else'"):
        write_outputs(recording, other, load_config())


def test_vision_estimate_with_missing_joints(recording, tmp_path):
    t = recording.depth_t_s
    joints = truth_at(recording.truth.joints, t)
    joints[::7, 2] = np.nan  # the vision method misses joints
    save_stage(tmp_path, "graph", {"t_s": t, "joints_m": joints, "activity": np.full(len(t), -1, np.int8)},
               "test", recording.meta.id, {"method": "vision"})
    paths = write_outputs(recording, tmp_path, load_config())
    assert [p.name for p in paths] == list(OUTPUT_FILES)
    assert read_joint_sigma(tmp_path / "joints.csv") is None  # the vision method has no sigma
    outcomes = json.loads((tmp_path / "outcomes.json").read_text())
    assert outcomes["events"]["source"] == "kinematics" and outcomes["gait_speed"]["value"] > 0.3
    assert np.isnan(read_motion_csv(tmp_path / "joints.csv").joints_world_m[::7, 2]).all()


def test_the_graphs_marginals_get_each_joints_floor(recording, tmp_path):
    t = recording.depth_t_s
    rng = np.random.default_rng(1)
    joints = truth_at(recording.truth.joints, t) + rng.normal(0.0, 0.01, (len(t), 7, 3))
    A = rng.normal(0.0, 0.003, (len(t), 21, 21))
    cov = A @ np.swapaxes(A, 1, 2) + 1e-6 * np.eye(21)  # correlated joints, as the graph's marginals
    sigma = np.sqrt(np.diagonal(cov, 0, 1, 2)).reshape(len(t), 7, 3)
    floor = np.array([0.011, 0.02, 0.013, 0.015, 0.02, 0.013, 0.015])
    sigma2, cov2 = calibrated_sigmas(sigma, cov, floor)
    assert np.allclose(sigma2, np.sqrt(sigma ** 2 + floor[:, None] ** 2))
    assert np.allclose(np.sqrt(np.diagonal(cov2, 0, 1, 2)).reshape(len(t), 7, 3), sigma2)
    off = ~np.eye(21, dtype=bool)
    assert np.array_equal(cov2[:, off], cov[:, off])  # the floor is independent of the graph's errors
    assert calibrated_sigmas(sigma, None, floor)[1] is None

    walking = np.full(len(t), ACTIVITIES.index("walking"), np.int8)
    save_stage(tmp_path, "graph", {"t_s": t, "joints_m": joints, "activity": walking, "joint_sigma_m": sigma,
                                   "joint_cov_m2": cov},
               "test", recording.meta.id, {"method": "koopman", "joint_sigma": "graph marginals"})
    floored = "outputs.joint_sigma_floor_m=[" + ",".join(map(str, floor)) + "]"
    sigmas, widths = {}, {}
    for name, overrides in (("own", ["outputs.joint_sigma_floor_m=[0,0,0,0,0,0,0]"]), ("floor", [floored])):
        write_outputs(recording, tmp_path, load_config(None, overrides + ["outputs.report=false"]))
        sigmas[name] = read_joint_sigma(tmp_path / "joints.csv")
        outcomes = json.loads((tmp_path / "outcomes.json").read_text())
        lo, hi = outcomes["gait_speed"]["ci95"]
        widths[name] = hi - lo
        assert ("joint_sigma_floor_m" in outcomes["joint_sigma"]) == (name == "floor")
    assert np.allclose(sigmas["own"], np.linalg.norm(sigma, axis=-1), atol=1e-6)
    assert np.allclose(sigmas["floor"], np.linalg.norm(sigma2, axis=-1), atol=1e-6)
    assert widths["floor"] > widths["own"]  # the sampled skeletons carry the floor too


def test_a_renderer_process_writes_the_same_report(outputs, recording, tmp_path, caplog):
    """`koopgait run` on several cores renders the report and computes the outcomes in a process started
    stages ahead (its imports off this process's path): the same bytes in every output. If that process
    has died, they are computed and rendered here."""
    import os

    from pipeline.outputs.report import start_renderer

    out, _ = outputs
    _stages(recording, tmp_path)

    def same_files() -> bool:
        return all((tmp_path / name).read_bytes() == (out / name).read_bytes() for name in OUTPUT_FILES)

    renderer = start_renderer()
    try:
        write_outputs(recording, tmp_path, load_config(), renderer)
        assert same_files()
        for name in OUTPUT_FILES:
            (tmp_path / name).unlink()
        renderer.submit(os._exit, 9)  # killed (for memory, say) before the outputs
        write_outputs(recording, tmp_path, load_config(), renderer)
    finally:
        renderer.shutdown()
    assert same_files()
    assert "renderer process died (killed or out of memory?); computing here" in caplog.text


def test_definitions_table_follows_the_outcomes_shown():
    """A TUG: its time and phases from the estimate, cadence from the truth only; step length in neither."""
    from pipeline.core.records import CameraPose, GaitEvents
    from pipeline.outputs.report import ReportData, _definitions_table

    definitions = outcome_definitions("tug")
    phase = {"value": 1.0, "unit": "s", "t_start_s": 0.0, "t_end_s": 1.0}
    outcomes = {"tug_time": {**phase, "phases": {"walk_out": phase, "turn": phase}}, "definitions": definitions}
    t = np.arange(3) / 30.0
    data = ReportData("r", "tug", "koopman", t, np.zeros((3, 7, 3)), np.full(3, -1), np.zeros((3, 4)), (),
                      GaitEvents(np.zeros(0), np.zeros(0, "<U1"), np.zeros(0, "<U11")), outcomes,
                      CameraPose(np.eye(3), np.zeros(3)),
                      truth_outcomes={"cadence": {"value": 90.0, "unit": "steps/min"}})
    table = _definitions_table(data)
    names = re.findall(r"<tr><td>([^<]+)</td>", table)
    assert names == ["tug time", "walk out", "turn", "cadence"]
    assert escape(definitions["tug_time.phases.walk_out"]["definition"]) in table
    assert escape(definitions["step_length"]["definition"]) not in table
    assert _definitions_table(dataclasses.replace(data, outcomes={}, truth_outcomes=None)) == ""
