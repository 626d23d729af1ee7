"""Depth stage benchmark (issue 3): speed per frame, joint depth error against truth, noise calibration.

Usage: .venv/bin/python benchmarks/bench_perception_depth.py [--data DIR] [--participants 1,3,4]
       [--seeds 1,2,3] [--json FILE] [--clock-offset TEST:P:S,...]

(a) Perception time per 848x480 frame (median; depth PNGs decoded beforehand), the ROI path against the
    same Open3D filters (floor removal, statistical outliers, voxels) on the whole frame at every pixel.
    Targets: <= 5 ms median, >= 10x faster than the whole frame.
(b) Joint-centre depth error against truth on simulated 10MWT recordings, per distance bin: median
    |error| against the noise model's single-pixel sigma at the bin's median depth (target <= 1.5x) and
    against the numpy window-median baseline plus the same surface offsets (target: never worse);
    valid joint depth in >= 95% of the frames up to 10 m (counted where the keypoint is detected and
    inside the image; the raw fraction is reported too).
(c) Calibration on simulated wall frames (a seed the packaged model was not fitted on) against the
    simulator's sigma over 1-10 m (target: within 10%).
The recordings are simulated into --data (kept, and reused when present).
With --clock-offset it runs the whole perception stage on the given simulated recordings instead (e.g.
10mwt:1:1,tug:2:1) and reports the camera-IMU clock offset it estimates against truth/imu.yaml (issue 3).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import platform
import tempfile
import time
from pathlib import Path

import numpy as np

from pipeline.core.config import load_config
from pipeline.core.recording import load_recording
from pipeline.simulator.depth_camera import noise_sigma_m
from pipeline.simulator.recorder import simulate_recording, simulate_wall
from pipeline.core.skeleton import N_JOINTS
from perception.calibrate import calibrate_depth_noise, plot_calibration
from perception.depth import (estimate_joint_depth, fit_floor, frame_joint_depth, usable_keypoints,
                              window_median_depth)
from perception.noise import DepthNoiseModel, load_noise_model

BINS_M = ((0.0, 3.0), (3.0, 7.0), (7.0, 10.0), (10.0, np.inf))
BASELINE_HALF_WINDOW_PX = 2
"""The baseline takes the median of the valid pixels in a 5 x 5 window."""


def _ints(text: str) -> list[int]:
    return [int(v) for v in text.split(",") if v.strip()]


def _recording(data: Path, participant: int, seed: int, config, test: str = "10mwt"):
    path = data / f"{test}-p{participant}-s{seed}"
    if not (path / "recording.yaml").exists():
        simulate_recording(path, test, participant, seed, config.simulator, overwrite=True)
    return load_recording(path)


def clock_offsets(data: Path, specs: list[str], config) -> list[dict]:
    """The camera-IMU clock offset the perception stage estimates on each simulated recording (TEST:P:S)
    against the simulator's truth/imu.yaml."""
    import yaml

    from perception.stage import perceive

    rows = []
    for spec in specs:
        test, participant, seed = spec.split(":")
        recording = _recording(data, int(participant), int(seed), config, test)
        imu = perceive(recording, config.perception).imu
        truth = yaml.safe_load((recording.path / "truth" / "imu.yaml").read_text())["clock_offset_s"]
        rows.append({"recording": recording.meta.id, "truth_ms": round(1e3 * truth, 1),
                     "estimated_ms": round(1e3 * imu.clock_offset_s, 1), "estimated": imu.offset_estimated,
                     "error_ms": round(1e3 * (imu.clock_offset_s - truth), 1),
                     "quality": round(imu.offset_quality, 2)})
        print(rows[-1], flush=True)
    return rows


def truth_camera_m(recording) -> np.ndarray:
    """(F, 7, 3) true joint centres in the camera frame at the camera frame times."""
    joints = recording.truth.joints
    at_frames = np.stack([[np.interp(recording.depth_t_s, joints.t_s, joints.joints_world_m[:, j, k])
                           for k in range(3)] for j in range(N_JOINTS)]).transpose(2, 0, 1)
    return recording.meta.camera_pose.to_camera(at_frames)


