"""Simulation speed: wall time to simulate a ~20 s 10MWT (participant 2) at full D435 resolution.

Usage: .venv/bin/python benchmarks/bench_simulate.py [--repeat N] [--json FILE]
Target (issue 2): a 20 s 10MWT in no more than 60 s on the 2-core development machine.
"""

from __future__ import annotations

import argparse
import json
import platform
import tempfile
import time
from pathlib import Path

import numpy as np

from pipeline.core.config import load_config
from pipeline.simulator.recorder import simulate_recording


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--participant", type=int, default=2)
    parser.add_argument("--json", type=Path)
    args = parser.parse_args()
    config = load_config().simulator
    times, duration = [], None
    for k in range(args.repeat):
        with tempfile.TemporaryDirectory() as tmp:
            start = time.perf_counter()
            summary = simulate_recording(Path(tmp) / "rec", "10mwt", args.participant, k, config)
            times.append(time.perf_counter() - start)
            duration = summary.duration_s
    result = {
        "benchmark": "simulate 10mwt", "participant": args.participant, "recording_s": round(duration, 2),
        "wall_s": [round(t, 2) for t in times], "median_wall_s": round(float(np.median(times)), 2),
        "wall_per_recording_s": round(float(np.median(times)) / duration, 3),
        "machine": f"{platform.machine()}, {platform.processor() or 'cpu'}, python {platform.python_version()}",
    }
    print(json.dumps(result, indent=2))
    if args.json:
        args.json.write_text(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
