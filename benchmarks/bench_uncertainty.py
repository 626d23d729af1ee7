"""Uncertainty calibration: do the graph's joint sigmas and the outcomes' 95% intervals cover the truth?

Simulated recordings (`koopgait simulate`'s simulator, seeded), each run through `koopgait run --method M`
(koopman unless told); then

    joints    every joint coordinate of every keyframe: z = (estimate - truth) / sigma, the estimate the
              graph stage's (OUT/stages/graph.npz), its sigma the graph's marginals with the run's
              outputs.joint_sigma_floor_m added in quadrature (pipeline.outputs.stage.calibrated_sigmas:
              what joints.csv and the outcomes use), and also without it (the graph's own); the truth
              truth/joints.csv at the keyframe times. Absolute world positions, what the sigma describes
              (not the centroid-centred form error). Coverage: the fraction with |z| <= 1.96 (a calibrated
              Gaussian: 95%), overall, per joint, per test and per distance from the camera (along its
              optical axis).
    outcomes  every outcome of outcomes.json with a ci95, against the same outcome computed from the
              truth (pipeline.outputs.outcomes.outcomes_of_truth): the fraction inside.

Calibration: with --fit P..., each joint's floor (left and right pooled) that brings 95% of the fit
participants' coordinates inside 1.96 sqrt(sigma^2 + floor^2), sigma the graph's own, is found by
bisection and reported; the other participants are scored with it, their outcomes again from the outputs
stage with `--set outputs.joint_sigma_floor_m=[...]`. The floor is never fitted on the participants it is
tested on: the packaged one (configs/default.yaml) was fitted on training participants 1 and 2 at full
resolution (`--participants 1 2 1001 1002 --fit 1 2 --resolution full`), and participants 1001 on are
held out from every prior's training.

Usage: .venv/bin/python benchmarks/bench_uncertainty.py [--resolution full] [--tests 10mwt tug 5xsts]
       [--participants 1 2 1001 1002] [--fit 1 2] [--method koopman] [--seed 0] [--keep DIR] [--json FILE]
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
from bench_faults import RESOLUTIONS, camera_overrides, noise_model_file, work_folder

from pipeline.compare import METHODS
from pipeline.core.config import load_config
from pipeline.core.recording import load_recording
from pipeline.core.skeleton import JOINTS
from pipeline.core.stages import load_stage
from pipeline.outputs.evaluate import truth_at
from pipeline.outputs.outcomes import outcome_entries, outcomes_of_truth
from pipeline.outputs.stage import calibrated_sigmas
from pipeline.simulator.recorder import simulate_recording

ROOT = Path(__file__).resolve().parents[1]
Z95 = 1.96
ZERO_FLOOR = (0.0,) * len(JOINTS)


def run(recording: Path, out: Path, noise: Path | None, method: str, extra: list[str] = ()) -> float:
    """`koopgait run` in a child process (skipped when its outcomes.json exists and nothing extra is set; from
    the outputs stage when only the graph stage's artifact exists); wall seconds."""
    if (out / "outcomes.json").is_file() and not extra:
        return 0.0
    command = [sys.executable, "-m", "pipeline.cli", "run", str(recording), "--out", str(out), "--method", method]
    if not extra and (out / "stages" / "graph.npz").is_file():  # outputs removed: computed again from the graph
        command += ["--from", "outputs"]
    if noise is not None:
        command += ["--set", f"perception.depth.noise_model={noise}"]
    command += list(extra)
    start = time.perf_counter()
    done = subprocess.run(command, cwd=ROOT, capture_output=True, text=True)
    if done.returncode != 0:
        raise SystemExit(f"bench: run of {recording} failed: {done.stderr.strip()}")
    return time.perf_counter() - start


def joint_errors(recording_dir: Path, out: Path) -> dict:
    """The graph stage's joint errors against truth (K, 7, 3), its own sigmas (K, 7, 3), each joint's
    distance from the camera along its optical axis (K, 7), the run's floor and the graph's timings."""
    recording = load_recording(recording_dir)
    graph = load_stage(out, "graph")
    if "joint_sigma_m" not in graph.arrays or graph.header.get("joint_sigma") != "graph marginals":
        raise SystemExit(f"bench: {out} has no graph marginals (method {graph.header.get('method')})")
    t = np.asarray(graph.arrays["t_s"], dtype=float)
    joints = np.asarray(graph.arrays["joints_m"])
    pose = recording.meta.camera_pose
    distance = (joints - np.asarray(pose.t_world_camera_m)) @ np.asarray(pose.R_world_camera)[:, 2]
    return {"error": joints - truth_at(recording.truth.joints, t), "sigma": np.asarray(graph.arrays["joint_sigma_m"]),
            "distance": distance, "floor": load_config(out / "config.yaml").outputs.joint_sigma_floor_m,
            "timings": graph.header.get("timings_s", {})}


def outcome_rows(recording_dir: Path, out: Path) -> list[dict]:
    """Every estimated outcome with its ci95, the truth's value, and whether the interval holds it."""
    recording = load_recording(recording_dir)
    config = load_config(out / "config.yaml") if (out / "config.yaml").is_file() else load_config()
    estimate = outcome_entries(json.loads((out / "outcomes.json").read_text()))
    truth = outcome_entries(outcomes_of_truth(recording.truth, recording.meta.test, recording.meta.course,
                                       config.outputs))
    rows = []
    for name, entry in estimate.items():
        row = {"outcome": name, "value": entry["value"], "ci95": entry.get("ci95"),
               "method": entry.get("ci95_method"), "truth": truth.get(name, {}).get("value")}
        if row["ci95"] is not None and row["truth"] is not None:
            row["covered"] = bool(row["ci95"][0] <= row["truth"] <= row["ci95"][1])
        rows.append(row)
    return rows


DISTANCE_BINS_M = (0.0, 3.0, 7.0, 10.0, np.inf)


def z_scores(r: dict, floor_m) -> np.ndarray:
    """(K, 7, 3) errors over the sigmas with floor_m (7,) added in quadrature."""
    return r["error"] / calibrated_sigmas(r["sigma"], None, floor_m)[0]


def coverage(z: np.ndarray) -> float | None:
    ok = np.isfinite(z)
    return round(float(np.mean(np.abs(z[ok]) <= Z95)), 4) if ok.any() else None


def joint_summary(records: list[dict], floor_m=None) -> dict:
    """Coverage of the records' joint coordinates with floor_m (the runs' own floors when None)."""
    each = [z_scores(r, r["floor"] if floor_m is None else floor_m) for r in records]
    z = np.concatenate(each)
    distance = np.concatenate([r["distance"] for r in records])
    bins = zip(DISTANCE_BINS_M[:-1], DISTANCE_BINS_M[1:])
    tests = [r["test"] for r in records]
    return {"coverage": coverage(z), "per_joint": {name: coverage(z[:, j]) for j, name in enumerate(JOINTS)},
            "per_test": {test: coverage(np.concatenate([e for e, t in zip(each, tests) if t == test]))
                         for test in dict.fromkeys(tests)},
            "per_distance_m": {f"{lo:g}-{hi:g}": coverage(z[(distance >= lo) & (distance < hi)]) for lo, hi in bins},
            "median_abs_z": round(float(np.nanmedian(np.abs(z))), 3), "n": int(np.isfinite(z).sum())}


def fit_floor(records: list[dict]) -> tuple[float, ...]:
    """Per joint, the floor (left and right pooled) that brings 95% of the records' coordinates inside
    1.96 sqrt(sigma^2 + floor^2), by bisection (0 where they are already covered); metres, 1 mm steps."""
    floor = np.zeros(len(JOINTS))
    groups: dict[str, list[int]] = {}
    for j, name in enumerate(JOINTS):
        groups.setdefault(name.split("_")[-1], []).append(j)
    for joints in groups.values():
        e = np.concatenate([r["error"][:, joints].ravel() for r in records])
        sigma = np.concatenate([r["sigma"][:, joints].ravel() for r in records])
        ok = np.isfinite(e) & np.isfinite(sigma)
        e, sigma = np.abs(e[ok]), sigma[ok]
        lo, hi = 0.0, 1.0
        while hi - lo > 1e-4:
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if np.mean(e <= Z95 * np.hypot(sigma, mid)) < 0.95 else (lo, mid)
        floor[joints] = np.ceil(hi * 1000.0) / 1000.0
    return tuple(float(f) for f in floor)


def outcome_summary(rows: list[dict]) -> dict:
    scored = [r for r in rows if "covered" in r]
    by_method: dict[str, list[bool]] = {}
    for r in scored:
        by_method.setdefault(r["method"], []).append(r["covered"])
    return {"coverage": round(float(np.mean([r["covered"] for r in scored])), 4) if scored else None,
            "n": len(scored), "without_interval": sum(r["ci95"] is None for r in rows),
            "by_method": {m: {"coverage": round(float(np.mean(v)), 4), "n": len(v)} for m, v in by_method.items()}}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--resolution", choices=tuple(RESOLUTIONS), default="full")
    parser.add_argument("--tests", nargs="+", default=["10mwt", "tug", "5xsts"])
    parser.add_argument("--participants", nargs="+", type=int, default=[1, 2, 1001, 1002])
    parser.add_argument("--fit", nargs="*", type=int, default=[1, 2],
                        help="participants the joint sigma floor is fitted on (the others test it); none: no fit")
    parser.add_argument("--method", choices=[m for m in METHODS if m not in ("vision", "ekf")], default="koopman")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--keep", type=Path, help="keep recordings and outputs here (a rerun reuses them)")
    parser.add_argument("--json", type=Path)
    args = parser.parse_args()

    factor = RESOLUTIONS[args.resolution]
    work = work_folder(args.keep, "uncertainty")
    noise = noise_model_file(factor, work)
    simulator = load_config(None, camera_overrides(factor)).simulator
    recordings = {}
    for participant in args.participants:
        for test in args.tests:
            name = f"{test}-p{participant}"
            recording, out = work / name, work / f"out-{name}-{args.method}"
            if not (recording / "recording.yaml").is_file():
                simulate_recording(recording, test, participant, args.seed, simulator)
            wall = run(recording, out, noise, args.method)
            r = joint_errors(recording, out) | {"participant": participant, "test": test,
                                               "rows": outcome_rows(recording, out), "wall_s": round(wall, 1)}
            timings = r.pop("timings")
            r |= {"marginals_s": timings.get("marginals"), "graph_total_s": timings.get("total"),
                  "solve_s": sum(timings.get(k, 0.0) for k in ("linearize", "solve", "error")),
                  "keyframes": int(r["error"].shape[0])}
            recordings[name] = r
            rows = r["rows"]
            print(f"{name:<12} joints {coverage(z_scores(r, r['floor'])):.3f} in +-1.96 sigma "
                  f"({coverage(z_scores(r, ZERO_FLOOR)):.3f} the graph's own)  outcomes "
                  f"{sum(x.get('covered', False) for x in rows)}/{sum('covered' in x for x in rows)} covered  "
                  f"marginals {r['marginals_s'] or 0:.2f} s / solve {r['solve_s']:.2f} s ({r['keyframes']} kf)",
                  flush=True)
    everyone = list(recordings.values())
    array_keys = ("error", "sigma", "distance")
    result = {"benchmark": "uncertainty", "resolution": args.resolution, "method": args.method,
              "seed": args.seed, "work": str(work),
              "joints": joint_summary(everyone), "joints_graph_own": joint_summary(everyone, ZERO_FLOOR),
              "outcomes": outcome_summary([row for r in everyone for row in r["rows"]]),
              "timing": {"marginals_s": round(sum(r["marginals_s"] or 0 for r in everyone), 2),
                         "solve_s": round(sum(r["solve_s"] for r in everyone), 2),
                         "keyframes": sum(r["keyframes"] for r in everyone)},
              "recordings": {n: {k: v for k, v in r.items() if k not in array_keys} for n, r in recordings.items()}}
    fit = [r for r in everyone if r["participant"] in args.fit]
    test = [r for r in everyone if r["participant"] not in args.fit]
    if fit and test:
        floor = fit_floor(fit)
        rows = []
        for r in test:
            name = f"{r['test']}-p{r['participant']}"
            out = work / f"out-{name}-{args.method}-fitted"  # its own folder: the first run's outputs stay
            if not (out / "stages").is_dir():  # the whole folder: its record of what koopgait wrote too
                shutil.copytree(work / f"out-{name}-{args.method}", out)
            run(work / name, out, noise, args.method, ["--from", "outputs", "--set",
                                                       f"outputs.joint_sigma_floor_m=[{','.join(map(str, floor))}]"])
            rows += outcome_rows(work / name, out)
        result["calibration"] = {
            "fit_participants": args.fit, "floor_m": floor,
            "test_joints_graph_own": joint_summary(test, ZERO_FLOOR),
            "test_joints_fitted": joint_summary(test, floor),
            "test_outcomes": outcome_summary([row for r in test for row in r["rows"]]),
            "test_outcomes_fitted": outcome_summary(rows)}
    j, o = result["joints"], result["outcomes"]
    print(f"\njoint coordinates in +-1.96 sigma: {j['coverage']:.3f} (n {j['n']}, median |z| {j['median_abs_z']}; "
          f"the graph's own sigmas {result['joints_graph_own']['coverage']:.3f})")
    for part in ("per_joint", "per_test", "per_distance_m"):
        print(f"  {part}: " + ", ".join(f"{k} {v}" for k, v in j[part].items()))
    print(f"outcomes whose truth lies in ci95: {o['coverage']} (n {o['n']}, {o['without_interval']} without one)")
    for m, v in o["by_method"].items():
        print(f"  {m}: {v['coverage']:.3f} (n {v['n']})")
    t = result["timing"]
    print(f"marginals {t['marginals_s']:.1f} s against the solve's {t['solve_s']:.1f} s over {t['keyframes']} keyframes")
    if "calibration" in result:
        c = result["calibration"]
        print(f"floor fitted on participants {c['fit_participants']}: "
              f"[{', '.join(f'{1000 * f:g}' for f in c['floor_m'])}] mm; on the others: joints "
              f"{c['test_joints_graph_own']['coverage']:.3f} -> {c['test_joints_fitted']['coverage']:.3f} "
              f"(per distance {c['test_joints_fitted']['per_distance_m']}), outcomes "
              f"{c['test_outcomes']['coverage']} -> {c['test_outcomes_fitted']['coverage']}")
    if args.json:
        args.json.write_text(json.dumps(result, indent=2, default=float) + "\n")


if __name__ == "__main__":
    main()
