"""Clinical outcome errors of the full pipeline against the same outcomes computed from truth.

Simulates 10MWT x 3 participants, TUG x 2 and 5xSTS x 2 at full D435 resolution, runs `koopgait run`'s
stages (perception -> init -> graph, default config) and the outputs stage, and compares outcomes.json with
`clinical_outcomes` on truth/joints.csv + truth/contacts.csv. Other methods (--methods) re-run only the
graph stage from the same perception and init artifacts.

Usage: .venv/bin/python benchmarks/bench_outcomes.py [--methods koopman,baseline] [--json FILE] [--keep DIR]
Targets (issue 6): 10MWT gait speed <= 0.02 m/s, TUG time <= 0.3 s, 5xSTS time <= 0.5 s,
cadence <= 2 steps/min, step length <= 3 cm (largest absolute error over the recordings).
"""

from __future__ import annotations

import argparse
import json
import logging
import platform
import shutil
import tempfile
import time
from pathlib import Path

from pipeline.config import load_config
from pipeline.outcomes import clinical_outcomes
from pipeline.outputs import write_outputs
from pipeline.run import process_recording
from pipeline.simulator.recorder import simulate_recording
from pipeline.sources import open_recording

RECORDINGS = (("10mwt", 1), ("10mwt", 2), ("10mwt", 4), ("tug", 2), ("tug", 3), ("5xsts", 1), ("5xsts", 5))
TARGETS = {"gait_speed": 0.02, "tug_time": 0.3, "five_times_sit_to_stand_time": 0.5, "cadence": 2.0,
           "step_length": 0.03}
"""Largest acceptable |estimate - truth| per outcome, in the outcome's unit."""
REPORTED = (*TARGETS, "step_width", "step_time")


def _errors(estimate: dict, truth: dict) -> dict:
    rows = {}
    for key in REPORTED:
        if key in truth:
            value = estimate.get(key, {}).get("value")
            rows[key] = {"estimate": value, "truth": truth[key]["value"], "unit": truth[key]["unit"],
                         "error": None if value is None else round(value - truth[key]["value"], 4)}
    return rows


def _run_method(rec_dir: Path, base_out: Path, method: str, config_overrides: list[str]) -> tuple[dict, float]:
    """Outcomes of one method; the first method runs every stage, later ones only the graph."""
    out = base_out.parent / f"{base_out.name}-{method}"
    config = load_config(None, [*config_overrides, f"fusion.method={method}", "outputs.report=false"])
    start = time.perf_counter()
    if not (base_out / "stages" / "init.npz").exists():
        process_recording(rec_dir, base_out, config, to_stage="graph")
        shutil.copytree(base_out, out)
    else:
        (out / "stages").mkdir(parents=True)
        for stage in ("perception", "init"):
            shutil.copy(base_out / "stages" / f"{stage}.npz", out / "stages" / f"{stage}.npz")
        process_recording(rec_dir, out, config, from_stage="graph", to_stage="graph")
    write_outputs(open_recording(rec_dir), out, config)
    return json.loads((out / "outcomes.json").read_text()), time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--methods", default="koopman,baseline", help="comma-separated fusion methods")
    parser.add_argument("--json", type=Path)
    parser.add_argument("--keep", type=Path, help="keep the recordings and outputs in this folder")
    args = parser.parse_args()
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    methods = [m.strip() for m in args.methods.split(",") if m.strip()]
    root = args.keep or Path(tempfile.mkdtemp(prefix="bench-outcomes-"))
    sim_config = load_config().simulator
    results = []
    try:
        for test, participant in RECORDINGS:
            rec_dir = root / f"{test}-p{participant}"
            start = time.perf_counter()
            if not (rec_dir / "recording.yaml").exists():
                simulate_recording(rec_dir, test, participant, 0, sim_config)
            simulate_s = time.perf_counter() - start
            recording = open_recording(rec_dir)
            truth = recording.truth
            truth_outcomes = clinical_outcomes(truth.joints.t_s, truth.joints.joints_world_m, truth.joints.activity,
                                               test, recording.meta.course, truth.contacts, load_config().outputs)
            base_out = root / f"{test}-p{participant}-out"
            for method in methods:
                estimate, wall = _run_method(rec_dir, base_out, method, [])
                row = {"test": test, "participant": participant, "method": method, "simulate_s": round(simulate_s, 1),
                       "pipeline_s": round(wall, 1), "outcomes": _errors(estimate, truth_outcomes),
                       "notes": estimate.get("notes", [])}
                results.append(row)
                logging.getLogger("bench").warning("%s p%d %s: %s", test, participant, method,
                                                   {k: v["error"] for k, v in row["outcomes"].items()})
    finally:
        if args.keep is None:
            shutil.rmtree(root, ignore_errors=True)
    summary = {}
    for method in methods:
        summary[method] = {}
        for key, target in TARGETS.items():
            errors = [r["outcomes"][key]["error"] for r in results if r["method"] == method and key in r["outcomes"]]
            missing = sum(e is None for e in errors)
            finite = [abs(e) for e in errors if e is not None]
            worst = max(finite) if finite else None
            summary[method][key] = {"target": target, "max_abs_error": worst, "n": len(errors), "missing": missing,
                                    "pass": bool(finite) and missing == 0 and worst <= target}
    report = {"benchmark": "clinical outcomes vs truth", "recordings": [f"{t} p{p}" for t, p in RECORDINGS],
              "summary": summary, "results": results,
              "machine": f"{platform.machine()}, {platform.processor() or 'cpu'}, python {platform.python_version()}"}
    text = json.dumps(report, indent=2)
    print(text)
    if args.json:
        args.json.write_text(text)


if __name__ == "__main__":
    main()
