"""End-to-end speed of `koopgait run` against real time.

Usage: .venv/bin/python benchmarks/bench_end_to_end.py [--participant 1] [--seed 0] [--repeat 1] [--detection]
       [--json FILE]
Target: processing time / recording duration <= 0.33 on a 20 s 10MWT (full 848 x 480 resolution), model
loading included. Each repeat runs `koopgait run REC --out OUT` as a fresh process (imports, artifact loading,
all stages from perception, every output file) and times it from the outside; the per-stage times come from
its output. The machine's load average is reported with every run.

--detection adds the keypoints stage: the simulator renders no images a detector could see, so it is timed
on real ones, as many as the recording has frames: data/media/walking.mp4 (a real person) resized to
848 x 480 and played back and forth, written to a video and given to `koopgait keypoints` (a fresh process,
timed from outside). The real-time factor with detection is (keypoints + run) / duration.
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

ROOT = Path(__file__).resolve().parents[1]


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


def real_frames_video(n_frames: int, rate_hz: float, path: Path) -> Path:
    """A video of n_frames 848x480 frames of data/media/walking.mp4, played forwards and backwards."""
    import cv2
    import numpy as np

    from perception.detector import read_video

    clip, _ = read_video(ROOT / "data" / "media" / "walking.mp4")
    order = np.r_[np.arange(len(clip)), np.arange(len(clip) - 2, 0, -1)]
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), rate_hz, (848, 480))
    try:
        for i in range(n_frames):
            frame = cv2.resize(clip[order[i % len(order)]], (848, 480), interpolation=cv2.INTER_LINEAR)
            writer.write(cv2.cvtColor(frame, cv2.COLOR_RGB2BGR))
    finally:
        writer.release()
    return path


def timed_keypoints(video: Path, out: Path) -> dict:
    load = os.getloadavg()[0]
    start = time.perf_counter()
    done = subprocess.run([sys.executable, "-m", "pipeline.cli", "keypoints", str(video), "--out", str(out)],
                          capture_output=True, text=True, check=True)
    return {"keypoints_wall_s": round(time.perf_counter() - start, 2), "keypoints_printed": done.stdout.strip(),
            "keypoints_load_1min_before": round(load, 2)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--participant", type=int, default=1)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--repeat", type=int, default=1)
    parser.add_argument("--methods", default="koopman", help="comma-separated methods to time")
    parser.add_argument("--detection", action="store_true",
                        help="also time the keypoints stage on as many real frames (see the docstring)")
    parser.add_argument("--json", type=Path)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(prefix="bench-e2e-") as tmp:
        recording = Path(tmp) / "10mwt"
        simulate_recording(recording, "10mwt", args.participant, args.seed, load_config().simulator)
        t_s = load_recording(recording).depth_t_s
        duration = float(t_s[-1] - t_s[0])
        video = real_frames_video(len(t_s), len(t_s) / duration, Path(tmp) / "real.mp4") if args.detection else None
        runs = []
        for method in args.methods.split(","):
            for i in range(args.repeat):
                run = timed_run(recording, Path(tmp) / f"out-{method}-{i}", method)
                run["realtime_factor"] = round(run["wall_s"] / duration, 3)
                if video is not None:
                    run |= timed_keypoints(video, Path(tmp) / f"kp-{method}-{i}")
                    run["keypoints_ms_per_frame"] = round(1000 * run["keypoints_wall_s"] / len(t_s), 1)
                    run["realtime_factor_with_detection"] = round((run["wall_s"] + run["keypoints_wall_s"])
                                                                  / duration, 3)
                runs.append(run)
                print(json.dumps(run), flush=True)
    result = {"recording": f"10mwt participant {args.participant} seed {args.seed}", "duration_s": round(duration, 2),
              "cores": os.cpu_count(), "python": platform.python_version(), "runs": runs}
    print(json.dumps(result, indent=2))
    if args.json:
        args.json.write_text(json.dumps(result, indent=2) + "\n")


if __name__ == "__main__":
    main()
