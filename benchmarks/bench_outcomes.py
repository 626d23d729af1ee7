"""Clinical outcome errors of the full pipeline against the same outcomes computed from truth.

Simulates 10MWT x 3 participants, TUG x 2 and 5xSTS x 2 at full D435 resolution, runs `koopgait run`'s
stages (perception -> init -> graph, default config) and the outputs stage, and compares outcomes.json with
`clinical_outcomes` on truth/joints.csv + truth/contacts.csv. Other methods (--methods) re-run only the
graph stage from the same perception and init artifacts.

With --rescore DIR it simulates and runs nothing: it recomputes the outcomes of every recording of an
existing `koopgait bench` output DIR (DIR/recordings, DIR/runs/<name>/<method>/stages, DIR/config.yaml)
with the current outcome code, estimate and truth alike, to measure a change of the outcome definitions.

Usage: .venv/bin/python benchmarks/bench_outcomes.py [--methods koopman,baseline] [--json FILE] [--keep DIR]
       .venv/bin/python benchmarks/bench_outcomes.py --rescore out/bench [--methods ...] [--json FILE]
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

import numpy as np

from pipeline.outputs.outcomes import truth_outcomes
from pipeline.core.config import load_config
from pipeline.outputs.stage import write_outputs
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
        process_recording(rec_dir, out, config, from_stage="graph", to_stage="graph",
                          overwrite=True)  # the copied artifacts are not in OUT's manifest
    write_outputs(open_recording(rec_dir), out, config)
    return json.loads((out / "outcomes.json").read_text()), time.perf_counter() - start


def _rescore(bench_dir: Path, methods: list[str], overrides: list[str]) -> list[dict]:
    """Outcome errors of every recording and method of a `koopgait bench` output, recomputed from its
    graph and init artifacts (outputs written into a scratch folder) and its recordings' truth, with
    the config `overrides` (outputs.* settings) applied to both."""
    config = load_config(bench_dir / "config.yaml", ["outputs.report=false", *overrides])
    results = []
    for rec_dir in sorted(p for p in (bench_dir / "recordings").iterdir() if (p / "recording.yaml").exists()):
        recording = open_recording(rec_dir)
        truth = truth_outcomes(recording, config.outputs)
        for method in methods:
            stages = bench_dir / "runs" / rec_dir.name / method / "stages"
            if not (stages / "graph.npz").exists():
                continue
            with tempfile.TemporaryDirectory(prefix="rescore-") as scratch:
                (Path(scratch) / "stages").mkdir()
                for artifact in stages.iterdir():
                    (Path(scratch) / "stages" / artifact.name).symlink_to(artifact.resolve())
                write_outputs(recording, scratch, config)
                estimate = json.loads((Path(scratch) / "outcomes.json").read_text())
            results.append({"test": recording.meta.test, "participant": recording.meta.participant, "method": method,
                            "outcomes": _errors(estimate, truth), "notes": estimate.get("notes", [])})
    return results


def _summary(results: list[dict], methods: list[str]) -> dict:
    """Per method and target outcome: largest and median |error|, overall and per test."""
    summary = {}
    for method in methods:
        summary[method] = {}
        for key, target in TARGETS.items():
            rows = [r for r in results if r["method"] == method and key in r["outcomes"]]
            errors = [r["outcomes"][key]["error"] for r in rows]
            missing = sum(e is None for e in errors)
            finite = [abs(e) for e in errors if e is not None]
            worst = max(finite) if finite else None
            per_test = {}
            for test in dict.fromkeys(r["test"] for r in rows):
                values = [abs(r["outcomes"][key]["error"]) for r in rows
                          if r["test"] == test and r["outcomes"][key]["error"] is not None]
                per_test[test] = {"max_abs_error": max(values, default=None),
                                  "median_abs_error": float(np.median(values)) if values else None}
            summary[method][key] = {"target": target, "max_abs_error": worst, "n": len(errors), "missing": missing,
                                    "pass": bool(finite) and missing == 0 and worst <= target, "per_test": per_test}
    return summary


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--methods", default="koopman,baseline", help="comma-separated fusion methods")
    parser.add_argument("--json", type=Path)
    parser.add_argument("--keep", type=Path, help="keep the recordings and outputs in this folder")
    parser.add_argument("--rescore", type=Path, metavar="DIR",
                        help="recompute the outcomes of an existing `koopgait bench` output DIR instead")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                        help="with --rescore: a config override (e.g. outputs.transition_threshold=0.1)")
    args = parser.parse_args()
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    methods = [m.strip() for m in args.methods.split(",") if m.strip()]
    if args.rescore is not None:
        results = _rescore(args.rescore, methods, args.overrides)
        _report(f"outcomes of {args.rescore} recomputed", sorted({f"{r['test']} {r['participant']}" for r in results}),
                results, methods, args.json)
        return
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
            truth = truth_outcomes(recording)
            base_out = root / f"{test}-p{participant}-out"
            for method in methods:
                estimate, wall = _run_method(rec_dir, base_out, method, [])
                row = {"test": test, "participant": participant, "method": method, "simulate_s": round(simulate_s, 1),
                       "pipeline_s": round(wall, 1), "outcomes": _errors(estimate, truth),
                       "notes": estimate.get("notes", [])}
                results.append(row)
                logging.getLogger("bench").warning("%s p%d %s: %s", test, participant, method,
                                                   {k: v["error"] for k, v in row["outcomes"].items()})
    finally:
        if args.keep is None:
            shutil.rmtree(root, ignore_errors=True)
    _report("clinical outcomes vs truth", [f"{t} p{p}" for t, p in RECORDINGS], results, methods, args.json)


def _report(name: str, recordings: list[str], results: list[dict], methods: list[str], path: Path | None) -> None:
    report = {"benchmark": name, "recordings": recordings, "summary": _summary(results, methods), "results": results,
              "machine": f"{platform.machine()}, {platform.processor() or 'cpu'}, python {platform.python_version()}"}
    text = json.dumps(report, indent=2)
    print(text)
    if path:
        path.write_text(text)


if __name__ == "__main__":
    main()
