"""Real motion: the learned priors and the tracking on the real test subjects of data/motion (splits.yaml).

Never trained on: the test split's subjects are in no training set of the shipped models (configs/train/
default.yaml trains on the simulator plus the train split). Per real test trial:

    prediction  one-step, 5- and 15-step mean joint error (cm) per activity of the shipped Koopman prior
                (body form), of the paper's form trained on the same data (learning.koopman.form=paper),
                of constant velocity and of constant position; the ST-GCN's frame accuracy against the
                trial's activity labels; the same on the simulator's held-out participants
    tracking    the trial replayed through the simulated rig (`koopgait simulate --motion`), then every
                method of `koopgait compare`: form error median / p95 (cm), jumps; the activity labels
                of the koopman run's joints.csv against the trial's own (frame accuracy); and how far the
                koopman run's IMU mountings lie from the ones the simulator drew (deg)

Usage: .venv/bin/python benchmarks/bench_real_motion.py [--resolution half] [--parts prediction tracking]
       [--keep DIR] [--json FILE] [--set KEY=VALUE ...]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import yaml
from bench_faults import RESOLUTIONS, camera_overrides, noise_model_file, work_folder
from bench_out_of_view import _stats_cm, activity_accuracy, compare

from fusion.kinematics import so3_log
from learning.koopman import evaluate_koopman, load_koopman
from learning.train import KOOPMAN_MODEL, STGCN_MODEL, evaluate_stgcn
from pipeline.compare import method_estimates
from pipeline.core.config import load_config
from pipeline.core.recording import load_recording, read_motion_csv
from pipeline.core.stages import load_stage
from pipeline.outputs.evaluate import samples, scores
from pipeline.simulator.recorder import simulate_recording
from pipeline.training_data import motion_sequence, simulated_keyframes, train_model

ROOT = Path(__file__).resolve().parents[1]
MOTION = ROOT / "data" / "motion"
TRAIN_CONFIG = ROOT / "configs" / "train" / "default.yaml"
HORIZONS = (1, 5, 15)


def test_trials() -> list[Path]:
    return [MOTION / name for name in yaml.safe_load((MOTION / "splits.yaml").read_text())["test"]]


def prediction(trials: list[Path], work: Path) -> dict:
    """Per trial and activity, and on the simulator's held-out participants: Koopman (body, paper), constant
    velocity, constant position at HORIZONS; the ST-GCN's frame accuracy."""
    config = load_config(TRAIN_CONFIG, ["learning.koopman.form=paper"])
    paper = load_koopman(train_model("koopman", config, work / "paper_koopman.npz").path)
    body = load_koopman(KOOPMAN_MODEL)
    groups = [(path.stem, [motion_sequence(path, labelled=True)]) for path in trials]
    held = config.learning.data.held_out_participants
    groups.append((f"simulator, held-out participants {held[0]}-{held[1]}",
                   list(simulated_keyframes(config, held_out=True))))
    result = {}
    for name, sequences in groups:
        rows = {}
        for form, prior in (("body", body), ("paper", paper)):
            for r in evaluate_koopman(prior, sequences, HORIZONS).rows:
                row = rows.setdefault(f"{r.activity} {r.horizon}", {"activity": r.activity, "steps": r.horizon,
                                                                    "windows": r.windows})
                row[form] = round(r.koopman_cm, 2)
                row["constant_velocity"] = round(r.constant_velocity_cm, 2)
                row["constant_position"] = round(r.constant_position_cm, 2)
        report = evaluate_stgcn(STGCN_MODEL, sequences)
        result[name] = {"rows": list(rows.values()), "stgcn_accuracy": round(report.accuracy, 4),
                        "stgcn_frames": int(report.frames)}
    return result


