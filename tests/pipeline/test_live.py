"""`koopgait live` on a simulated walk played back: causal (frames after a time change nothing estimated
before it), the same output at recorded speed as played as fast as it goes, outcomes printed as they
complete, a camera lost mid-stream keeping what was estimated, and the bad inputs."""

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "perception"))
from test_readers import write_db3  # noqa: E402

from pipeline.core.config import load_config  # noqa: E402
from pipeline.core.errors import CameraLostError, InputError  # noqa: E402
from pipeline.core.recording import load_recording  # noqa: E402
from pipeline.core.stages import load_stage  # noqa: E402
from pipeline.live import StreamFrame, live_session, recording_frames  # noqa: E402
from pipeline.outputs.evaluate import evaluate_estimate  # noqa: E402
from pipeline.simulator.recorder import simulate_recording  # noqa: E402

SMALL = ["simulator.camera.width_px=424", "simulator.camera.height_px=240",
         "simulator.camera.fx_px=212", "simulator.camera.fy_px=212"]
POISON_FRAME = 200
STOP_FRAME = POISON_FRAME + 45


@pytest.fixture(scope="module")
def walk(tmp_path_factory):
    """A 4 m walk at half resolution, its noise model, and the config live runs it with."""
    from perception.noise import DepthNoiseModel, load_noise_model, save_noise_model

    root = tmp_path_factory.mktemp("live")
    simulate_recording(root / "rec", "gait4m", 2, 0, load_config(None, SMALL).simulator)
    packaged = load_noise_model()  # for fx = 424 px; at half resolution sigma_z doubles
    save_noise_model(DepthNoiseModel(2 * packaged.a_m, 2 * packaged.b, 2 * packaged.c_per_m, source="test"),
                     root / "noise.yaml")
    overrides = [f"perception.depth.noise_model={root / 'noise.yaml'}"]
    return root, overrides, load_config(None, overrides)


@pytest.fixture(scope="module")
def played(walk):
    """The walk played back as fast as it goes, with the lines it printed."""
    root, _, config = walk
    printed: list[str] = []
    summary = live_session(root / "rec", root / "fast", config, printer=printed.append)
    return root / "fast", summary, printed


def _joints(out):
    return load_stage(out, "graph").arrays["joints_m"]


def test_live_writes_the_runs_outputs_and_tracks_the_walk(walk, played):
    root, _, _ = walk
    out, summary, printed = played
    assert {"joints.csv", "outcomes.json", "events.csv", "report.html", "config.yaml", "run.log"} <= \
        {p.name for p in out.iterdir()}
    recording = load_recording(root / "rec")
    assert summary.n_frames == recording.n_frames == len(_joints(out))
    graph = load_stage(out, "graph")
    assert graph.header["live"]["stopped"] == "end"
    latency = graph.header["live"]["latency_s"]
    assert latency["window_s"] == pytest.approx(19 / 30, rel=0.01)
    assert latency["median_s"] > 0 and latency["p95_s"] >= latency["median_s"]
    scores = evaluate_estimate(graph.arrays["t_s"], graph.arrays["joints_m"], recording.truth.joints,
                               recording.meta.camera_pose)
    assert scores["form_error_m"]["median"] < 0.03 and scores["jumps"] == 0
    outcomes = json.loads((out / "outcomes.json").read_text())
    assert outcomes["gait_speed"]["ci95"] is not None
    # gait speed printed once while the walk went on, then every outcome with its final value
    during = [line for line in printed if line.startswith("t =")]
    assert len(during) == 1 and "gait_speed" in during[0]
    assert printed.index(during[0]) < printed.index(next(line for line in printed if line.startswith("final")))
    final = float(next(line for line in printed if line.startswith("final  gait_speed")).split()[2])
    assert final == pytest.approx(outcomes["gait_speed"]["value"], abs=5e-4)


def test_a_frame_changes_nothing_estimated_before_it_arrived(walk, played):
    """Frames from POISON_FRAME on are shifted 25 px and their depth scaled; the camera is then lost at
    STOP_FRAME. Every keyframe final before the poison (two seconds before it: the window, the contact
    classifier's look-ahead and a block) is the same bit for bit; the poisoned ones are not; the outputs
    of what was estimated are written, and the error is raised."""
    root, _, config = walk
    recording = load_recording(root / "rec")

    def poisoned():
        for i, frame in enumerate(recording_frames(recording)):
            if i == STOP_FRAME:
                raise CameraLostError("camera lost (test)")
            if i >= POISON_FRAME:
                people = frame.people.copy()
                people[..., 0] += 25.0
                frame = StreamFrame(frame.t_s, frame.depth_m * np.float32(1.1), people, frame.arrival_s)
            yield frame

    with pytest.raises(CameraLostError, match="camera lost"):
        live_session(root / "rec", root / "lost", config, frames=poisoned())
    lost, fast = _joints(root / "lost"), _joints(played[0])
    assert len(lost) == STOP_FRAME
    sure = POISON_FRAME - 60
    assert np.array_equal(lost[:sure], fast[:sure])
    assert np.abs(lost[POISON_FRAME:] - fast[POISON_FRAME:STOP_FRAME]).max() > 0.05
    assert load_stage(root / "lost", "graph").header["live"]["stopped"] == "camera lost (test)"
    assert (root / "lost" / "outcomes.json").exists()


