"""ST-GCN activity classifier: accuracy on held-out participants and on the paper's random split, the
IMU-only baseline, the confusion matrices, inference and training time.

Usage: .venv/bin/python benchmarks/bench_stgcn.py [--config configs/train/default.yaml] [--skip-random]
       [--skip-imu] [--random-test 20000] [--shipped] [--json FILE]
       --shipped: score the shipped learning/models/stgcn.npz (steps 2 and 5 only, no training).

1. Trains the skeleton ST-GCN with the config (timed, as `train_stgcn` records it) and says whether the
   result is byte-identical to the shipped learning/models/stgcn.npz + .pt.
2. Participant split: every held-out participant's sequences classified online from their first
   keyframe (per-frame accuracy, confusion); again with every sequence turned 22.5 deg about the vertical
   (half way between two augmentation angles). Also counts the "onset frames": keyframes after a start of
   motion from rest (sit -> stand up, stand -> sit down, stand -> walk) whose centred pose has not yet
   moved 1 mm from the last frame at rest; no online classifier can label those right.
3. The paper's random split: the training participants' (window, rotation) samples split 70/30 at random,
   stratified by class; a second model is trained on the 70 % and scored on (at most --random-test of)
   the 30 %. Windows of the same recording, one keyframe apart, fall on both sides: this is the number
   the paper reports (99.97 %), not a test on new people.
4. IMU-only baseline (the paper: 92 %), trained with the same config on the simulated leg IMUs and scored
   on the held-out participants.
5. Inference: `classify` on 600 keyframes (one pass over all windows; numpy, BLAS at its own thread
   count), median of 5.
Target (issue 4): >= 99 % per-frame accuracy on held-out participants; classify(600 keyframes) <= 1 s.
"""

from __future__ import annotations

import argparse
import json
import platform
import tempfile
import time
from pathlib import Path

import numpy as np

from learning.datasets import KeyframeSequence, rotate_about_vertical, rotation_angles
from learning.stgcn import (ActivityClassifierModel, classifier_report, fit_activity_classifier, format_confusion,
                            joint_window_set)
from learning.train import STGCN_MODEL, evaluate_imu_baseline, one_blas_thread, stgcn_config_hash
from pipeline.core.config import load_config
from pipeline.core.records import ACTIVITIES
from pipeline.training_data import imu_cases, simulated_keyframes, train_model

DEFAULT_CONFIG = Path(__file__).resolve().parent.parent / "configs" / "train" / "default.yaml"
ONSETS = (("sitting", "standing_up"), ("standing", "sitting_down"), ("standing", "walking"))


def _plain(value):
    """numpy scalars for json.dumps."""
    if isinstance(value, np.generic):
        return value.item()
    raise TypeError(f"{type(value).__name__} is not JSON serialisable")


def _report(report) -> dict:
    return {"accuracy": round(report.accuracy, 5), "frames": report.frames, "confusion": report.confusion.tolist()}


def _held_out(model: ActivityClassifierModel, sequences, angle_rad: float = 0.0) -> tuple:
    truth, predicted = [], []
    for seq in sequences:
        joints = rotate_about_vertical(seq.joints_world_m, angle_rad) if angle_rad else seq.joints_world_m
        truth.append(np.where(seq.valid, seq.activity, -1))
        predicted.append(model.classify(joints, seq.t_s))
    return classifier_report(np.concatenate(truth), np.concatenate(predicted)), predicted


def _onset_frames(sequences, threshold_m: float = 1e-3) -> int:
    """Keyframes after a start from rest whose right-foot-centred pose is within threshold of the rest pose."""
    codes = {(ACTIVITIES.index(a), ACTIVITIES.index(b)) for a, b in ONSETS}
    count = 0
    for seq in sequences:
        a = seq.activity
        centred = seq.joints_world_m - seq.joints_world_m[:, 3:4]
        for k in np.flatnonzero(a[1:] != a[:-1]) + 1:
            if (int(a[k - 1]), int(a[k])) not in codes:
                continue
            end = k
            while end < len(a) and a[end] == a[k] and np.abs(centred[end] - centred[k - 1]).max() < threshold_m:
                end += 1
            count += int(end - k)
    return count


def _lag_histogram(sequences, predicted) -> dict:
    """Errors by keyframes since the last label change (0 = the first keyframe of the new label)."""
    hist: dict[str, int] = {}
    for seq, codes in zip(sequences, predicted):
        a = seq.activity
        changes = np.flatnonzero(a[1:] != a[:-1]) + 1
        for k in np.flatnonzero((codes != a) & (a >= 0)):
            since = k - changes[changes <= k].max() if np.any(changes <= k) else k
            until = changes[changes > k].min() - k if np.any(changes > k) else len(a) - k
            key = f"after {min(since, 10)}" if since <= until else f"before {min(until, 10)}"
            hist[key] = hist.get(key, 0) + 1
    return dict(sorted(hist.items(), key=lambda kv: (kv[0].split()[0], int(kv[0].split()[1]))))