def tracking(trials: list[Path], work: Path, factor: int, sets: tuple[str, ...] = ()) -> dict:
    """Per trial: every method's form error through the simulated rig, and the koopman run's activities;
    `sets` (KEY=VALUE) go to `koopgait compare`."""
    noise = noise_model_file(factor, work)
    simulator = load_config(None, camera_overrides(factor)).simulator
    result = {}
    for path in trials:
        recording_dir = work / f"rec-{path.stem}"
        if not (recording_dir / "recording.yaml").is_file():
            simulate_recording(recording_dir, "free", 1, 0, simulator, motion_csv=path)
        compare_dir = work / f"compare-{path.stem}"
        compare(recording_dir, compare_dir, noise, sets)
        recording = load_recording(recording_dir)
        methods = {}
        for method, (t, joints) in method_estimates(compare_dir).items():
            sample = samples(t, joints, recording.truth.joints, recording.meta.camera_pose)
            methods[method] = {**_stats_cm(sample.form_m), "jumps": scores([sample])["jumps"]}
        labelled = bool(np.any(read_motion_csv(path).activity >= 0))
        result[path.stem] = {"methods": methods, "activity_accuracy":
                             round(activity_accuracy(compare_dir / "koopman", recording), 4) if labelled else None,
                             "mounting_error_deg": mounting_errors_deg(compare_dir / "koopman", recording_dir)}
    return result


def mounting_errors_deg(run_dir: Path, recording_dir: Path) -> dict[str, float]:
    """Per IMU, the angle (deg) between the graph's sensor-to-link rotation and the one the simulator drew."""
    drawn = yaml.safe_load((recording_dir / "truth" / "imu.yaml").read_text())["sensors"]
    used = load_stage(run_dir, "graph").header["imus"]
    return {sensor: round(float(np.degrees(np.linalg.norm(so3_log(
        np.asarray(cal["R_link_sensor"]) @ np.asarray(drawn[sensor]["R_link_sensor"]).T)))), 1)
        for sensor, cal in used.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--resolution", choices=tuple(RESOLUTIONS), default="half")
    parser.add_argument("--parts", nargs="+", choices=("prediction", "tracking"), default=["prediction", "tracking"])
    parser.add_argument("--keep", type=Path, help="keep recordings and outputs here (a rerun reuses them)")
    parser.add_argument("--json", type=Path)
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="a config override for the tracking runs (repeatable)")
    args = parser.parse_args()

    work = work_folder(args.keep, "real-motion")
    trials = test_trials()
    result = {"benchmark": "real_motion", "resolution": args.resolution, "trials": [p.stem for p in trials]}
    if "prediction" in args.parts:
        result["prediction"] = prediction(trials, work)
        for trial, entry in result["prediction"].items():
            print(f"\n{trial}: ST-GCN accuracy {entry['stgcn_accuracy']:.1%} of {entry['stgcn_frames']} frames")
            print(f"{'activity':<13} {'steps':>5} {'body':>7} {'paper':>7} {'c.vel':>7} {'c.pos':>7}  (cm)")
            for r in entry["rows"]:
                print(f"{r['activity']:<13} {r['steps']:>5} {r['body']:>7.2f} {r['paper']:>7.2f} "
                      f"{r['constant_velocity']:>7.2f} {r['constant_position']:>7.2f}")
    if "tracking" in args.parts:
        result["tracking"] = tracking(trials, work, RESOLUTIONS[args.resolution], tuple(args.set))
        for trial, entry in result["tracking"].items():
            accuracy = entry["activity_accuracy"]
            mounting = ", ".join(f"{k} {v:.1f}" for k, v in entry["mounting_error_deg"].items())
            print(f"\n{trial}: koopman activities {'-' if accuracy is None else f'{accuracy:.1%}'} right; "
                  f"IMU mountings off by (deg) {mounting}")
            for method, row in entry["methods"].items():
                print(f"{method:<9} form error {row.get('median_cm', float('nan')):5.1f} / "
                      f"{row.get('p95_cm', float('nan')):5.1f} cm, jumps {row['jumps']}", flush=True)
    if args.json:
        args.json.write_text(json.dumps(result, indent=2) + "\n")


if __name__ == "__main__":
    main()