def test_recorded_speed_gives_the_same_output(walk, played):
    root, overrides, _ = walk
    args = [sys.executable, "-m", "pipeline.cli", "live", str(root / "rec"), "--out", str(root / "realtime"),
            "--realtime"] + sum((["--set", o] for o in overrides), [])
    done = subprocess.run(args, capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    assert "latency per keyframe median" in done.stdout and "final  gait_speed" in done.stdout
    assert np.array_equal(_joints(root / "realtime"), _joints(played[0]))
    for name in ("joints.csv", "events.csv"):
        assert (root / "realtime" / name).read_bytes() == (played[0] / name).read_bytes()


def test_a_camera_file_plays_back_as_its_recording_folder(walk, played):
    """The walk's depth frames in a camera.db3 written by librealsense (its keypoints, IMUs and
    recording.yaml beside it): played back through pyrealsense2, the same estimate as from the PNGs."""
    from pipeline.core.depth_png import read_depth_png

    root, _, config = walk
    recording = load_recording(root / "rec")
    folder = root / "bag"
    folder.mkdir()
    for name in ("recording.yaml", "imu.csv"):
        shutil.copy(root / "rec" / name, folder / name)
    shutil.copytree(root / "rec" / "keypoints", folder / "keypoints")
    counts = np.stack([read_depth_png(f, recording.meta.depth_intrinsics) for f in recording.depth_files])
    write_db3(folder / "camera.db3", counts, 1e3 * recording.depth_t_s, intrinsics=recording.meta.depth_intrinsics)
    live_session(folder, root / "from_bag", config, printer=lambda line: None)
    bag, png = root / "from_bag", played[0]
    for stage in ("perception", "init"):  # the same frames, perceived the same (their times differ in the last bit)
        a, b = load_stage(bag, stage).arrays, load_stage(png, stage).arrays
        assert a.keys() == b.keys()
        for name in a:
            if a[name].dtype.kind == "f":
                assert np.allclose(a[name], b[name], rtol=0.0, atol=1e-9, equal_nan=True), (stage, name)
            else:
                assert np.array_equal(a[name], b[name]), (stage, name)
    # and estimated the same: durations compared with a limit do not hang on those last bits (factors.TIME_TOLERANCE_S)
    assert np.allclose(_joints(bag), _joints(png), rtol=0.0, atol=1e-6)


def _cli(*argv):
    return subprocess.run([sys.executable, "-m", "pipeline.cli", "live", *argv], capture_output=True, text=True)


def test_bad_live_inputs_are_one_line_and_write_nothing(walk, tmp_path):
    root, overrides, config = walk
    cases = [
        (["realsense", "--out", str(tmp_path / "a")], "realsense: a connected camera needs --test and --participant"),
        (["realsense", "--out", str(tmp_path / "b"), "--test", "10mwt", "--participant", "P1"],
         "no RealSense camera connected"),
        ([str(root / "rec"), "--out", str(tmp_path / "c"), "--test", "10mwt"], "--test: only goes with a connected"),
        ([str(root / "rec"), "--out", str(tmp_path / "d"), "--set", "fusion.method=vision"],
         "live runs the fixed-lag graph"),
        ([str(tmp_path / "absent"), "--out", str(tmp_path / "e")], "absent"),
    ]
    for argv, message in cases:
        done = _cli(*argv)
        assert done.returncode == 2, (argv, done.stderr)
        assert done.stderr.count("\n") == 1 and message in done.stderr, (argv, done.stderr)
        assert not (tmp_path / argv[argv.index("--out") + 1]).exists()
    recording = load_recording(root / "rec")
    nobody = (StreamFrame(f.t_s, f.depth_m, np.zeros((0, 25, 3)), f.arrival_s)
              for i, f in zip(range(60), recording_frames(recording)))
    with pytest.raises(InputError, match="the person was not seen whole"):
        live_session(root / "rec", tmp_path / "f", config, frames=nobody)
    assert not any((tmp_path / "f" / name).exists() for name in ("joints.csv", "outcomes.json", "stages"))
    assert "the person was not seen whole" in (tmp_path / "f" / "run.log").read_text()  # as a failed run notes it