def _random_split(config, test_cap: int, seed: int = 0) -> dict:
    """The paper's protocol: stratified 70/30 split of the augmented (window, rotation) samples."""
    c = config.learning.stgcn
    rate = config.learning.data.keyframe_rate_hz
    data = joint_window_set(simulated_keyframes(config), rate, c.window, c.lookahead)
    angles = rotation_angles(c.rotations, c.rotation_step_deg)
    samples = np.stack(np.meshgrid(np.arange(len(data)), np.arange(len(angles)), indexing="ij"), -1).reshape(-1, 2)
    rng = np.random.default_rng(seed)
    train, test = [], []
    for code in range(len(ACTIVITIES)):
        mine = rng.permutation(np.flatnonzero(data.labels[samples[:, 0]] == code))
        cut = int(round(0.7 * len(mine)))
        train.append(mine[:cut])
        test.append(mine[cut:])
    train_idx, test_idx = np.concatenate(train), np.concatenate(test)
    start = time.perf_counter()
    with one_blas_thread():
        model = fit_activity_classifier(data, c, rate, stgcn_config_hash(config), samples[train_idx])
    seconds = time.perf_counter() - start
    if len(test_idx) > test_cap:
        test_idx = rng.choice(test_idx, test_cap, replace=False)
    index, angle = samples[test_idx].T
    predicted = model.predict_windows(data.windows[index], angles[angle])
    report = classifier_report(data.labels[index], predicted)
    return {"train_samples": int(len(train_idx)), "test_samples_scored": int(len(test_idx)),
            "training_s": round(seconds, 1), **_report(report)}


def _inference_time(model: ActivityClassifierModel, sequence: KeyframeSequence, repeat: int = 5) -> list[float]:
    joints, t = sequence.joints_world_m[:600], sequence.t_s[:600]
    times = []
    model.classify(joints, t)  # warm-up
    for _ in range(repeat):
        start = time.perf_counter()
        model.classify(joints, t)
        times.append(time.perf_counter() - start)
    return times


def _train(config, skip_imu: bool):
    """Train the skeleton ST-GCN (and the IMU-only baseline, scored); whether it reproduces the shipped bytes."""
    with tempfile.TemporaryDirectory() as tmp:
        run = train_model("stgcn", config, Path(tmp) / "stgcn.npz")
        shipped = STGCN_MODEL.with_suffix(".pt")
        reproduced = (STGCN_MODEL.is_file() and shipped.is_file() and STGCN_MODEL.read_bytes() == run.path.read_bytes()
                      and shipped.read_bytes() == run.path.with_suffix(".pt").read_bytes())
        model = ActivityClassifierModel.load(run.path)
        imu = None
        if not skip_imu:
            imu_run = train_model("stgcn-imu", config, Path(tmp) / "stgcn_imu.npz")
            start = time.perf_counter()
            imu_report = evaluate_imu_baseline(imu_run.path, imu_cases(config, held_out=True))
            imu = {"training_s": round(imu_run.seconds, 1), "evaluation_s": round(time.perf_counter() - start, 1),
                   **_report(imu_report)}
    return run, reproduced, model, imu


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", type=Path, default=DEFAULT_CONFIG)
    parser.add_argument("--skip-random", action="store_true", help="skip the paper's random split (a second training)")
    parser.add_argument("--skip-imu", action="store_true", help="skip the IMU-only baseline")
    parser.add_argument("--random-test", type=int, default=20000, help="random-split test samples scored at most")
    parser.add_argument("--shipped", action="store_true",
                        help="score the shipped model: no training, no random split, no IMU baseline")
    parser.add_argument("--json", type=Path)
    args = parser.parse_args()
    config = load_config(args.config)
    c = config.learning.stgcn
    run = reproduced = imu = None
    if args.shipped:
        model, args.skip_random = ActivityClassifierModel.load(STGCN_MODEL), True
    else:
        run, reproduced, model, imu = _train(config, args.skip_imu)

    held = tuple(simulated_keyframes(config, held_out=True))
    start = time.perf_counter()
    report, predicted = _held_out(model, held)
    rotated, _ = _held_out(model, held, np.deg2rad(22.5))
    evaluation_s = time.perf_counter() - start
    onset = _onset_frames(held)
    longest = max(held, key=len)
    inference = _inference_time(model, longest)

    result = {
        "benchmark": "ST-GCN activity classifier",
        "config": str(args.config),
        "train_participants": list(config.learning.data.train_participants),
        "held_out_participants": list(config.learning.data.held_out_participants),
        "model": str(STGCN_MODEL) if run is None else "trained by this run",
        "training_windows": None if run is None else run.counts["windows"],
        "samples_drawn": None if run is None else run.counts["samples_drawn"],
        "training_s": None if run is None else round(run.seconds, 1),
        "training_threads": c.threads,
        "shipped_artifact_reproduced": None if run is None else bool(reproduced),
        "participant_split": {**_report(report),
                              "errors_by_keyframes_from_a_label_change": _lag_histogram(held, predicted),
                              "onset_frames_within_1mm_of_rest": onset,
                              "accuracy_if_only_those_were_wrong": round(1 - onset / report.frames, 5),
                              "evaluation_s": round(evaluation_s, 1)},
        "participant_split_rotated_22_5_deg": _report(rotated),
        "random_split_paper": None if args.skip_random else _random_split(config, args.random_test),
        "imu_baseline": imu,
        "inference_600_keyframes_s": [round(t, 3) for t in inference],
        "inference_median_s": round(float(np.median(inference)), 3),
        "targets": {"held_out_accuracy_ge_99": bool(report.accuracy >= 0.99),
                    "inference_600_le_1s": bool(np.median(inference) <= 1.0)},
        "machine": f"{platform.machine()}, {platform.processor() or 'cpu'}, python {platform.python_version()}",
    }
    print("held-out participants:\n" + format_confusion(report.confusion))
    if imu is not None:
        print("\nIMU-only baseline, held-out participants:\n" + format_confusion(np.array(imu["confusion"])))
    text = json.dumps(result, indent=2, default=_plain)
    print(text)
    if args.json:
        args.json.write_text(text + "\n")


if __name__ == "__main__":
    main()
