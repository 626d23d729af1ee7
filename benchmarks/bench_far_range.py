"""Far range: the centroid depth of simulated 10MWTs per recording, where the camera's depth thins out and ends.

Every recording is simulated (pipeline.simulator), its perception made once, and the graph fused from that
artifact with the built-in config plus --set overrides (benchmarks/_cache.py), so one suspect at a time can be
switched off. Recordings: the suite's 10MWTs (participants 1001-1006 at seed 0, as `koopgait bench`
simulates them) and NEW, six more seeds. Per recording it prints the centroid depth RMSE 7-10 m and past
10 m (pipeline.outputs.evaluate.scores), the signed bias and RMSE per 1 m bin of the truth's depth from 8 m
on (estimate minus truth along the camera axis: negative is too near), the centroid's lag past 12 m
(evaluate.centroid_lag_s: positive, the estimate matches the truth of that much earlier) and the graph's
thighs and shanks, their summed length against the truth's (negative: short).

Usage: .venv/bin/python benchmarks/bench_far_range.py --keep DIR [--recordings suite new] [--only 1005]
       [--resolution full] [--label NAME] [--set fusion.graph.KEY=VALUE ...]
       [--simulate-set simulator.KEY=VALUE ...] [--json FILE]
--simulate-set changes the simulated sensors (e.g. simulator.keypoints.joint_offset_m=0: keypoints without the
markerless hip and knee bias), to tell the estimator's share of an error from the sensors'; such recordings
go to folders of their own (s{seed}-sim{hash of the overrides}). A --set of perception.KEY remakes the
perception with it (into perception-{hash} beside the recording); the others apply to init and the graph.
Targets: past 10 m <= 10 cm and 7-10 m <= 5 cm on every recording; no bias past 12 m beyond 3 cm.
The perception here uses the packaged depth noise model (`koopgait bench` calibrates its own on a wall scene
first), so the numbers can differ slightly from the suite's.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import platform
from pathlib import Path

import numpy as np
from _cache import cached_perception, fuse, graph_samples
from bench_faults import RESOLUTIONS, camera_overrides, noise_model_file, work_folder

from pipeline.core.config import load_config
from pipeline.core.errors import KoopgaitError
from pipeline.core.skeleton import LINK_NAMES, inverse_kinematics
from pipeline.outputs.evaluate import centroid_lag_s, depth_bias, scores
from pipeline.sources import open_recording

SUITE = tuple((p, 0) for p in (1001, 1002, 1003, 1004, 1005, 1006))
"""(participant, seed) of the suite's 10MWTs (pipeline.bench.SUITES["full"])."""
NEW = ((5, 2024), (1001, 1), (1002, 2), (1003, 3), (1004, 4), (1006, 6))
"""(participant, seed) of six more 10MWTs, none of them in the suite."""
BIAS_EDGES_M = (8.0, 9.0, 10.0, 11.0, 12.0, 13.0)
LAG_FROM_M = 12.0
TARGETS_M = {"7-10 m": 0.05, "10+ m": 0.10}
BIAS_TARGET_M = 0.03
"""The largest |bias| allowed in a bin past 12 m."""
LEGS = [i for i, name in enumerate(LINK_NAMES) if "thigh" in name or "shank" in name]


def legs_error(lengths_m: np.ndarray, truth_joints_m: np.ndarray) -> float:
    """The thighs' and shanks' summed length against the truth's (its median per link), as a fraction
    (negative: short)."""
    true_m = inverse_kinematics(truth_joints_m)[2]
    return float(lengths_m[LEGS].sum() / true_m[LEGS].sum() - 1.0)


def score(graph, recording) -> dict:
    """The far-range numbers of one fused graph artifact against its recording's truth."""
    sample = graph_samples(graph, recording)
    bins = scores([sample])["bins"]
    pose = recording.meta.camera_pose
    return {"rmse_m": {name: bins[name]["depth_rmse_m"] for name in TARGETS_M},
            "legs_error": legs_error(graph.arrays["lengths_m"], recording.truth.joints.joints_world_m),
            "bias": depth_bias([sample], BIAS_EDGES_M),
            "lag_s": centroid_lag_s(graph.arrays["t_s"], graph.arrays["joints_m"], recording.truth.joints, pose,
                                    LAG_FROM_M),
            "form_median_m": float(np.nanmedian(sample.form_m))}


