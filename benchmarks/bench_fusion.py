"""Fusion speed and accuracy on a simulated 10MWT: EKF, batch graph, fixed-lag graph.

Usage: .venv/bin/python benchmarks/bench_fusion.py [--participant N] [--repeat N] [--against KEY=VALUE ...]
       [--json FILE]

Measurements come from truth through the simulator's sensor functions, without writing files:
keypoints (simulate_keypoints: pixel noise, misses, leg swaps, markerless hip/knee bias), joint-centre
depth with the D435 sigma(z) (noise_sigma_m) plus 2% gross outliers and no depth past 10 m, four
IMUs (simulate_imus: noise, bias, misalignment; clock offset removed), contact probabilities 0.9 / 0.1
from the true contacts. The "test prior" stands in for the Koopman prior: a right-foot-centred linear
map per activity fitted on the truth of three other participants' 10MWTs (fusion.prior).
Targets: batch >= 300 keyframes/s, fixed lag K=20 >= 60 keyframes/s (with and without its joint sigmas,
and its speed against the batch's), EKF >= 2000 frames/s.
Form error: every skeleton centred on its centroid per keyframe; median / p95 / max over all joints.
--against runs the batch graph with all factors a second time, alternating with the first, and the fixed-lag
graph a second time, on GraphConfig fields set as given (e.g. earlier defaults), for speed ratios measured in
one run.
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from dataclasses import fields, replace
from pathlib import Path

import numpy as np

from fusion.ekf import run_ekf
from fusion.graph import solve_batch, solve_fixed_lag
from fusion.inputs import FusionInputs, ImuInput
from fusion.prior import fit_centred_linear_prior
from pipeline.core.config import EkfConfig, GraphConfig, SimulatorConfig
from pipeline.core.records import ImuStream
from pipeline.simulator.clinical import simulate_motion
from pipeline.simulator.depth_camera import depth_intrinsics, noise_sigma_m
from pipeline.simulator.imu import simulate_imus
from pipeline.simulator.keypoints import simulate_keypoints
from pipeline.simulator.motion import draw_participant
from pipeline.core.skeleton import BODY25


def simulated_inputs(participant: int, seed: int = 0):
    """FusionInputs of a simulated 10MWT, and the truth (joints (K, 7, 3), activity (K,), distance (K,))."""
    cfg = SimulatorConfig()
    rngs = [np.random.default_rng(s) for s in np.random.SeedSequence([seed, participant]).spawn(4)]
    sim = simulate_motion("10mwt", draw_participant(participant, cfg.gait), cfg.camera, rngs[0])
    frames = sim.body.every(20)
    streams, imu_truth = simulate_imus(sim.body, cfg.imu, rngs[1])
    intrinsics = depth_intrinsics(cfg.camera)
    kp = simulate_keypoints(frames.joints_world_m, intrinsics, sim.camera_pose, cfg.keypoints, rngs[2])
    K = len(frames.t_s)
    uv, conf = np.full((K, 7, 2), np.nan), np.zeros((K, 7))
    for f, people in enumerate(kp.people):
        if len(people):
            c = people[0, list(BODY25), 2]
            uv[f, c > 0] = people[0, list(BODY25), :2][c > 0]
            conf[f] = c
    z = sim.camera_pose.to_camera(frames.joints_world_m)[..., 2]
    sigma_z = np.maximum(noise_sigma_m(cfg.camera, z), 0.005)
    rng = rngs[3]
    depth = z + sigma_z * rng.standard_normal(z.shape)
    depth = np.where(rng.random(z.shape) < 0.02, z + rng.uniform(0.3, 2.0, z.shape), depth)
    depth[~np.isfinite(uv[..., 0]) | (z > cfg.camera.fill_falloff_start_m)] = np.nan
    imus = tuple(ImuInput.for_sensor(ImuStream(s.sensor, s.t_s + imu_truth.clock_offset_s, s.gyro_rad_s, s.acc_m_s2))
                 for s in streams)
    inputs = FusionInputs(
        t_s=frames.t_s, uv_px=uv, pixel_sigma_px=np.clip(3.0 / np.maximum(conf, 1e-3), 3.0, 30.0), depth_m=depth,
        depth_sigma_m=sigma_z, intrinsics=intrinsics, camera_pose=sim.camera_pose, imus=imus,
        contact_probability=np.where(frames.contact, 0.9, 0.1), activity=frames.activity.astype(int),
    )
    distance = np.median(z, axis=1)
    return inputs, frames.joints_world_m, frames.activity.astype(int), distance


def form_error(joints: np.ndarray, truth: np.ndarray) -> dict:
    centre = lambda j: j - j.mean(axis=1, keepdims=True)  # noqa: E731
    e = np.linalg.norm(centre(joints) - centre(truth), axis=-1)
    return {"median_cm": round(100 * float(np.median(e)), 2), "p95_cm": round(100 * float(np.percentile(e, 95)), 2),
            "max_cm": round(100 * float(e.max()), 2)}


def graph_overrides(config: GraphConfig, items: list[str]) -> GraphConfig:
    """config with the fields KEY=VALUE set (each VALUE read as its field's type)."""
    types = {f.name: type(getattr(config, f.name)) for f in fields(config)}
    changes = {}
    for item in items:
        key, _, value = item.partition("=")
        if key not in types:
            raise SystemExit(f"--against: unknown GraphConfig field {key!r}")
        changes[key] = value.lower() in ("1", "true", "yes") if types[key] is bool else types[key](value)
    return replace(config, **changes)


def timed(fn, repeat: int):
    times, result = [], None
    for _ in range(repeat):
        start = time.perf_counter()
        result = fn()
        times.append(time.perf_counter() - start)
    return result, float(np.median(times)), times


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--participant", type=int, default=1)
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--against", nargs="+", default=[], metavar="KEY=VALUE",
                        help="GraphConfig fields of a second batch configuration to time against the default")
    parser.add_argument("--json", type=Path)
    args = parser.parse_args()

    inputs, truth, activity, distance = simulated_inputs(args.participant)
    others = [simulated_inputs(p) for p in (2, 3, 4) if p != args.participant][:3]
    prior = fit_centred_linear_prior([o[1] for o in others], [o[2] for o in others])
    K = inputs.n_keyframes
    ekf_config, graph_config = EkfConfig(), GraphConfig()

    ekf, ekf_s, ekf_runs = timed(lambda: run_ekf(inputs, ekf_config), args.repeat)
    causal, causal_s, _ = timed(lambda: run_ekf(inputs, replace(ekf_config, smooth=False)), args.repeat)
    _, filterpy_s, _ = timed(lambda: run_ekf(inputs, replace(ekf_config, backend="filterpy")), 1)
    baseline, baseline_s, _ = timed(lambda: solve_batch(inputs, ekf, graph_config), args.repeat)
    koopman, koopman_s, koopman_runs = timed(lambda: solve_batch(inputs, ekf, graph_config, prior=prior), args.repeat)
    lag, lag_s, lag_runs = timed(lambda: solve_fixed_lag(inputs, causal, graph_config, prior=prior,
                                                         calibration_guess=ekf, sigma=False), 1)
    lag_sigma, lag_sigma_s, lag_sigma_runs = timed(lambda: solve_fixed_lag(
        inputs, causal, graph_config, prior=prior, calibration_guess=ekf, sigma=True), 1)
    far = distance > 7.0

    def scored(joints: np.ndarray) -> dict:
        return {"form_error": form_error(joints, truth), "form_error_beyond_7m": form_error(joints[far], truth[far])}

    against = None
    if args.against:
        other = graph_overrides(graph_config, args.against)
        pair = [timed(lambda c=c: solve_batch(inputs, ekf, c, prior=prior), 1) for _ in range(args.repeat)
                for c in (graph_config, other)]
        mine, theirs = [p[1] for p in pair[0::2]], [p[1] for p in pair[1::2]]
        against = {"config": args.against, "keyframes_per_s": round(K / float(np.median(theirs))),
                   "iterations": pair[1][0].iterations, "default_keyframes_per_s": round(K / float(np.median(mine))),
                   "speed_ratio_default_over_it": round(float(np.median(theirs)) / float(np.median(mine)), 3),
                   **scored(pair[1][0].joints_m)}
        # the default's fixed lag again, beside the other's: a speed ratio of two adjacent runs
        lags = [timed(lambda c=c: solve_fixed_lag(inputs, causal, c, prior=prior, calibration_guess=ekf,
                                                  sigma=False), 1) for c in (graph_config, other)]
        against["fixed_lag"] = {
            "keyframes_per_s": round(K / lags[1][1]), "default_keyframes_per_s": round(K / lags[0][1]),
            "speed_ratio_default_over_it": round(lags[0][1] / lags[1][1], 3), **scored(lags[1][0].joints_m)}

    result = {
        "benchmark": "fusion on a simulated 10mwt",
        "participant": args.participant, "keyframes": K, "recording_s": round(float(inputs.t_s[-1] - inputs.t_s[0]), 2),
        "keyframes_beyond_7m": int(far.sum()),
        "speed": {
            "ekf_vectorised_smoothed_frames_per_s": round(K / ekf_s),
            "ekf_vectorised_forward_frames_per_s": round(K / causal_s),
            "ekf_filterpy_smoothed_frames_per_s": round(K / filterpy_s),
            "batch_all_factors_keyframes_per_s": round(K / koopman_s),
            "batch_all_factors_iterations": koopman.iterations,
            "batch_all_factors_timings_s": {k: round(v, 3) for k, v in koopman.timings_s.items()},
            "batch_without_koopman_keyframes_per_s": round(K / baseline_s),
            "batch_without_koopman_iterations": baseline.iterations,
            "fixed_lag_K20_keyframes_per_s": round(K / lag_s),
            "fixed_lag_K20_with_sigma_keyframes_per_s": round(K / lag_sigma_s),
            "fixed_lag_sigma_ms_per_keyframe": round(1000 * lag_sigma.timings_s["sigma"] / K, 2),
            "batch_over_fixed_lag_speed": round(lag_s / koopman_s, 2),
            "batch_over_fixed_lag_with_sigma_speed": round(lag_sigma_s / koopman_s, 2),
            "fixed_lag_timings_s": {k: round(v, 3) for k, v in lag.timings_s.items()},
            "runs_s": {"ekf": [round(t, 3) for t in ekf_runs], "batch_all": [round(t, 2) for t in koopman_runs],
                       "fixed_lag": [round(t, 2) for t in lag_runs],
                       "fixed_lag_with_sigma": [round(t, 2) for t in lag_sigma_runs]},
        },
        "form_error": {
            "ekf": form_error(ekf.joints_m, truth),
            "graph_without_koopman": form_error(baseline.joints_m, truth),
            "graph_with_test_prior": form_error(koopman.joints_m, truth),
            "fixed_lag_with_test_prior": form_error(lag.joints_m, truth),
        },
        "form_error_beyond_7m": {
            "ekf": form_error(ekf.joints_m[far], truth[far]),
            "graph_without_koopman": form_error(baseline.joints_m[far], truth[far]),
            "graph_with_test_prior": form_error(koopman.joints_m[far], truth[far]),
            "fixed_lag_with_test_prior": form_error(lag.joints_m[far], truth[far]),
        },
        "against": against,
        "machine": f"{platform.machine()}, {platform.processor() or 'cpu'}, python {platform.python_version()}",
    }
    print(json.dumps(result, indent=2))
    if args.json:
        args.json.write_text(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
