"""The four methods of the paper's comparison on one simulated recording, from one perception artifact.

Usage: .venv/bin/python benchmarks/bench_methods.py [--test 10mwt] [--participant 1] [--seed 0] [--imus ...]
       [--json FILE]
Prints form error (median/p95/max), sudden jumps, and per distance bin the centroid depth RMSE and jitter.
"""

from __future__ import annotations

import argparse
import json
import shutil
import tempfile
import time
from pathlib import Path

from pipeline.config import load_config
from pipeline.evaluate import evaluate_estimate
from pipeline.run import process_recording
from pipeline.sources import open_recording
from pipeline.simulator.recorder import simulate_recording
from pipeline.stages import load_stage

METHODS = ("vision", "ekf", "baseline", "koopman")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--test", default="10mwt")
    parser.add_argument("--participant", type=int, default=1)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--imus", default="r_thigh,r_shank,l_thigh,l_shank", help="comma-separated, or 'none'")
    parser.add_argument("--json", type=Path)
    args = parser.parse_args()
    imus = [] if args.imus == "none" else args.imus.split(",")
    results = {}
    with tempfile.TemporaryDirectory() as tmp:
        rec = Path(tmp) / "rec"
        simulate_recording(rec, args.test, args.participant, args.seed, load_config().simulator)
        recording = open_recording(rec)
        base = Path(tmp) / "base"
        process_recording(rec, base, load_config(), to_stage="perception")
        for method in METHODS:
            out = Path(tmp) / method
            (out / "stages").mkdir(parents=True)
            shutil.copy(base / "stages" / "perception.npz", out / "stages" / "perception.npz")
            config = load_config(None, [f"fusion.method={method}", f"fusion.imus=[{', '.join(imus)}]"])
            start = time.perf_counter()
            process_recording(rec, out, config, from_stage="init", to_stage="graph")
            graph = load_stage(out, "graph")
            scores = evaluate_estimate(graph.arrays["t_s"], graph.arrays["joints_m"], recording.truth.joints,
                                       recording.meta.camera_pose)
            scores["seconds_init_graph"] = time.perf_counter() - start
            results[method] = scores
    print(f"{args.test} participant {args.participant} seed {args.seed}, IMUs: {args.imus}")
    for method, s in results.items():
        f = s["form_error_m"]
        bins = "  ".join(f"{name}: rmse {100 * b['depth_rmse_m']:.1f} jitter {100 * b['jitter_p95_m']:.1f} cm"
                         for name, b in s["bins"].items() if b["depth_rmse_m"] is not None)
        print(f"{method:<9} form {100 * f['median']:.1f} / {100 * f['p95']:.1f} / {100 * f['max']:.1f} cm, "
              f"jumps {s['jumps']}, {s['seconds_init_graph']:.1f} s | {bins}")
    if args.json:
        args.json.write_text(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
