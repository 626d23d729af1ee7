"""Determinism (issue 7): the same recording and seeds give byte-identical outputs, in separate processes.

- `koopgait simulate` twice -> identical folders, file by file;
- `koopgait run --to graph` twice on one recording -> identical stage artifacts: every array bit for bit
  (dtype, shape and bytes) and the JSON header except its timing fields, and the same config.yaml;
- the floor plane (perception/depth.py segment_planes): Open3D's RANSAC pick varies between calls with
  the same seed, the refined plane must not, 150 calls bit for bit;
- init + graph run twice from one perception artifact (default threads, and one BLAS / OpenMP thread)
  -> identical init and graph artifacts, strictly;
- `pipeline.faults.inject_fault` twice -> identical folders, and another seed damages other frames.

A difference is reported as the exact file, array (with its largest difference) or header field.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from pipeline.core.config import load_config
from pipeline.faults import FAULTS, inject_fault
from pipeline.core.recording import load_recording
from pipeline.core.stages import load_stage

ROOT = Path(__file__).resolve().parents[1]
SMALL = ["simulator.camera.width_px=212", "simulator.camera.height_px=120",
         "simulator.camera.fx_px=106", "simulator.camera.fy_px=106"]
STAGES = ("perception", "init", "graph")
TIMING_FIELDS = ("wall_s", "timings_s")
"""Header fields that hold wall-clock times (they differ between runs by design)."""
ONE_THREAD = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


def _cli(*args: str, env: dict | None = None) -> None:
    done = subprocess.run([sys.executable, "-m", "pipeline.cli", *args], cwd=ROOT, capture_output=True, text=True,
                          env=None if env is None else {**os.environ, **env}, timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]


def _files(folder: Path) -> dict[str, str]:
    """Relative path -> sha256 of every file under `folder`."""
    return {p.relative_to(folder).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


def _folder_differences(a: Path, b: Path) -> list[str]:
    fa, fb = _files(a), _files(b)
    only = sorted(set(fa) ^ set(fb))
    return [f"only in one: {name}" for name in only] + sorted(n for n in set(fa) & set(fb) if fa[n] != fb[n])


def _simulate(out: Path) -> None:
    _cli("simulate", "--test", "gait4m", "--participant", "2", "--seed", "3", "--out", str(out),
         *(f"--set={s}" for s in SMALL))


@pytest.fixture(scope="module")
def simulated(tmp_path_factory) -> tuple[Path, Path]:
    root = tmp_path_factory.mktemp("determinism")
    _simulate(root / "a")
    _simulate(root / "b")
    return root / "a", root / "b"


def test_simulate_twice_gives_identical_folders(simulated):
    a, b = simulated
    assert len(_files(a)) > 100
    assert _folder_differences(a, b) == []


@pytest.fixture(scope="module")
def runs(simulated, tmp_path_factory) -> dict[str, Path]:
    """Two full runs (--to graph), and init + graph twice more from the first run's perception artifact
    (default threads, and one BLAS / OpenMP thread)."""
    from perception.noise import load_noise_model, save_noise_model

    root = tmp_path_factory.mktemp("runs")
    noise = root / "noise.yaml"
    save_noise_model(load_noise_model().for_focal_length(106), noise)
    outs = {name: root / name for name in ("first", "second", "fusion_again", "fusion_one_thread")}
    noise_set = f"perception.depth.noise_model={noise}"
    for name in ("first", "second"):
        _cli("run", str(simulated[0]), "--out", str(outs[name]), "--to", "graph", "--set", noise_set)
    for name, env in (("fusion_again", None), ("fusion_one_thread", ONE_THREAD)):
        (outs[name] / "stages").mkdir(parents=True)
        shutil.copy(outs["first"] / "stages" / "perception.npz", outs[name] / "stages" / "perception.npz")
        _cli("run", str(simulated[0]), "--out", str(outs[name]), "--from", "init", "--to", "graph",
             "--set", noise_set, "--overwrite", env=env)  # the copied artifact is not koopgait's there
    return outs


def _artifact_differences(a: Path, b: Path, stages=STAGES) -> list[str]:
    """Every array or (non-timing) header field that differs between the stage artifacts of two runs."""
    problems = []
    for stage in stages:
        x, y = load_stage(a, stage), load_stage(b, stage)
        if sorted(x.arrays) != sorted(y.arrays):
            problems.append(f"{stage}: arrays {sorted(x.arrays)} vs {sorted(y.arrays)}")
        for name in sorted(set(x.arrays) & set(y.arrays)):
            u, v = x.arrays[name], y.arrays[name]
            if u.dtype != v.dtype or u.shape != v.shape:
                problems.append(f"{stage}.{name}: {u.dtype} {u.shape} vs {v.dtype} {v.shape}")
            elif u.tobytes() != v.tobytes():
                diff = np.abs(u.astype(float) - v.astype(float)) if u.dtype.kind in "fiub" else None
                where = "" if diff is None else (f", max |difference| {np.nanmax(diff):.3g} at "
                                                 f"{np.unravel_index(np.nanargmax(diff), diff.shape)}")
                problems.append(f"{stage}.{name} {u.dtype} {u.shape}: "
                                f"{np.count_nonzero(u != v)} elements differ{where}")
        for key in sorted(set(x.header) | set(y.header)):
            same = json.dumps(x.header.get(key), sort_keys=True) == json.dumps(y.header.get(key), sort_keys=True)
            if key not in TIMING_FIELDS and not same:
                problems.append(f"{stage} header {key}: {x.header.get(key)!r} vs {y.header.get(key)!r}")
    return problems


def test_run_twice_gives_identical_stage_artifacts(runs):
    """Every array of every stage, and every header field but the timings."""
    first, second = runs["first"], runs["second"]
    assert (first / "config.yaml").read_bytes() == (second / "config.yaml").read_bytes()
    assert load_stage(first, "graph").header["method"] == "koopman"
    assert _artifact_differences(first, second) == []


@pytest.mark.parametrize("again", ["fusion_again", "fusion_one_thread"])
def test_fusion_from_the_same_perception_is_identical(runs, again):
    """init and graph from one perception artifact: bit for bit, with default threads and with one thread."""
    assert _artifact_differences(runs["first"], runs[again], stages=("init", "graph")) == []


def test_plane_segmentation_is_reproducible():
    """segment_planes on the same points with the same seed, 150 times: one plane, bit for bit."""
    from perception.depth import segment_planes

    rng = np.random.default_rng(0)
    n = 4000
    xz = rng.uniform(-3.0, 3.0, (n, 2))
    floor = np.column_stack([xz[:, 0], 1.0 + rng.normal(0.0, 0.01, n), 5.0 + xz[:, 1]])
    points = np.vstack([floor, rng.uniform(-3.0, 8.0, (n // 2, 3))]).astype(np.float32)
    planes = {next(segment_planes(points, 0.03, 1, 100, 200, seed=0)).plane.tobytes() for _ in range(150)}
    assert len(planes) == 1, f"{len(planes)} different planes from 150 identical calls"


def test_the_floor_fit_is_reproducible_where_two_planes_tie(simulated):
    """The determinism suite's own recording (212 x 120 px): its floor points hold two planes 3 cm apart
    with nearly the same support. Open3D's clouds come in a varying point order and Open3D's RANSAC's
    threads picked either plane; the floor fit (seeded RANSAC on sorted points) gives one, bit for bit."""
    from perception.depth import fit_floor, point_cloud, positions, seeded_ransac

    recording = load_recording(simulated[0])
    config = load_config().perception.depth
    floors = {fit_floor(recording, recording.keypoints, config).tobytes() for _ in range(30)}
    assert len(floors) == 1, f"{len(floors)} different floor planes from 30 identical calls"
    K = recording.meta.depth_intrinsics
    depth = recording.depth_m(0)
    clouds = {positions(point_cloud(depth, K, stride=4)).tobytes() for _ in range(20)}
    assert len(clouds) == 1  # sorted: the same array every time (Open3D's own order varies)
    points = positions(point_cloud(depth, K, stride=1))
    picks = {seeded_ransac(points, 0.03, 200, np.random.default_rng(4)).tobytes() for _ in range(5)}
    assert len(picks) == 1


@pytest.mark.parametrize("fault", list(FAULTS))
def test_fault_injection_is_seeded(simulated, tmp_path, fault):
    a = inject_fault(simulated[0], tmp_path / "a", fault, seed=5)
    b = inject_fault(simulated[0], tmp_path / "b", fault, seed=5)
    assert _folder_differences(a, b) == []
    if fault != "clock_offset":  # a constant shift: nothing to draw
        c = inject_fault(simulated[0], tmp_path / "c", fault, seed=6)
        damaged = [f for f in _folder_differences(a, c) if f not in ("recording.yaml", "truth/fault.yaml")]
        assert damaged != []
