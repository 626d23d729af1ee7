"""The built-in detector's speed and detection rate on a real clip (default data/media/walking.mp4),
each frame resized to 848x480 (the D435 stream the brief sizes for), and what detecting on every n-th
frame only (perception.detector.every_n_frames, the joints interpolated between) costs in accuracy.

    python benchmarks/bench_keypoints.py [VIDEO] [--every 1 2 3] [--json]

Per setting: ms per frame (the detector's time over the clip after its first frame / those frames; median
and p90 of the detected frames' own times), the first frame's time apart (it starts the model's
interpreters: once per recording, like the model's loading), the detection rate, and on the frames not
detected the pixel distance of the interpolated joints from every-frame detection (median, p95; joints seen
by both). The clip is 10 fps: at
a camera's 30 fps the motion between frames, and so the interpolation error, is about a third of this.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import time
from pathlib import Path

import numpy as np


def timed_detections(frames: list[np.ndarray], config) -> tuple[list[np.ndarray], list[float], float]:
    """Every frame's joints as detect_frames gives them, the detector's time per detected frame (the first
    frame's first), and the whole time."""
    from perception.detector import interpolated, open_detector

    stride, out, times = config.every_n_frames, [], []
    with open_detector(config) as detector:
        start = time.perf_counter()  # the model's loading left out: once per recording
        for i, rgb in enumerate(frames):
            if i % stride == 0 or i == len(frames) - 1:
                t = time.perf_counter()
                out.append(detector.detect(rgb))
                times.append(time.perf_counter() - t)
            else:
                out.append(None)
    return interpolated(out), times, time.perf_counter() - start


def main() -> None:
    import cv2

    from perception.detector import read_video
    from pipeline.core.config import DetectorConfig

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("video", type=Path, nargs="?",
                        default=Path(__file__).resolve().parents[1] / "data" / "media" / "walking.mp4")
    parser.add_argument("--every", type=int, nargs="+", default=[1, 2], help="every_n_frames settings to time")
    parser.add_argument("--json", action="store_true", help="print the result as JSON")
    args = parser.parse_args()
    frames = [cv2.resize(f, (848, 480)) for f in read_video(args.video)[0]]
    reference = None
    results = []
    for n in sorted(set([1] + args.every)):
        detections, times, total = timed_detections(frames, dataclasses.replace(DetectorConfig(), every_n_frames=n))
        result = {"every_n_frames": n, "frames": len(frames),
                  "ms_per_frame": 1e3 * (total - times[0]) / (len(frames) - 1),
                  "ms_first_frame": 1e3 * times[0],
                  "ms_per_detection_median": 1e3 * float(np.median(times[1:])),
                  "ms_per_detection_p90": 1e3 * float(np.percentile(times[1:], 90)),
                  "detection_rate": float(np.mean([len(d) > 0 for d in detections])),
                  "load_average_1min": os.getloadavg()[0], "cpus": os.cpu_count()}
        if n == 1:
            reference = detections
        else:
            error = [np.linalg.norm(d[0, :, :2] - r[0, :, :2], axis=-1)[(d[0, :, 2] > 0) & (r[0, :, 2] > 0)]
                     for i, (d, r) in enumerate(zip(detections, reference))
                     if i % n and i != len(frames) - 1 and len(d) and len(r)]
            error = np.concatenate(error) if error else np.zeros(0)
            result |= {"interpolated_px_median": float(np.median(error)) if error.size else None,
                       "interpolated_px_p95": float(np.percentile(error, 95)) if error.size else None}
        if n in args.every:
            results.append(result)
    for result in results:
        print(json.dumps(result) if args.json else "\n".join(f"{k:<26} {v}" for k, v in result.items()) + "\n")


if __name__ == "__main__":
    main()