def in_image(recording, camera_m: np.ndarray) -> np.ndarray:
    """(F, 7) the true joint centre projects inside the depth image (in front of the camera)."""
    K = recording.meta.depth_intrinsics
    with np.errstate(invalid="ignore", divide="ignore"):
        uv = K.project(camera_m)
        return ((camera_m[..., 2] > 0) & (uv[..., 0] >= 0) & (uv[..., 0] <= K.width_px - 1)
                & (uv[..., 1] >= 0) & (uv[..., 1] <= K.height_px - 1))


def detected(recording) -> np.ndarray:
    """(F, 7) keypoint detected and inside the image."""
    return usable_keypoints(recording.keypoints.uv_px, recording.keypoints.confidence, recording.meta.depth_intrinsics)


def timing(recording, config, noise, every: int, whole_frames: int) -> dict:
    """Median wall time per frame of the ROI path and of the whole-frame path (PNG decoding excluded)."""
    K, kp = recording.meta.depth_intrinsics, recording.keypoints
    floor = fit_floor(recording, kp, config)
    frames = list(range(0, recording.n_frames, every))
    depth = {i: recording.depth_m(i) for i in frames}
    variants = {"roi": config, "roi_all_pixels": dataclasses.replace(config, max_points=0),
                "whole_frame_all_pixels": dataclasses.replace(config, roi=False, max_points=0)}
    whole = frames[:: max(1, len(frames) // whole_frames)][:whole_frames]
    result = {}
    for name, variant in variants.items():
        times = []
        for i in whole if name.startswith("whole") else frames:
            start = time.perf_counter()
            frame_joint_depth(depth[i], kp.uv_px[i], kp.confidence[i], K, floor, noise, variant)
            times.append(time.perf_counter() - start)
        result[name] = {"frames": len(times), "median_ms": round(1e3 * float(np.median(times)), 2),
                        "p90_ms": round(1e3 * float(np.percentile(times, 90)), 2)}
    result["speedup_vs_whole_frame"] = round(result["whole_frame_all_pixels"]["median_ms"]
                                             / result["roi"]["median_ms"], 1)
    return result


def accuracy(recordings, config, noise) -> tuple[list[dict], dict]:
    """Per distance bin over all recordings: errors of the stage and of the window baseline."""
    errors, baseline_errors, depths, sigmas, valid, seen, visible = [], [], [], [], [], [], []
    for recording in recordings:
        jd = estimate_joint_depth(recording, config, noise=noise)
        kp = recording.keypoints
        baseline = np.stack([window_median_depth(recording.depth_m(i), kp.uv_px[i], BASELINE_HALF_WINDOW_PX)
                             for i in range(recording.n_frames)]) + np.asarray(config.surface_offset_m)
        camera = truth_camera_m(recording)
        truth = camera[..., 2]
        visible.append(in_image(recording, camera))
        errors.append(np.abs(jd.depth_m - truth))
        baseline_errors.append(np.abs(baseline - truth))
        depths.append(truth)
        sigmas.append(jd.sigma_m)
        valid.append(jd.valid)
        seen.append(detected(recording))
    error, base, z, sigma, valid, seen, visible = (np.concatenate(a) for a in (
        errors, baseline_errors, depths, sigmas, valid, seen, visible))
    rows = []
    for lo, hi in BINS_M:
        in_bin = (z >= lo) & (z < hi)
        ours = in_bin & valid
        both = ours & np.isfinite(base)
        z_median = float(np.median(z[in_bin]))
        pixel_sigma = float(noise.sigma_m(z_median))
        med = float(np.median(error[ours]))
        rows.append({
            "bin_m": f"{lo:g}-{hi:g}" if np.isfinite(hi) else f"{lo:g}+", "median_depth_m": round(z_median, 2),
            "joint_frames": int(in_bin.sum()),
            "valid_of_detected": round(float(valid[in_bin & seen].mean()), 3),
            "valid_of_all": round(float(valid[in_bin].mean()), 3),
            "median_abs_error_m": round(med, 4), "pixel_sigma_m": round(pixel_sigma, 4),
            "error_over_pixel_sigma": round(med / pixel_sigma, 2),
            "baseline_valid_of_detected": round(float(np.isfinite(base[in_bin & seen]).mean()), 3),
            "ours_on_common_m": round(float(np.median(error[both])), 4),
            "baseline_on_common_m": round(float(np.median(base[both])), 4),
            "ours_over_baseline": round(float(np.median(error[both]) / np.median(base[both])), 2),
            "median_abs_error_over_reported_sigma": round(float(np.median(error[ours] / sigma[ours])), 2),
        })
    up_to_10 = (z <= 10.0) & seen
    per_joint = [valid[:, j][up_to_10[:, j]].mean() for j in range(N_JOINTS)]
    near = z <= 10.0
    validity = {"valid_of_detected_up_to_10m": round(float(valid[up_to_10].mean()), 3),
                "valid_of_detected_up_to_10m_per_joint": [round(float(v), 3) for v in per_joint],
                "valid_of_all_up_to_10m": round(float(valid[near].mean()), 3),
                "valid_of_in_image_up_to_10m": round(float(valid[near & visible].mean()), 3),
                # where the joint-frames up to 10 m without valid depth went (fractions of all of them)
                "outside_image_up_to_10m": round(float((near & ~visible).mean() / near.mean()), 4),
                "in_image_not_detected_up_to_10m": round(float((near & visible & ~seen).mean() / near.mean()), 4),
                "detected_no_depth_up_to_10m": round(float((up_to_10 & ~valid).mean() / near.mean()), 4)}
    return rows, validity


def calibration(data: Path, config, seed: int) -> dict:
    path = data / f"wall-s{seed}"
    if not (path / "recording.yaml").exists():
        simulate_wall(path, list(range(1, 11)), 5, seed, config.simulator, overwrite=True)
    result = calibrate_depth_noise(load_recording(path), config.perception.depth)
    plot_calibration(result, data / f"wall-s{seed}-calibration.png",
                     reference=DepthNoiseModel(0.0, 0.0, float(noise_sigma_m(config.simulator.camera, 1.0))))
    z = np.linspace(1.0, 10.0, 91)
    relative = result.model.sigma_m(z) / noise_sigma_m(config.simulator.camera, z) - 1.0
    m = result.model
    return {"a_m": m.a_m, "b": m.b, "c_per_m": m.c_per_m,
            "simulator_c_per_m": float(noise_sigma_m(config.simulator.camera, 1.0)),
            "max_relative_error_1_10m": round(float(np.max(np.abs(relative))), 4),
            "plot": str(data / f"wall-s{seed}-calibration.png")}


def markdown(result: dict) -> str:
    t = result["timing_ms_per_frame"]
    lines = ["| path | frames | median ms | p90 ms |", "|---|---|---|---|"]
    lines += [f"| {k} | {v['frames']} | {v['median_ms']} | {v['p90_ms']} |"
              for k, v in t.items() if isinstance(v, dict)]
    lines += [f"\nROI speedup over the whole frame: {t['speedup_vs_whole_frame']}x\n",
              "| bin m | median z | valid (detected) | median abs err m | pixel sigma m | err/sigma | "
              "ours vs baseline (common) m | ours/baseline | err/reported sigma |",
              "|---|---|---|---|---|---|---|---|---|"]
    lines += [f"| {r['bin_m']} | {r['median_depth_m']} | {r['valid_of_detected']} | {r['median_abs_error_m']} | "
              f"{r['pixel_sigma_m']} | {r['error_over_pixel_sigma']} | {r['ours_on_common_m']} vs "
              f"{r['baseline_on_common_m']} | {r['ours_over_baseline']} | "
              f"{r['median_abs_error_over_reported_sigma']} |" for r in result["accuracy_by_distance"]]
    v, c = result["validity"], result["calibration"]
    lines += [f"\nvalid joint depth up to 10 m: {v['valid_of_detected_up_to_10m']} of detected keypoints "
              f"(per joint {v['valid_of_detected_up_to_10m_per_joint']}), {v['valid_of_in_image_up_to_10m']} of "
              f"those inside the image, {v['valid_of_all_up_to_10m']} of all; of all joint-frames up to 10 m "
              f"{v['outside_image_up_to_10m']:.2%} lie outside the image, {v['in_image_not_detected_up_to_10m']:.2%} "
              f"are in it but not detected, {v['detected_no_depth_up_to_10m']:.2%} detected without valid depth",
              f"calibration: c = {c['c_per_m']:.6f} /m (simulator {c['simulator_c_per_m']:.6f}), a = {c['a_m']:.2e} m, "
              f"b = {c['b']:.2e}; max relative error over 1-10 m: {c['max_relative_error_1_10m']:.2%}"]
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, help="folder for the simulated recordings (default: a temporary one)")
    parser.add_argument("--participants", type=_ints, default=[1, 3, 4])
    parser.add_argument("--seeds", type=_ints, default=[1, 2, 3])
    parser.add_argument("--timing-every", type=int, default=3, help="time every n-th frame of the first recording")
    parser.add_argument("--whole-frames", type=int, default=12, help="frames timed on the whole-frame path")
    parser.add_argument("--wall-seed", type=int, default=11)
    parser.add_argument("--json", type=Path)
    parser.add_argument("--clock-offset", type=lambda text: text.split(","), metavar="TEST:P:S,...",
                        help="instead: the camera-IMU clock offset perception estimates on these recordings")
    args = parser.parse_args()
    if len(args.participants) != len(args.seeds):
        parser.error("--participants and --seeds pair up: give as many of each")
    config = load_config()
    if args.clock_offset:
        with tempfile.TemporaryDirectory() as tmp:
            data = args.data or Path(tmp)
            data.mkdir(parents=True, exist_ok=True)
            rows = clock_offsets(data, args.clock_offset, config)
        errors = np.abs([r["error_ms"] for r in rows if r["estimated"]])
        result = {"benchmark": "camera-IMU clock offset", "recordings": rows,
                  "estimated": f"{sum(r['estimated'] for r in rows)}/{len(rows)}",
                  "abs_error_ms_median": round(float(np.median(errors)), 1) if len(errors) else None,
                  "abs_error_ms_max": round(float(np.max(errors)), 1) if len(errors) else None}
        print(json.dumps(result, indent=2))
        if args.json:
            args.json.write_text(json.dumps(result, indent=2))
        return
    depth_config = config.perception.depth
    noise = load_noise_model(depth_config.noise_model or None)
    with tempfile.TemporaryDirectory() as tmp:
        data = args.data or Path(tmp)
        data.mkdir(parents=True, exist_ok=True)
        recordings = [_recording(data, p, s, config) for p, s in zip(args.participants, args.seeds)]
        rows, validity = accuracy(recordings, depth_config, noise)
        result = {
            "benchmark": "perception depth",
            "recordings": [r.meta.id for r in recordings],
            "timing_ms_per_frame": timing(recordings[0], depth_config, noise, args.timing_every, args.whole_frames),
            "accuracy_by_distance": rows,
            "validity": validity,
            "calibration": calibration(data, config, args.wall_seed),
            "machine": f"{platform.machine()}, {platform.processor() or 'cpu'}, python {platform.python_version()}",
        }
    print(markdown(result))
    print(json.dumps(result, indent=2))
    if args.json:
        args.json.write_text(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
