"""Left/right leg swap repair: share of injected swaps repaired, and false repairs, on simulated keypoints.

Usage: .venv/bin/python benchmarks/bench_swap_repair.py [--participants 1 2 ...] [--swap-probability P]
       [--json FILE] [--recording DIR ...]

Simulates the keypoints of each clinical test (motion -> OpenPose BODY_25 detections, no depth rendering)
for every participant with the simulator's swap_probability raised, plus a 10MWT seen from the side
('10mwt-side', camera 4.5 m beside the walkway) where the legs genuinely cross in the image at every step.
With --recording it scores simulated recording folders instead (keypoints/*.json and
truth/keypoint_errors.csv, as written by `koopgait simulate`).

A swap counts only in frames where at least one leg keypoint was reported (the simulator also marks
swaps in frames where the person is out of view). Target (issue 3): >= 95% of swap frames repaired,
< 1% false repairs among the other frames. Broken down by the person's distance from the camera and
by how far the swap moves the legs (RMS right-minus-left leg vector over the pixel noise): a swap that
moves the legs by less than the noise cannot be told from it.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import platform
import time
from pathlib import Path

import numpy as np

from perception.keypoints import LEGS, track_keypoints
from pipeline.config import load_config
from pipeline.simulator import DENSE_RATE_HZ
from pipeline.simulator.body import look_at_pose
from pipeline.simulator.clinical import simulate_motion
from pipeline.simulator.depth_camera import depth_intrinsics
from pipeline.simulator.keypoints import simulate_keypoints
from pipeline.simulator.motion import draw_participant
from pipeline.skeleton import BODY25, SIDES

TESTS = ("10mwt", "tug", "5xsts", "free", "10mwt-side")
SIDE_CAMERA = look_at_pose(np.array([7.5, -4.5, 1.0]), yaw_rad=np.pi / 2, pitch_deg=0.0)
DISTANCE_BINS_M = (0.0, 4.0, 8.0, 11.0, np.inf)
SEPARATION_BINS = (0.0, 1.5, 3.0, np.inf)


def _counts(swapped: np.ndarray, repaired: np.ndarray) -> dict:
    return {"swap_frames": int(swapped.sum()), "repaired": int((swapped & repaired).sum()),
            "other_frames": int((~swapped).sum()), "false_repairs": int((repaired & ~swapped).sum())}


def _rates(c: dict) -> dict:
    return {**c, "repaired_fraction": round(c["repaired"] / max(c["swap_frames"], 1), 4),
            "false_fraction": round(c["false_repairs"] / max(c["other_frames"], 1), 5)}


def _add(total: dict, c: dict) -> None:
    for key, value in c.items():
        total[key] = total.get(key, 0) + value


def _binned(values: np.ndarray, edges, swapped, repaired, label: str) -> dict:
    out = {}
    for lo, hi in zip(edges[:-1], edges[1:], strict=True):
        inside = (values >= lo) & (values < hi)
        out[f"{label} {lo:g}-{hi:g}"] = _counts(swapped[inside], repaired[inside])
    return out


def simulated(participants, swap_probability: float, stage, sim_config) -> tuple[list, dict, float, int]:
    keypoint_config = dataclasses.replace(sim_config.keypoints, swap_probability=swap_probability)
    exact = dataclasses.replace(keypoint_config, pixel_noise_near_px=0.0, pixel_noise_far_px=0.0,
                                miss_probability=0.0, joint_offset_m=0.0, swap_probability=0.0)
    intrinsics = depth_intrinsics(sim_config.camera)
    step = int(round(DENSE_RATE_HZ / sim_config.camera.rate_hz))
    rows, bins, seconds, frames_done = [], {}, 0.0, 0
    for test in TESTS:
        for number in participants:
            motion = simulate_motion(test.split("-")[0], draw_participant(number, sim_config.gait),
                                     sim_config.camera, np.random.default_rng([number, 1]))
            pose = SIDE_CAMERA if test.endswith("side") else motion.camera_pose
            frames = motion.body.every(step)
            draws = [np.random.default_rng([number, 2]) for _ in range(2)]  # common random numbers
            sim = simulate_keypoints(frames.joints_world_m, intrinsics, pose, keypoint_config, draws[0])
            clean = simulate_keypoints(frames.joints_world_m, intrinsics, pose, exact, draws[1])
            start = time.perf_counter()
            track = track_keypoints(frames.t_s, sim.people, stage)
            seconds += time.perf_counter() - start
            frames_done += sim.n_frames
            swapped = sim.swapped & (~sim.missed[:, LEGS]).any(axis=1)
            counts = _counts(swapped, track.repaired)
            rows.append({"test": test, "participant": number, "frames": sim.n_frames, **_rates(counts)})

            distance = pose.to_camera(frames.joints_world_m)[:, 0, 2]
            uv = np.stack([p[0, :, :2] if len(p) else np.full((25, 2), np.nan) for p in clean.people])
            uv = uv[:, list(BODY25)]
            d = uv[:, list(SIDES["r"])] - uv[:, list(SIDES["l"])]
            separation = np.sqrt(np.nanmean(np.sum(d**2, axis=-1), axis=1)) / sim.pixel_sigma_px
            for key, c in {**_binned(distance, DISTANCE_BINS_M, swapped, track.repaired, "distance_m"),
                           **_binned(np.nan_to_num(separation), SEPARATION_BINS, swapped, track.repaired,
                                     "separation_sigma")}.items():
                _add(bins.setdefault(key, {}), c)
    return rows, bins, seconds, frames_done


def recordings(paths, stage) -> tuple[list, dict, float, int]:
    from pipeline.recording import (
        FRAMES_FILE,
        KEYPOINTS_DIR,
        keypoints_json_name,
        read_frames_csv,
        read_openpose_json,
    )

    rows, seconds, frames_done = [], 0.0, 0
    for path in map(Path, paths):
        index, t_s = read_frames_csv(path / FRAMES_FILE)
        people = [read_openpose_json(path / KEYPOINTS_DIR / keypoints_json_name(int(i))) for i in index]
        errors = np.genfromtxt(path / "truth" / "keypoint_errors.csv", delimiter=",", names=True)
        missed = np.stack([errors[f"{j}_missed"] for j in ("r_hip", "r_knee", "r_foot", "l_hip", "l_knee",
                                                          "l_foot")], axis=1).astype(bool)
        start = time.perf_counter()
        track = track_keypoints(t_s, people, stage)
        seconds += time.perf_counter() - start
        frames_done += len(t_s)
        swapped = errors["swapped"].astype(bool) & (~missed).any(axis=1)
        rows.append({"recording": str(path), "frames": len(t_s), **_rates(_counts(swapped, track.repaired))})
    return rows, {}, seconds, frames_done


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--participants", type=int, nargs="+", default=list(range(1, 9)))
    parser.add_argument("--swap-probability", type=float, default=0.02)
    parser.add_argument("--recording", nargs="+", type=Path, help="score recording folders instead")
    parser.add_argument("--json", type=Path)
    args = parser.parse_args()
    config = load_config()
    stage = config.perception.keypoints
    if args.recording:
        rows, bins, seconds, n = recordings(args.recording, stage)
    else:
        rows, bins, seconds, n = simulated(args.participants, args.swap_probability, stage, config.simulator)
    total: dict = {}
    for row in rows:
        _add(total, {k: row[k] for k in ("swap_frames", "repaired", "other_frames", "false_repairs")})
    per_test: dict = {}
    for row in rows:
        if "test" in row:
            _add(per_test.setdefault(row["test"], {}),
                 {k: row[k] for k in ("swap_frames", "repaired", "other_frames", "false_repairs")})
    result = {
        "benchmark": "swap repair", "swap_probability": None if args.recording else args.swap_probability,
        "participants": None if args.recording else args.participants,
        "total": _rates(total), "targets": {"repaired_fraction": ">= 0.95", "false_fraction": "< 0.01"},
        "per_test": {k: _rates(v) for k, v in per_test.items()},
        "bins": {k: _rates(v) for k, v in bins.items()},
        "ms_per_frame": round(1000.0 * seconds / max(n, 1), 3),
        "recordings": rows,
        "machine": f"{platform.machine()}, {platform.processor() or 'cpu'}, python {platform.python_version()}",
    }
    text = json.dumps(result, indent=2)
    print(text)
    if args.json:
        args.json.write_text(text)


if __name__ == "__main__":
    main()
