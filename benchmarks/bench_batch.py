"""Batch speed-up: wall time of a batch of small recordings on 2 local worker processes against 1.

Usage: .venv/bin/python benchmarks/bench_batch.py [--recordings 8] [--test 5xsts] [--method koopman]
       [--repeat 1] [--json FILE]
Target (issue 6): wall(2 workers) / wall(1 worker) <= 0.6 for 8 recordings. The recordings are simulated at
quarter resolution (212 x 120 px, fx 106 px; the depth noise model scaled to match) so a run takes minutes.
The machine's load average is reported with every run: on a shared machine the ratio says little without it.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import platform
import resource
import tempfile
import time
from pathlib import Path

from pipeline.batch import run_batch
from pipeline.core.config import load_config
from pipeline.simulator.recorder import simulate_recording

TINY = ["simulator.camera.width_px=212", "simulator.camera.height_px=120",
        "simulator.camera.fx_px=106", "simulator.camera.fy_px=106"]

log = logging.getLogger("bench_batch")


def _noise_file(folder: Path) -> Path:
    """The packaged noise model at quarter resolution (fx 106 px)."""
    from perception.noise import load_noise_model, save_noise_model

    path = folder / "noise.yaml"
    save_noise_model(load_noise_model().for_focal_length(106), path)
    return path


def _children_cpu_s() -> float:
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return usage.ru_utime + usage.ru_stime


def _timed_batch(recordings: Path, out: Path, overrides: list[str], workers: int) -> dict:
    """One batch; cpu_s / wall_s is the number of cores the workers got on average."""
    load_before, cpu_before = os.getloadavg()[0], _children_cpu_s()
    start = time.perf_counter()
    result = run_batch(recordings, out, overrides=overrides, workers=workers)
    wall = time.perf_counter() - start
    if result.failed or len(result.done) != len(result.recordings):
        raise RuntimeError(f"the batch did not finish every recording: {result.failed}")
    cpu = _children_cpu_s() - cpu_before  # the pool's workers have exited and been waited for
    return {"workers": workers, "wall_s": round(wall, 2), "worker_cpu_s": round(cpu, 2),
            "cores_used": round(cpu / wall, 2), "load_1min_before": round(load_before, 2),
            "load_1min_after": round(os.getloadavg()[0], 2),
            "recording_s": [round(r.seconds, 2) for r in result.recordings]}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--recordings", type=int, default=8)
    parser.add_argument("--test", default="5xsts", choices=("10mwt", "tug", "5xsts", "gait4m", "free"))
    parser.add_argument("--method", default="koopman", choices=("vision", "ekf", "baseline", "koopman"))
    parser.add_argument("--repeat", type=int, default=1, help="alternate 1- and 2-worker runs this many times")
    parser.add_argument("--json", type=Path)
    args = parser.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    logging.getLogger("pipeline").setLevel(logging.WARNING)
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        config = load_config(None, TINY).simulator
        start = time.perf_counter()
        for participant in range(1, args.recordings + 1):
            simulate_recording(tmp / "recordings" / f"p{participant:02d}", args.test, participant, 0, config)
        log.info("simulated %d %s recordings in %.1f s", args.recordings, args.test, time.perf_counter() - start)
        overrides = [f"perception.depth.noise_model={_noise_file(tmp)}", f"fusion.method={args.method}"]
        runs = []
        for k in range(args.repeat):
            for workers in (1, 2):
                runs.append(_timed_batch(tmp / "recordings", tmp / f"out-{k}-{workers}", overrides, workers))
                log.info("%d worker(s): %.1f s", workers, runs[-1]["wall_s"])
    one = [r["wall_s"] for r in runs if r["workers"] == 1]
    two = [r["wall_s"] for r in runs if r["workers"] == 2]
    result = {
        "benchmark": "batch 2 workers vs 1", "recordings": args.recordings, "test": args.test,
        "method": args.method, "runs": runs, "ratio_2_over_1": round(min(two) / min(one), 3), "target": 0.6,
        "cpus": os.cpu_count(),
        "machine": f"{platform.machine()}, {platform.processor() or 'cpu'}, python {platform.python_version()}",
    }
    print(json.dumps(result, indent=2))
    if args.json:
        args.json.write_text(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
