"""Accuracy with fewer IMUs (issue 5, item 5): one method with 4, 2 (shanks only) and 0 IMUs on simulated
10MWT and TUG recordings of several participants, every IMU set from the same perception artifact.

Usage: .venv/bin/python benchmarks/bench_sensors.py [--tests 10mwt tug] [--participants 1 2 3] [--seed 0]
       [--method koopman] [--keep DIR] [--json FILE]
Prints, per test and IMU set, pooled over the participants (pipeline.outputs.evaluate.scores, as `koopgait
evaluate` scores): the skeleton form error median / p95 / max and the centroid depth RMSE per distance bin,
and the init + graph wall time. The IMUs are chosen with `fusion.imus` (`koopgait run --imus`); with fewer
than four the graph also has no contact factors, because the contact classifier reads all four.
Recordings are simulated at full resolution into DIR/{test}-p{participant}/clean (benchmarks/_cache.py: one
--keep folder serves bench_methods.py, and bench_faults.py --resolution full).
"""

from __future__ import annotations

import argparse
import json
import platform
import tempfile
from pathlib import Path

from _cache import cached_perception, fuse, graph_samples

from pipeline.outputs.evaluate import scores
from pipeline.core.records import IMU_SENSORS
from pipeline.sources import open_recording

IMU_SETS = {"4": IMU_SENSORS, "2 (shanks)": ("r_shank", "l_shank"), "0": ()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tests", nargs="+", default=["10mwt", "tug"])
    parser.add_argument("--participants", nargs="+", type=int, default=[1, 2, 3])
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--method", default="koopman", choices=("baseline", "koopman"))
    parser.add_argument("--keep", type=Path, help="keep recordings and outputs here (reused by a rerun)")
    parser.add_argument("--json", type=Path)
    args = parser.parse_args()
    work = args.keep or Path(tempfile.mkdtemp(prefix="koopgait-bench-sensors-"))
    pooled: dict[tuple[str, str], list] = {}
    runs = []
    for test in args.tests:
        for participant in args.participants:
            name = f"{test}-p{participant}"
            clean, base = cached_perception(work, test, participant, args.seed)
            recording = open_recording(clean)
            for label, sensors in IMU_SETS.items():
                graph, wall = fuse(clean, base, work / name / f"sensors-{label.split()[0]}",
                                   [f"fusion.method={args.method}", f"fusion.imus=[{', '.join(sensors)}]"])
                sample = graph_samples(graph, recording)
                pooled.setdefault((test, label), []).append(sample)
                mine = scores([sample])
                runs.append({"recording": name, "imus": label, "wall_s": round(wall, 1), **mine})
                f = mine["form_error_m"]
                print(f"{name:<10} {label:<11} form {100 * f['median']:.2f} / {100 * f['p95']:.2f} / "
                      f"{100 * f['max']:.2f} cm  {_bins(mine)}  {wall:.1f} s", flush=True)
    summary = {f"{test} {label}": scores(group) for (test, label), group in pooled.items()}
    print(f"\npooled over participants {args.participants} (seed {args.seed}), method {args.method}")
    for key, s in summary.items():
        f = s["form_error_m"]
        print(f"{key:<18} form {100 * f['median']:.2f} / {100 * f['p95']:.2f} / {100 * f['max']:.2f} cm  {_bins(s)}")
    if args.json:
        args.json.write_text(json.dumps({
            "benchmark": "sensors", "method": args.method, "seed": args.seed, "tests": args.tests,
            "participants": args.participants, "runs": runs, "summary": summary, "work": str(work),
            "machine": f"{platform.machine()}, {platform.processor() or 'cpu'}, python {platform.python_version()}",
        }, indent=2))


def _bins(s: dict) -> str:
    """Centroid depth RMSE per distance bin, in cm."""
    return "  ".join(f"{name} {100 * b['depth_rmse_m']:.1f}" for name, b in s["bins"].items()
                     if b["depth_rmse_m"] is not None)


if __name__ == "__main__":
    main()