def meets(row: dict) -> bool:
    far = [b["bias_m"] for lo, b in zip(BIAS_EDGES_M, row["bias"].values()) if lo >= LAG_FROM_M and b["bias_m"] is not None]
    return (all(row["rmse_m"][k] is not None and row["rmse_m"][k] <= t for k, t in TARGETS_M.items())
            and all(abs(b) <= BIAS_TARGET_M for b in far))


def _hash(overrides: list[str]) -> str:
    return hashlib.sha1(" ".join(overrides).encode()).hexdigest()[:8]


def _cm(value) -> str:
    return "   -" if value is None else f"{100 * value:5.1f}"


def line(name: str, row: dict) -> str:
    bias = " ".join(_cm(b["bias_m"]) for b in row["bias"].values())
    lag = "-" if row["lag_s"] is None else f"{1000 * row['lag_s']:.0f} ms"
    return (f"{name:<16} 7-10 m {_cm(row['rmse_m']['7-10 m'])}  10+ m {_cm(row['rmse_m']['10+ m'])} cm  "
            f"bias {bias} cm  lag {lag:>7}  form {_cm(row['form_median_m'])} cm  legs {100 * row['legs_error']:+.1f}%  "
            f"{row['wall_s']:.0f} s  {'met' if meets(row) else 'NOT met'}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--keep", type=Path, help="keep recordings and runs here (a rerun reuses them)")
    parser.add_argument("--recordings", nargs="+", choices=("suite", "new"), default=["suite", "new"])
    parser.add_argument("--only", nargs="+", type=int, help="only these participants")
    parser.add_argument("--resolution", choices=tuple(RESOLUTIONS), default="full")
    parser.add_argument("--label", default="default", help="name of the fused run folder (far-LABEL)")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                        help="config override of the fused graph, or of the perception (repeatable)")
    parser.add_argument("--simulate-set", dest="sim_overrides", action="append", default=[], metavar="KEY=VALUE",
                        help="config override of the simulator (repeatable)")
    parser.add_argument("--json", type=Path)
    args = parser.parse_args()

    try:  # a bad override stops here, before minutes of simulation
        load_config(None, args.overrides)
        load_config(None, args.sim_overrides)
    except KoopgaitError as exc:
        raise SystemExit(f"bench_far_range: {exc}") from None
    factor = RESOLUTIONS[args.resolution]
    work = work_folder(args.keep, "far-range")
    noise = noise_model_file(factor, work)
    sim = (camera_overrides(factor) if factor > 1 else []) + args.sim_overrides
    variant = f"-sim{_hash(args.sim_overrides)}" if args.sim_overrides else ""
    perception = [f"perception.depth.noise_model={noise}"] if noise else []
    perceived = [o for o in args.overrides if o.startswith("perception.")]
    perception_folder = "perception" + (f"-{_hash(perceived)}" if perceived else "")
    chosen = [r for group in args.recordings for r in {"suite": SUITE, "new": NEW}[group]
              if args.only is None or r[0] in args.only]
    rows = {}
    print(f"bias bins (m): {', '.join(f'{e:g}' for e in BIAS_EDGES_M)}+; lag past {LAG_FROM_M:g} m; "
          f"overrides: {' '.join(args.overrides) or '(none)'}; "
          f"simulator: {' '.join(args.sim_overrides) or '(built-in)'}")
    for participant, seed in chosen:
        folder = work / ((f"s{seed}" if factor == 1 else f"{args.resolution}-s{seed}") + variant)
        clean, base = cached_perception(folder, "10mwt", participant, seed, load_config(None, sim).simulator,
                                        [*perception, *perceived], perception_folder)
        graph, wall = fuse(clean, base, clean.parent / f"far-{args.label}", [*perception, *args.overrides])
        name = f"p{participant} s{seed}"
        rows[name] = {"wall_s": round(wall, 1), **score(graph, open_recording(clean))}
        print(line(name, rows[name]), flush=True)
    print(f"{sum(map(meets, rows.values()))}/{len(rows)} recordings meet every target")
    if args.json:
        args.json.write_text(json.dumps({"benchmark": "far_range", "resolution": args.resolution,
                                         "overrides": args.overrides, "simulator_overrides": args.sim_overrides,
                                         "rows": rows, "work": str(work),
                                         "machine": f"{platform.machine()}, python {platform.python_version()}"},
                                        indent=2))


if __name__ == "__main__":
    main()
