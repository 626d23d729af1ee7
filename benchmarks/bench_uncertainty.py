"""Uncertainty calibration: do the graph's joint sigmas and the outcomes' 95% intervals cover the truth?

Simulated recordings (`koopgait simulate`'s simulator, seeded), each run through `koopgait run --method M`
(koopman unless told); then

    joints    every joint coordinate of every keyframe: z = (estimate - truth) / sigma, the estimate and
              its sigma the graph stage's (OUT/stages/graph.npz: the batch graph's marginals), the truth
              truth/joints.csv at the keyframe times. Absolute world positions, what the sigma describes
              (not the centroid-centred form error). Coverage: the fraction with |z| <= 1.96 (a calibrated
              Gaussian: 95%), overall and per joint: the simulator's markerless hip and knee bias (3-5 cm,
              DESIGN.md "Sensor numbers") is in the estimate but in no factor, so those joints cover less.
    outcomes  every outcome of outcomes.json with a ci95, against the same outcome computed from the
              truth (pipeline.outputs.outcomes.outcomes_of_truth): the fraction inside.

Calibration: with --fit P..., the scale s of the sigmas that makes 95% of the fit participants' joint
coordinates |z| <= 1.96 s (the 95th percentile of |z| / 1.96) is reported, and the other participants are
scored with and without it (their outcomes again with `--set outputs.ci_sigma_scale=s`, from the outputs
stage). s is never fitted on the participants it is tested on.

Usage: .venv/bin/python benchmarks/bench_uncertainty.py [--resolution quarter] [--tests 10mwt tug 5xsts]
       [--participants 1 2 3 4] [--fit 1 2] [--method koopman] [--seed 0] [--keep DIR] [--json FILE]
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
from pipeline.simulator.recorder import simulate_recording

ROOT = Path(__file__).resolve().parents[1]
Z95 = 1.96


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


def joint_z(recording_dir: Path, out: Path) -> tuple[np.ndarray, dict]:
    """(K, 7, 3) normalised errors of the graph stage's joints against truth, and the graph's timings."""
    recording = load_recording(recording_dir)
    graph = load_stage(out, "graph")
    if "joint_sigma_m" not in graph.arrays:
        raise SystemExit(f"bench: {out} has no graph joint sigmas (method {graph.header.get('method')})")
    t = np.asarray(graph.arrays["t_s"], dtype=float)
    error = np.asarray(graph.arrays["joints_m"]) - truth_at(recording.truth.joints, t)
    return error / np.asarray(graph.arrays["joint_sigma_m"]), graph.header.get("timings_s", {})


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


def coverage(z: np.ndarray, scale: float = 1.0) -> float:
    ok = np.isfinite(z)
    return round(float(np.mean(np.abs(z[ok]) <= Z95 * scale)), 4)


def joint_summary(zs: list[np.ndarray], scale: float = 1.0) -> dict:
    z = np.concatenate([v.reshape(-1, 7, 3) for v in zs])
    return {"coverage": coverage(z, scale), "per_joint": {name: coverage(z[:, j], scale)
                                                          for j, name in enumerate(JOINTS)},
            "median_abs_z": round(float(np.nanmedian(np.abs(z))), 3), "n": int(np.isfinite(z).sum())}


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
    parser.add_argument("--resolution", choices=tuple(RESOLUTIONS), default="quarter")
    parser.add_argument("--tests", nargs="+", default=["10mwt", "tug", "5xsts"])
    parser.add_argument("--participants", nargs="+", type=int, default=[1, 2, 3, 4])
    parser.add_argument("--fit", nargs="*", type=int, default=[1, 2],
                        help="participants the sigma scale is fitted on (the others test it); none: no fit")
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
            z, timings = joint_z(recording, out)
            rows = outcome_rows(recording, out)
            recordings[name] = {"participant": participant, "test": test, "z": z, "rows": rows,
                                "marginals_s": timings.get("marginals"), "graph_total_s": timings.get("total"),
                                "solve_s": sum(timings.get(k, 0.0) for k in ("linearize", "solve", "error")),
                                "keyframes": int(z.shape[0]), "wall_s": round(wall, 1)}
            r = recordings[name]
            print(f"{name:<10} joints {coverage(z):.3f} in +-1.96 sigma  outcomes "
                  f"{sum(x.get('covered', False) for x in rows)}/{sum('covered' in x for x in rows)} covered  "
                  f"marginals {r['marginals_s'] or 0:.2f} s / solve {r['solve_s']:.2f} s ({r['keyframes']} kf)",
                  flush=True)
    everyone = list(recordings.values())
    result = {"benchmark": "uncertainty", "resolution": args.resolution, "method": args.method,
              "seed": args.seed, "work": str(work),
              "joints": joint_summary([r["z"] for r in everyone]),
              "outcomes": outcome_summary([row for r in everyone for row in r["rows"]]),
              "timing": {"marginals_s": round(sum(r["marginals_s"] or 0 for r in everyone), 2),
                         "solve_s": round(sum(r["solve_s"] for r in everyone), 2),
                         "keyframes": sum(r["keyframes"] for r in everyone)},
              "recordings": {n: {k: v for k, v in r.items() if k != "z"} for n, r in recordings.items()}}
    fit = [r for r in everyone if r["participant"] in args.fit]
    test = [r for r in everyone if r["participant"] not in args.fit]
    if fit and test:
        z_fit = np.concatenate([r["z"].ravel() for r in fit])
        scale = float(np.nanpercentile(np.abs(z_fit), 95) / Z95)
        rows = []
        for r in test:
            name = f"{r['test']}-p{r['participant']}"
            out = work / f"out-{name}-{args.method}-scaled"  # its own folder: the unscaled outputs stay
            if not (out / "stages").is_dir():  # the whole folder: its record of what koopgait wrote too
                shutil.copytree(work / f"out-{name}-{args.method}", out)
            run(work / name, out, noise, args.method, ["--from", "outputs", "--set",
                                                       f"outputs.ci_sigma_scale={scale:.4f}"])
            rows += outcome_rows(work / name, out)
        result["calibration"] = {
            "fit_participants": args.fit, "scale": round(scale, 3),
            "test_joints": joint_summary([r["z"] for r in test]),
            "test_joints_scaled": joint_summary([r["z"] for r in test], scale),
            "test_outcomes": outcome_summary([row for r in test for row in r["rows"]]),
            "test_outcomes_scaled": outcome_summary(rows)}
    j, o = result["joints"], result["outcomes"]
    print(f"\njoint coordinates in +-1.96 sigma: {j['coverage']:.3f} (n {j['n']}, median |z| {j['median_abs_z']})")
    print("  per joint: " + ", ".join(f"{k} {v:.3f}" for k, v in j["per_joint"].items()))
    print(f"outcomes whose truth lies in ci95: {o['coverage']} (n {o['n']}, {o['without_interval']} without one)")
    for m, v in o["by_method"].items():
        print(f"  {m}: {v['coverage']:.3f} (n {v['n']})")
    t = result["timing"]
    print(f"marginals {t['marginals_s']:.1f} s against the solve's {t['solve_s']:.1f} s over {t['keyframes']} keyframes")
    if "calibration" in result:
        c = result["calibration"]
        print(f"scale fitted on participants {c['fit_participants']}: {c['scale']:.3f}; on the others: joints "
              f"{c['test_joints']['coverage']:.3f} -> {c['test_joints_scaled']['coverage']:.3f}, outcomes "
              f"{c['test_outcomes']['coverage']} -> {c['test_outcomes_scaled']['coverage']}")
    if args.json:
        args.json.write_text(json.dumps(result, indent=2, default=float) + "\n")


if __name__ == "__main__":
    main()
