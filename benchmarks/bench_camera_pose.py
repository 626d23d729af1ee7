"""Camera pose measured from the scene: simulated 10MWTs at 10 camera placements, run with the true pose and
with camera_to_world removed from recording.yaml (the perception stage measures it: perception/camera_pose.py).

Per placement (simulator.camera.height_m / pitch_deg): the measured height and tilt (the angle between the
measured and the true up, in the camera frame) against the truth; the skeleton form error median of both
runs (the measured run's skeleton taken to the truth's world frame through the camera frame, since its
world's yaw and origin are its own); the 10MWT gait speed of both runs against the truth's (a run without
one: None, and the targets are not met). Targets: height within 2 cm, tilt within 1 deg, form error within
10% of the true pose's run, gait speed of both runs within 0.02 m/s of the truth. A run that fails is
reported with its error line (and tried again by a rerun with the same --keep).

Usage: .venv/bin/python benchmarks/bench_camera_pose.py [--resolution quarter] [--placements 10]
       [--start 0]
       [--participant 1] [--seed 0] [--method koopman] [--keep DIR] [--json FILE]
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import yaml
from bench_faults import RESOLUTIONS, camera_overrides, noise_model_file, work_folder

from perception.camera_pose import floor_disagreement, pose_angles
from pipeline.compare import METHODS
from pipeline.core.config import load_config
from pipeline.core.recording import load_recording
from pipeline.core.stages import load_stage
from pipeline.outputs.evaluate import samples, scores
from pipeline.outputs.outcomes import truth_outcomes
from pipeline.run import load_perception
from pipeline.simulator.recorder import simulate_recording

ROOT = Path(__file__).resolve().parents[1]
HEIGHTS_M = (0.6, 0.7, 0.8, 0.9, 1.0, 1.1, 1.2, 1.3, 1.4, 1.5)
PITCHES_DEG = (-10.0, 5.0, 15.0, 0.0, 10.0, -5.0, 12.5, -7.5, 2.5, 7.5)
"""The placements: HEIGHTS_M[i] with PITCHES_DEG[i]."""
TARGETS = {"height_cm": 2.0, "tilt_deg": 1.0, "form_ratio": 1.1, "speed_m_s": 0.02}
FLOOR_STRIDE_FULL = 4
"""The floor's pixel stride at full resolution (configs/default.yaml); a smaller image keeps the same points
per area with floor_stride = FLOOR_STRIDE_FULL / factor."""


def run(recording: Path, out: Path, overrides: list[str], method: str) -> str | None:
    """`koopgait run` in a child process; None, or the line it failed with (a placement's failure is a result)."""
    command = [sys.executable, "-m", "pipeline.cli", "run", str(recording), "--out", str(out), "--method", method]
    for item in overrides:
        command += ["--set", item]
    done = subprocess.run(command, cwd=ROOT, capture_output=True, text=True)
    return None if done.returncode == 0 else (done.stderr.strip().splitlines() or ["?"])[-1]


def form_median_cm(out: Path, recording, to_truth_world) -> float:
    graph = load_stage(out, "graph")
    joints = to_truth_world(np.asarray(graph.arrays["joints_m"], float))
    return round(100 * scores([samples(graph.arrays["t_s"], joints, recording.truth.joints,
                                       recording.meta.camera_pose)])["form_error_m"]["median"], 2)


def gait_speed(out: Path) -> float | None:
    entry = json.loads((out / "outcomes.json").read_text()).get("gait_speed")
    return None if entry is None else float(entry["value"])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--resolution", choices=tuple(RESOLUTIONS), default="quarter")
    parser.add_argument("--placements", type=int, default=len(HEIGHTS_M), help="the first N placements")
    parser.add_argument("--start", type=int, default=0,
                        help="begin at this placement (0-based): a second process with the same --keep takes the rest")
    parser.add_argument("--participant", type=int, default=1)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--method", default="koopman", choices=METHODS)
    parser.add_argument("--keep", type=Path, help="keep recordings and outputs here (a rerun reuses them)")
    parser.add_argument("--json", type=Path)
    args = parser.parse_args()

    factor = RESOLUTIONS[args.resolution]
    work = work_folder(args.keep, "camera-pose")
    noise = noise_model_file(factor, work)
    overrides = [f"perception.depth.floor_stride={max(1, FLOOR_STRIDE_FULL // factor)}"]
    overrides += [] if noise is None else [f"perception.depth.noise_model={noise}"]
    rows = []
    for height_m, pitch_deg in list(zip(HEIGHTS_M, PITCHES_DEG))[args.start:args.placements]:
        name = f"h{height_m:.2f}-p{pitch_deg:+.1f}"
        given = work / name / "recording"
        if not (given / "recording.yaml").is_file():
            config = load_config(None, camera_overrides(factor) + [f"simulator.camera.height_m={height_m}",
                                                                   f"simulator.camera.pitch_deg={pitch_deg}"])
            simulate_recording(given, "10mwt", args.participant, args.seed, config.simulator, overwrite=True)
        posefree = work / name / "no-pose"
        if not (posefree / "recording.yaml").is_file():
            shutil.copytree(given, posefree, dirs_exist_ok=True)
            meta = yaml.safe_load((posefree / "recording.yaml").read_text())
            meta.pop("camera_to_world")
            (posefree / "recording.yaml").write_text(yaml.safe_dump(meta, sort_keys=False))
        failed = {}
        for run_name, folder in (("given", given), ("measured", posefree)):
            out = work / name / f"out-{run_name}"
            if not (out / "outcomes.json").is_file():
                failed[run_name] = run(folder, out, overrides, args.method)
        failed = {k: v for k, v in failed.items() if v is not None}
        recording = load_recording(given)
        true = recording.meta.camera_pose
        truth_speed = (truth_outcomes(recording, load_config(None).outputs) or {}).get("gait_speed", {}).get("value")
        row = {"placement": name, "height_m": height_m, "pitch_deg": pitch_deg, "failed": failed,
               "speed_truth_m_s": truth_speed, "measured_height_m": None, "measured_pitch_deg": None,
               "measured_roll_deg": None, "height_error_cm": None, "tilt_error_deg": None, "form_given_cm": None,
               "form_measured_cm": None, "speed_given_m_s": None, "speed_measured_m_s": None, "form_ratio": None}
        if "given" not in failed:
            row["form_given_cm"] = form_median_cm(work / name / "out-given", recording, lambda j: j)
            row["speed_given_m_s"] = gait_speed(work / name / "out-given")
        if "measured" not in failed:
            measured = load_perception(work / name / "out-measured").camera_pose
            tilt_deg, height_off_m = floor_disagreement(np.r_[measured.R_world_camera.T[:, 2],
                                                              measured.t_world_camera_m[2]], true)
            angles = pose_angles(measured)
            row.update({"measured_height_m": round(angles["height_m"], 4),
                        "measured_pitch_deg": round(angles["pitch_deg"], 3),
                        "measured_roll_deg": round(angles["roll_deg"], 3),
                        "height_error_cm": round(100 * height_off_m, 2), "tilt_error_deg": round(tilt_deg, 3),
                        "form_measured_cm": form_median_cm(work / name / "out-measured", recording,
                                                           lambda j, m=measured: true.to_world(m.to_camera(j))),
                        "speed_measured_m_s": gait_speed(work / name / "out-measured")})
        if not failed:
            row["form_ratio"] = round(row["form_measured_cm"] / row["form_given_cm"], 3)
        for run_name in ("given", "measured"):
            speed = row[f"speed_{run_name}_m_s"]
            row[f"speed_{run_name}_error_m_s"] = (None if truth_speed is None or speed is None
                                                  else round(speed - truth_speed, 4))
        rows.append(row)
        print(f"{name:<14} height {row['height_error_cm']} cm  tilt {row['tilt_error_deg']} deg  form "
              f"{row['form_given_cm']} -> {row['form_measured_cm']} cm (x{row['form_ratio']})  speed given "
              f"{row['speed_given_m_s']}, measured {row['speed_measured_m_s']}, truth {truth_speed} m/s"
              + "".join(f"\n    {k} run failed: {v}" for k, v in failed.items()), flush=True)

    def worst(*keys, absolute=True):
        values = [abs(r[k]) if absolute else r[k] for r in rows for k in keys if r[k] is not None]
        return max(values) if len(values) == len(rows) * len(keys) else None

    summary = {"max_height_error_cm": worst("height_error_cm"), "max_tilt_error_deg": worst("tilt_error_deg"),
               "max_form_ratio": worst("form_ratio", absolute=False),
               "max_speed_error_m_s": worst("speed_given_error_m_s", "speed_measured_error_m_s")}
    summary["meets_targets"] = bool(all(v is not None for v in summary.values())
                                    and summary["max_height_error_cm"] <= TARGETS["height_cm"]
                                    and summary["max_tilt_error_deg"] <= TARGETS["tilt_deg"]
                                    and summary["max_form_ratio"] <= TARGETS["form_ratio"]
                                    and summary["max_speed_error_m_s"] <= TARGETS["speed_m_s"])
    print(f"\nworst: height {summary['max_height_error_cm']} cm, tilt {summary['max_tilt_error_deg']} deg, form ratio "
          f"{summary['max_form_ratio']}, speed {summary['max_speed_error_m_s']} m/s; targets {TARGETS}: "
          f"{'met' if summary['meets_targets'] else 'NOT met'}")
    result = {"benchmark": "camera_pose", "resolution": args.resolution, "method": args.method,
              "participant": args.participant, "seed": args.seed, "targets": TARGETS, "rows": rows,
              "summary": summary, "work": str(work)}
    if args.json is not None:
        args.json.write_text(json.dumps(result, indent=2) + "\n")


if __name__ == "__main__":
    main()
