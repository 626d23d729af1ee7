"""Left/right leg swap repair: share of injected swaps repaired, and false repairs, on simulated keypoints.

Usage: .venv/bin/python benchmarks/bench_swap_repair.py [--participants 1 2 ...] [--swap-probability P]
       [--json FILE] [--recording DIR ...] [--depth]

Simulates the keypoints of each clinical test (motion -> OpenPose BODY_25 detections, no depth rendering)
for every participant with the simulator's swap_probability raised, plus a 10MWT seen from the side
('10mwt-side', camera 4.5 m beside the walkway) where the legs genuinely cross in the image at every step.
With --recording it scores simulated recording folders instead (keypoints/*.json and
truth/keypoint_errors.csv, as written by `koopgait simulate`).

A swap counts only in frames where at least one leg keypoint was reported (the simulator also marks
swaps in frames where the person is out of view). Target (issue 3): >= 95% of swap frames repaired,
< 1% false repairs among the other frames. Broken down by the person's distance from the camera and
by how far the swap moves the legs (RMS right-minus-left leg vector over the pixel noise, over the
joint pairs seen): a swap that moves the legs by less than the noise cannot be told from it.
With --depth it also renders the 10MWTs' depth frames and runs the depth stage at swap-free
detections, to measure how well the legs' depth difference is seen, by distance (information the
repair could use).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import platform
import time
import warnings
from pathlib import Path

import numpy as np

from perception.keypoints import LEGS, track_keypoints
from pipeline.core.config import load_config
from pipeline.simulator import DENSE_RATE_HZ
from pipeline.core.records import Recording, RecordingMeta
from pipeline.simulator.body import look_at_pose
from pipeline.simulator.clinical import simulate_motion
from pipeline.simulator.depth_camera import DepthRenderer, body_mesh, depth_intrinsics
from pipeline.simulator.keypoints import simulate_keypoints
from pipeline.simulator.motion import draw_participant
from pipeline.core.skeleton import BODY25, SIDES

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


class RenderedDepth:
    """A recording's depth frames rendered on demand (its `camera` source): frame i is the same whenever
    asked for, and no PNG is written."""

    def __init__(self, motion, frames, pose, shape, sim_config, seed: int):
        self.renderer = DepthRenderer(sim_config.camera, pose, motion.scene, seed)
        self.frames, self.shape = frames, shape
        self.source, self.depth_t_s, self.n_frames = Path("<rendered>"), frames.t_s, len(frames.t_s)
        self.intrinsics, self.color_intrinsics = self.renderer.intrinsics, None
        self.depth_scale_m, self.stores_counts = 0.001, True

    def depth_m(self, index: int) -> np.ndarray:
        mesh = body_mesh(self.shape, self.frames.joints_world_m[index], self.frames.toes_world_m[index])
        return self.renderer.render(mesh, frame_index=index).astype(np.float32) * np.float32(0.001)

    def color_rgb(self, index: int) -> None:
        return None


def depth_separation(participants, config) -> dict:
    """Whether depth at the keypoints tells the legs apart where the pixels cannot: per test, joint pair
    and distance bin, the measured right-minus-left depth difference against the true one (detections
    without swaps, through the depth stage on rendered frames)."""
    from perception.depth import estimate_joint_depth

    sim_config, step = config.simulator, int(round(DENSE_RATE_HZ / config.simulator.camera.rate_hz))
    pairs = list(zip(SIDES["r"], SIDES["l"], strict=True))
    columns: dict = {}
    for test in ("10mwt", "10mwt-side"):
        for number in participants:
            person = draw_participant(number, sim_config.gait)
            motion = simulate_motion("10mwt", person, sim_config.camera, np.random.default_rng([number, 1]))
            pose = SIDE_CAMERA if test.endswith("side") else motion.camera_pose
            frames = motion.body.every(step)
            camera = RenderedDepth(motion, frames, pose, person.shape, sim_config, seed=number)
            keypoints = simulate_keypoints(frames.joints_world_m, camera.intrinsics, pose, sim_config.keypoints,
                                           np.random.default_rng([number, 2]))
            track = track_keypoints(frames.t_s, keypoints.people, config.perception.keypoints)
            meta = RecordingMeta(id=f"{test}-P{number:03d}", test="10mwt", participant=f"P{number:03d}",
                                 depth_intrinsics=camera.intrinsics, camera_pose=pose, imus=())
            recording = Recording(path=camera.source, meta=meta, depth_t_s=frames.t_s, depth_files=(),
                                  keypoints=track.to_keypoints2d(), imu=(), camera=camera)
            depth = estimate_joint_depth(recording, config.perception.depth)
            truth = pose.to_camera(frames.joints_world_m)[..., 2]
            correct = ~(keypoints.swapped ^ track.repaired)
            for r, l in pairs:
                ok = depth.valid[:, r] & depth.valid[:, l] & correct
                c = columns.setdefault((test, r), {"distance": [], "true": [], "measured": [], "sigma": []})
                c["distance"].append(truth[ok, 0])
                c["true"].append(truth[ok, r] - truth[ok, l])
                c["measured"].append(depth.depth_m[ok, r] - depth.depth_m[ok, l])
                c["sigma"].append(np.hypot(depth.sigma_m[ok, r], depth.sigma_m[ok, l]))
    out = {}
    for (test, r), c in columns.items():
        distance, true, measured, sigma = (np.concatenate(c[k]) for k in ("distance", "true", "measured", "sigma"))
        for lo, hi in zip(DISTANCE_BINS_M[:-1], DISTANCE_BINS_M[1:], strict=True):
            m = (distance >= lo) & (distance < hi)
            if m.sum() < 10:
                continue
            out[f"{test} {('hip', 'knee', 'foot')[SIDES['r'].index(r)]} {lo:g}-{hi:g} m"] = {
                "frames": int(m.sum()),
                "correlation": round(float(np.corrcoef(true[m], measured[m])[0, 1]), 2),
                "median_abs_true_m": round(float(np.median(np.abs(true[m]))), 3),
                "median_abs_measured_m": round(float(np.median(np.abs(measured[m]))), 3),
                "median_abs_true_over_sigma": round(float(np.median(np.abs(true[m]) / sigma[m])), 2)}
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
            uv = np.stack([np.where(p[0, :, 2:] > 0, p[0, :, :2], np.nan) if len(p) else np.full((25, 2), np.nan)
                           for p in clean.people])[:, list(BODY25)]
            d = uv[:, list(SIDES["r"])] - uv[:, list(SIDES["l"])]
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", RuntimeWarning)  # frames without a pair of legs
                separation = np.sqrt(np.nanmean(np.sum(d**2, axis=-1), axis=1)) / sim.pixel_sigma_px
            for key, c in {**_binned(distance, DISTANCE_BINS_M, swapped, track.repaired, "distance_m"),
                           **_binned(np.nan_to_num(separation), SEPARATION_BINS, swapped, track.repaired,
                                     "separation_sigma")}.items():
                _add(bins.setdefault(key, {}), c)
    return rows, bins, seconds, frames_done


def recordings(paths, stage) -> tuple[list, dict, float, int]:
    from pipeline.core.recording import (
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
    parser.add_argument("--depth", action="store_true",
                        help="also render depth for the 10MWTs (minutes): do the legs' depths tell them apart?")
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
        "depth_separation": depth_separation(args.participants, config) if args.depth and not args.recording else None,
        "recordings": rows,
        "machine": f"{platform.machine()}, {platform.processor() or 'cpu'}, python {platform.python_version()}",
    }
    text = json.dumps(result, indent=2)
    print(text)
    if args.json:
        args.json.write_text(text)


if __name__ == "__main__":
    main()
