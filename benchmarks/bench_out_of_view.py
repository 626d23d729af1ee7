"""Out of view: every method of `koopgait compare` on a simulated TUG whose person leaves the camera's view.

Two cases, both seeded (participant 2, seed 0 unless told):

    rig        the camera of configs/rig_tug_out_of_view.yaml stands beside the walkway, halfway along it;
               the person walks past it, turns out of its view and comes back (about 5 s out of view)
    occluded   the default camera, and the occlusion fault of pipeline.faults over 10 s: every keypoint at
               zero confidence and every depth pixel invalid (no vision at all), the IMUs still running
    clean      the occluded case's recording without the fault: what its frames in view should match

For every method (vision, ekf, baseline, cv, koopman): the skeleton form error median / p95 (cm) over the
whole recording, over the keyframes in view only and over those out of view, and the sudden jumps
(pipeline.outputs.evaluate); and the koopman run's activity labels against the truth's. In view: all 7
true joints project inside the depth image in front of the camera (rig), or the keyframe lies outside the
fault's stretch (occluded).

Usage: .venv/bin/python benchmarks/bench_out_of_view.py [--resolution half] [--participant 2] [--seed 0]
       [--occlusion-s 10] [--cases rig occluded clean] [--keep DIR] [--json FILE]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
from bench_faults import RESOLUTIONS, camera_overrides, fault_stretch, noise_model_file, work_folder

from pipeline.compare import METHODS, method_estimates
from pipeline.core.config import load_config
from pipeline.core.records import ACTIVITIES
from pipeline.core.recording import load_recording
from pipeline.faults import inject_fault
from pipeline.outputs.evaluate import samples, scores, truth_at
from pipeline.simulator.recorder import simulate_recording

ROOT = Path(__file__).resolve().parents[1]
RIG = ROOT / "configs" / "rig_tug_out_of_view.yaml"
NEAREST_M = 0.3
"""A joint nearer than this to the camera plane is not seen (the D435's minimum depth)."""


def in_view(recording, t_s: np.ndarray) -> np.ndarray:
    """(K,) whether every true joint at t_s projects inside the depth image, in front of the camera."""
    K, pose = recording.meta.depth_intrinsics, recording.meta.camera_pose
    p = pose.to_camera(truth_at(recording.truth.joints, t_s))
    uv = K.project(np.where(p[..., 2:] > NEAREST_M, p, 1.0))
    inside = ((p[..., 2] > NEAREST_M) & (uv[..., 0] >= 0) & (uv[..., 0] < K.width_px)
              & (uv[..., 1] >= 0) & (uv[..., 1] < K.height_px))
    return inside.all(axis=-1)


def _stats_cm(form_m: np.ndarray) -> dict:
    values = form_m[np.isfinite(form_m)]
    if not len(values):
        return {"n": 0}
    return {"n": int(len(values)), "median_cm": round(100 * float(np.median(values)), 2),
            "p95_cm": round(100 * float(np.percentile(values, 95)), 2)}


def score_case(recording_dir: Path, compare_dir: Path, stretch: tuple[float, float] | None) -> dict:
    """Per method: form error over all / in view / out of view keyframes, jumps."""
    recording = load_recording(recording_dir)
    rows = {}
    for method, (t, joints) in method_estimates(compare_dir).items():
        sample = samples(t, joints, recording.truth.joints, recording.meta.camera_pose)
        seen = in_view(recording, t) if stretch is None else (t < stretch[0]) | (t >= stretch[1])
        whole = scores([sample])
        rows[method] = {"all": _stats_cm(sample.form_m), "in_view": _stats_cm(sample.form_m[seen]),
                        "out_of_view": _stats_cm(sample.form_m[~seen]), "jumps": whole["jumps"],
                        "out_of_view_s": round(float(np.sum(~seen) * np.median(np.diff(t))), 2)}
    rows["koopman"]["activity_accuracy"] = round(activity_accuracy(compare_dir / "koopman", recording), 4)
    return rows


def activity_accuracy(run: Path, recording) -> float:
    """Frame accuracy of a run's joints.csv activity column against the truth's labels at its times."""
    table = np.genfromtxt(run / "joints.csv", delimiter=",", names=True, dtype=None, encoding="utf-8")
    truth = recording.truth.joints
    nearest = np.clip(np.searchsorted(truth.t_s, table["t_s"]), 0, len(truth.t_s) - 1)
    labels = np.array([ACTIVITIES[a] for a in truth.activity[nearest]])
    return float(np.mean(table["activity"] == labels))


def compare(recording: Path, out: Path, noise: Path | None, sets: tuple[str, ...] = ()) -> None:
    """`koopgait compare` through the command line (all four methods from one perception), with `sets`
    (KEY=VALUE config overrides)."""
    if (out / "compare.json").is_file():
        return
    command = [sys.executable, "-m", "pipeline.cli", "compare", str(recording), "--out", str(out)]
    if noise is not None:
        command += ["--set", f"perception.depth.noise_model={noise}"]
    for item in sets:
        command += ["--set", item]
    done = subprocess.run(command, cwd=ROOT, capture_output=True, text=True)
    if done.returncode != 0:
        raise SystemExit(f"bench: compare of {recording} failed: {done.stderr.strip()}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--resolution", choices=tuple(RESOLUTIONS), default="half")
    parser.add_argument("--participant", type=int, default=2)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--occlusion-s", type=float, default=10.0, help="length of the occluded stretch")
    parser.add_argument("--cases", nargs="+", choices=("rig", "occluded", "clean"),
                        default=["rig", "occluded", "clean"])
    parser.add_argument("--keep", type=Path, help="keep recordings and outputs here (a rerun reuses them)")
    parser.add_argument("--json", type=Path)
    args = parser.parse_args()

    factor = RESOLUTIONS[args.resolution]
    work = work_folder(args.keep, "out-of-view")
    noise = noise_model_file(factor, work)
    simulator = load_config(None, camera_overrides(factor)).simulator
    result = {"benchmark": "out_of_view", "resolution": args.resolution, "participant": args.participant,
              "seed": args.seed, "work": str(work), "cases": {}}
    for case in args.cases:
        recording = work / f"tug-p{args.participant}-{case}"
        stretch = None
        if case == "rig" and not (recording / "recording.yaml").is_file():
            simulate_recording(recording, "tug", args.participant, args.seed, simulator, rig=RIG)
        clean = work / f"tug-p{args.participant}-clean"
        if case in ("occluded", "clean") and not (clean / "recording.yaml").is_file():
            simulate_recording(clean, "tug", args.participant, args.seed, simulator)
        if case == "occluded":
            if not (recording / "recording.yaml").is_file():
                inject_fault(clean, recording, "occlusion", args.seed, amount=args.occlusion_s)
            stretch = fault_stretch(recording)
        compare(recording, work / f"compare-{case}", noise)
        rows = score_case(recording, work / f"compare-{case}", stretch)
        result["cases"][case] = {"stretch_s": stretch, "methods": rows}
        print(f"\n{case}: out of view {rows[METHODS[0]]['out_of_view_s']:.1f} s"
              + (f" (stretch {stretch[0]:.2f}-{stretch[1]:.2f} s)" if stretch else ""))
        print(f"{'method':<9} {'all median/p95 cm':>18} {'in view':>14} {'out of view':>14} {'jumps':>6}")
        for method, row in rows.items():
            cells = [f"{row[k].get('median_cm', float('nan')):.1f}/{row[k].get('p95_cm', float('nan')):.1f}"
                     for k in ("all", "in_view", "out_of_view")]
            print(f"{method:<9} {cells[0]:>18} {cells[1]:>14} {cells[2]:>14} {row['jumps']:>6}", flush=True)
        print(f"koopman activities {100 * rows['koopman']['activity_accuracy']:.1f}% right")
    if args.json:
        args.json.write_text(json.dumps(result, indent=2) + "\n")


if __name__ == "__main__":
    main()
