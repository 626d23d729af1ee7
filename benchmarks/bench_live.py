"""`koopgait live` against the offline runs of the same simulated recording: accuracy and latency.

Per recording (a simulated 10MWT, TUG or 5xSTS, made once in --keep DIR), three runs from the recording
itself: `koopgait run` (batch graph), `koopgait run` with fusion.graph.mode=fixed_lag (the fixed-lag graph on
the whole recording's perception), and `koopgait live` played back as fast as it goes (the causal perception
in blocks, then the same fixed-lag graph). Each is scored against the truth (form error median / p95 / max,
centroid depth RMSE per distance bin, the test's timed outcome against the truth's), with its wall time per
recorded second; live also with its latency per keyframe (frame arrival to its estimate leaving the window,
median and p95) and the window's own delay. `--realtime` plays the recording at its recorded speed instead
(the latency of a connected camera; the output is the same).

Usage: .venv/bin/python benchmarks/bench_live.py --keep DIR [--tests 10mwt tug 5xsts] [--participant 1]
       [--resolution quarter] [--realtime] [--json FILE]
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path

from _cache import simulated
from bench_faults import RESOLUTIONS, camera_overrides, noise_model_file, work_folder

from pipeline.core.config import load_config
from pipeline.core.stages import load_stage
from pipeline.live import live_session
from pipeline.outputs.evaluate import evaluate_estimate
from pipeline.outputs.outcomes import outcome_entry, truth_outcomes
from pipeline.run import process_recording
from pipeline.sources import open_recording

TIMED = {"10mwt": "gait_speed", "tug": "tug_time", "5xsts": "five_times_sit_to_stand_time"}


def scored(out: Path, recording, name: str) -> dict:
    graph = load_stage(out, "graph")
    s = evaluate_estimate(graph.arrays["t_s"], graph.arrays["joints_m"], recording.truth.joints,
                          recording.meta.camera_pose)
    outcomes = json.loads((out / "outcomes.json").read_text())
    truth = truth_outcomes(recording) or {}
    value, true = outcome_entry(outcomes, f"{name}.value"), outcome_entry(truth, f"{name}.value")
    return {"form_error_m": s["form_error_m"], "jumps": s["jumps"],
            "depth_rmse_m": {b: v["depth_rmse_m"] for b, v in s["bins"].items()},
            name: value, f"{name}_truth": true,
            f"{name}_error": None if value is None or true is None else value - true}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--keep", type=Path, help="work folder (recordings and runs); default a temporary one")
    parser.add_argument("--tests", nargs="+", default=["10mwt"], choices=sorted(TIMED))
    parser.add_argument("--participant", type=int, default=1)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--resolution", choices=sorted(RESOLUTIONS), default="quarter")
    parser.add_argument("--realtime", action="store_true", help="play the recording at its recorded speed")
    parser.add_argument("--json", type=Path)
    args = parser.parse_args()
    factor = RESOLUTIONS[args.resolution]
    work = work_folder(args.keep, "live")
    simulator = load_config(None, camera_overrides(factor)).simulator
    noise = noise_model_file(factor, work)
    base = [] if noise is None else [f"perception.depth.noise_model={noise}"]
    rows = {}
    for test in args.tests:
        clean = simulated(work / args.resolution, test, args.participant, args.seed, simulator)
        recording = open_recording(clean)
        duration = float(recording.depth_t_s[-1] - recording.depth_t_s[0])
        row = {"duration_s": duration}
        for run, overrides in (("batch", []), ("fixed_lag", ["fusion.graph.mode=fixed_lag"])):
            out = clean.parent / run
            start = time.perf_counter()
            process_recording(clean, out, load_config(None, base + overrides), overwrite=True)
            row[run] = scored(out, recording, TIMED[test]) | {
                "wall_per_recorded_s": (time.perf_counter() - start) / duration}
        out = clean.parent / ("live_realtime" if args.realtime else "live")
        start = time.perf_counter()
        summary = live_session(clean, out, load_config(None, base), realtime=args.realtime, overwrite=True,
                               printer=lambda line: None)
        row["live"] = scored(out, recording, TIMED[test]) | {
            "wall_per_recorded_s": (time.perf_counter() - start) / duration, "latency_s": summary.latency_s}
        rows[test] = row
        print(f"{test} (participant {args.participant}, seed {args.seed}, {args.resolution} resolution, "
              f"{duration:.1f} s):")
        for run in ("batch", "fixed_lag", "live"):
            r = row[run]
            f = r["form_error_m"]
            depth = " / ".join("-" if v is None else f"{100 * v:.1f}" for v in r["depth_rmse_m"].values())
            error = r[f"{TIMED[test]}_error"]
            print(f"  {run:<10} form {100 * f['median']:.1f} / {100 * f['p95']:.1f} / {100 * f['max']:.1f} cm; "
                  f"depth RMSE per bin {depth} cm; {TIMED[test]} {r[TIMED[test]]} (truth {r[TIMED[test] + '_truth']}, "
                  f"error {'-' if error is None else f'{error:+.3f}'}); {r['wall_per_recorded_s']:.2f} s per "
                  f"recorded s" + ("" if run != "live" else
                                   f"; latency median {1e3 * r['latency_s']['median_s']:.0f} ms, p95 "
                                   f"{1e3 * r['latency_s']['p95_s']:.0f} ms (window {1e3 * r['latency_s']['window_s']:.0f} ms)"))
    if args.json:
        args.json.write_text(json.dumps({"machine": platform.platform(), "args": vars(args) | {
            "keep": str(args.keep), "json": str(args.json)}, "rows": rows}, indent=2, default=str) + "\n")


if __name__ == "__main__":
    main()
