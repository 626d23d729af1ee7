"""End-to-end speed of `koopgait run` against real time (issue 6).

Usage: .venv/bin/python benchmarks/bench_end_to_end.py [--participant 1] [--seed 0] [--repeat 1] [--json FILE]
Target: processing time / recording duration <= 0.33 on a 20 s 10MWT (full 848 x 480 resolution), model
loading included. Each repeat runs `koopgait run REC --out OUT` as a fresh process (imports, artifact loading,
all four stages, every output file) and times it from the outside; the per-stage times come from its output.
The machine's load average is reported with every run.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from pipeline.core.config import load_config
from pipeline.core.recording import load_recording
from pipeline.simulator.recorder import simulate_recording


def timed_run(recording: Path, out: Path, method: str) -> dict:
    load = os.getloadavg()[0]
    start = time.perf_counter()
    done = subprocess.run([sys.executable, "-m", "pipeline.cli", "run", str(recording), "--out", str(out),
                           "--method", method], capture_output=True, text=True, check=True)
    wall = time.perf_counter() - start
    stages = {line.split()[0]: float(line.split()[1]) for line in done.stdout.splitlines()
              if len(line.split()) == 3 and line.split()[2] == "s"}
    return {"method": method, "wall_s": round(wall, 2), "stages_s": stages, "load_1min_before": round(load, 2),
            "load_1min_after": round(os.getloadavg()[0], 2)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--participant", type=int, default=1)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--repeat", type=int, default=1)
    parser.add_argument("--methods", default="koopman", help="comma-separated methods to time")
    parser.add_argument("--json", type=Path)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(prefix="bench-e2e-") as tmp:
        recording = Path(tmp) / "10mwt"
        simulate_recording(recording, "10mwt", args.participant, args.seed, load_config().simulator)
        duration = float(load_recording(recording).depth_t_s[-1] - load_recording(recording).depth_t_s[0])
        runs = []
        for method in args.methods.split(","):
            for i in range(args.repeat):
                run = timed_run(recording, Path(tmp) / f"out-{method}-{i}", method)
                run["realtime_factor"] = round(run["wall_s"] / duration, 3)
                runs.append(run)
                print(json.dumps(run), flush=True)
    result = {"recording": f"10mwt participant {args.participant} seed {args.seed}", "duration_s": round(duration, 2),
              "cores": os.cpu_count(), "python": platform.python_version(), "runs": runs}
    print(json.dumps(result, indent=2))
    if args.json:
        args.json.write_text(json.dumps(result, indent=2) + "\n")


if __name__ == "__main__":
    main()
