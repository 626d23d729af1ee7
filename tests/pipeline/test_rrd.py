"""`koopgait run --rrd`: the rerun recording holds the point clouds, keypoints and skeletons over time."""

import subprocess
import sys
from collections import Counter

import numpy as np
import pytest

from perception.noise import load_noise_model, save_noise_model
from pipeline.core.config import load_config
from pipeline.core.errors import InputError, MissingExtraError
from pipeline.outputs.evaluate import truth_at
from pipeline.core.recording import load_recording
from pipeline.rrd import check_rrd
from pipeline.simulator.recorder import simulate_recording
from pipeline.core.stages import load_stage

QUARTER = ["simulator.camera.width_px=212", "simulator.camera.height_px=120",
           "simulator.camera.fx_px=106", "simulator.camera.fy_px=106"]


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """A 4 m walk at quarter resolution, processed with --rrd through the real command line."""
    folder = tmp_path_factory.mktemp("rrd")
    recording = folder / "walk"
    simulate_recording(recording, "gait4m", 3, 0, load_config(None, QUARTER).simulator)
    noise = folder / "noise.yaml"
    save_noise_model(load_noise_model().for_focal_length(106), noise)
    out, rrd = folder / "out", folder / "view" / "walk.rrd"
    done = subprocess.run([sys.executable, "-m", "pipeline.cli", "run", str(recording), "--out", str(out),
                           "--method", "ekf", "--rrd", str(rrd), "--set", f"perception.depth.noise_model={noise}"],
                          capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr
    return recording, out, rrd, done.stdout


def _chunks(path):
    from rerun.chunk import RrdReader

    return list(RrdReader(path).stream().to_chunks())


def test_rrd_holds_every_entity_over_time(run):
    recording, out, rrd, stdout = run
    assert f"rerun recording: {rrd}" in stdout and rrd.stat().st_size > 10_000
    assert not list(rrd.parent.glob(".*partial"))
    rows = Counter()
    for chunk in _chunks(rrd):
        rows[str(chunk.entity_path)] += chunk.num_rows
    n_keyframes = len(load_stage(out, "graph").arrays["t_s"])
    n_frames = load_recording(recording).n_frames
    for entity in ("/world/skeleton/ekf/joints", "/world/skeleton/ekf/links", "/world/skeleton/truth/links"):
        assert rows[entity] == n_keyframes, entity
    # one keypoint and one point cloud row per frame with a detected person (nearly all of them)
    assert 0.9 * n_frames <= rows["/world/person_points"] == rows["/world/camera/image/keypoints"] <= n_frames
    assert rows["/world/camera"] >= 1 and rows["/world/camera/image"] >= 1


def test_point_clouds_show_the_person_in_the_world_frame(run):
    """Each frame's cloud (the region of interest: the person and what is behind) has points on the body
    near every true joint of that frame: the clouds are in the world frame and on the right timeline."""
    import pyarrow as pa

    recording, _, rrd, _ = run
    rec = load_recording(recording)
    gaps = []
    for chunk in _chunks(rrd):
        if str(chunk.entity_path) != "/world/person_points":
            continue
        batch = pa.Table.from_batches([chunk.to_record_batch()])
        for t, points in zip(batch["time"].to_pylist(), batch["Points3D:positions"].to_pylist()):
            joints = truth_at(rec.truth.joints, np.array([rec.depth_t_s[0] + t.total_seconds()]))[0]
            points = np.asarray(points, dtype=float).reshape(-1, 3)
            gaps.append(np.median(np.min(np.linalg.norm(points[None] - joints[:, None], axis=-1), axis=1)))
    assert len(gaps) > 0.9 * rec.n_frames
    assert np.median(gaps) < 0.15  # joint centre to the nearest surface point: limb radius plus depth noise


def test_rrd_refusals(tmp_path, monkeypatch):
    with pytest.raises(InputError, match="must be a .rrd file"):
        check_rrd(tmp_path / "view.mp4")
    import importlib.util

    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "rerun" else real(name, *a))
    with pytest.raises(MissingExtraError, match=r"pip install 'koopgait\[viz\]'"):
        check_rrd(tmp_path / "view.rrd")


def test_missing_extra_refused_before_any_work(tmp_path):
    """Without rerun-sdk the command stops with one line and writes nothing."""
    code = ("import importlib.util, sys; real = importlib.util.find_spec; "
            "importlib.util.find_spec = lambda n, *a: None if n == 'rerun' else real(n, *a); "
            "from pipeline.cli import main; sys.exit(main(sys.argv[1:]))")
    done = subprocess.run([sys.executable, "-c", code, "run", str(tmp_path / "nowhere"), "--out",
                           str(tmp_path / "out"), "--rrd", str(tmp_path / "v.rrd")], capture_output=True, text=True)
    assert done.returncode == 3 and done.stderr.strip().splitlines()[-1].startswith("koopgait: error: --rrd needs")
    assert sorted(p.name for p in tmp_path.iterdir()) == []
