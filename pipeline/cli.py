"""The `koopgait` command line: parse, load, call, write. The work lives in the stage modules.

Heavy libraries are imported inside the subcommands, so `koopgait --help` is instant.
"""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

from pipeline import __version__
from pipeline.core.errors import InputError, quote, run_cli
from pipeline.core.outdir import check_output_file, record_output_file

STAGE_NAMES = ("perception", "init", "graph", "outputs")
TRAINABLE = ("koopman", "contact", "stgcn", "stgcn-imu")
"""`koopgait train` models (learning.train.ARTIFACTS), in the order `all` trains them."""
TESTS_HELP = "10mwt (10 m walk), tug (Timed Up and Go), 5xsts (five-times sit-to-stand), gait4m, free"


def _distances(text: str) -> list[float]:
    try:
        values = [float(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated metres, found {text!r}") from None
    if not values or min(values) <= 0:
        raise argparse.ArgumentTypeError(f"expected positive distances in metres, found {text!r}")
    return values


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="koopgait", description=__doc__.splitlines()[0])
    parser.add_argument("--version", action="version", version=f"koopgait {__version__}")
    parser.add_argument("--debug", action="store_true", help="show tracebacks and debug logging")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    sim = sub.add_parser("simulate", help="simulate a clinical recording (IMUs, D435 depth, keypoints, truth)")
    source = sim.add_mutually_exclusive_group(required=True)
    source.add_argument("--test", choices=("10mwt", "tug", "5xsts", "gait4m", "free"), help=TESTS_HELP)
    source.add_argument("--motion", type=Path, metavar="FILE.csv",
                        help="drive the sensors from a motion CSV (DESIGN.md format) instead")
    source.add_argument("--scene", choices=("wall",), help="wall: flat-wall frames for depth-noise calibration")
    sim.add_argument("--participant", type=int, default=1, help="participant number (body and gait; default 1)")
    sim.add_argument("--seed", type=int, default=0, help="seed of every random draw (default 0)")
    sim.add_argument("--out", type=Path, required=True, help="recording folder to write")
    sim.add_argument("--rig", type=Path, help="rig YAML placing the camera (camera: position_m, yaw_deg, pitch_deg)")
    sim.add_argument("--distances", type=_distances, default=[1, 2, 3, 4, 5, 6, 7, 8, 9, 10],
                     help="wall scene: comma-separated wall distances in metres (default 1,...,10)")
    sim.add_argument("--frames-per-distance", type=int, default=5, help="wall scene: frames per distance")
    _config_args(sim)
    sim.add_argument("--overwrite", action="store_true", help="replace an existing recording folder")
    sim.set_defaults(func=cmd_simulate)

    run = sub.add_parser("run", help="process a recording: perception -> init -> graph -> outputs")
    run.add_argument("recording", type=Path)
    run.add_argument("--out", type=Path, required=True, help="output folder (stage artifacts in OUT/stages/)")
    run.add_argument("--from", dest="from_stage", default="perception", choices=STAGE_NAMES,
                     help="first stage to run (reads the previous stage's artifact)")
    run.add_argument("--to", dest="to_stage", choices=STAGE_NAMES,
                     help="last stage to run (default: outputs)")
    run.add_argument("--method", choices=("vision", "ekf", "baseline", "koopman"),
                     help="skeleton estimate (default koopman; sets fusion.method)")
    run.add_argument("--imus", help="comma-separated IMUs the graph uses, e.g. r_shank,l_shank, or 'none' "
                                    "(sets fusion.imus)")
    run.add_argument("--rrd", type=Path, metavar="FILE.rrd",
                     help="also write a rerun recording (point clouds, keypoints, skeleton over time) for "
                          "interactive 3-D viewing; needs the extra koopgait[viz]")
    _fix_mapping_arg(run)
    _processes_arg(run)
    _config_args(run)
    _overwrite_arg(run)
    run.set_defaults(func=cmd_run)

    batch = sub.add_parser("batch", help="process every recording under a folder (or in a session YAML)")
    batch.add_argument("input", type=Path, help="a folder searched for recording.yaml, or a session YAML")
    batch.add_argument("--out", type=Path, required=True, help="output folder: OUT/<recording>/, summary.csv")
    batch.add_argument("--workers", type=int, help="local worker processes (default: min(cores, 4))")
    batch.add_argument("--scheduler", help="address of a Dask distributed scheduler, e.g. tcp://10.0.0.5:8786")
    batch.add_argument("--from", dest="from_stage", default="perception", choices=STAGE_NAMES)
    batch.add_argument("--to", dest="to_stage", choices=STAGE_NAMES, help="last stage (default: outputs)")
    _fix_mapping_arg(batch)
    _config_args(batch)
    _overwrite_arg(batch)
    batch.set_defaults(func=cmd_batch)

    ev = sub.add_parser("evaluate", help="score a run's skeleton against ground truth (the paper's protocol)")
    ev.add_argument("out", type=Path, help="a koopgait run output folder")
    ev.add_argument("--truth", type=Path, required=True, help="the recording folder with truth/joints.csv")
    ev.add_argument("--json", type=Path, help="also write the numbers as JSON")
    _overwrite_arg(ev)
    ev.set_defaults(func=cmd_evaluate)

    cmp_ = sub.add_parser("compare", help="run all four methods (vision, ekf, baseline, koopman) on one recording "
                                          "from one perception; side-by-side table and the paper's Figs. 4-6")
    cmp_.add_argument("recording", type=Path)
    cmp_.add_argument("--out", type=Path, required=True,
                      help="output folder: OUT/<method>/, OUT/compare.csv|json|html, OUT/fig*.png")
    cmp_.add_argument("--imus", help="comma-separated IMUs the graph uses, or 'none' (sets fusion.imus)")
    _fix_mapping_arg(cmp_)
    _processes_arg(cmp_)
    _config_args(cmp_)
    _overwrite_arg(cmp_)
    cmp_.set_defaults(func=cmd_compare)

    bench = sub.add_parser("bench", help="the seeded benchmark suite of the paper's study (simulated): every "
                                         "method, calibration, learned priors, outcomes, speed")
    bench.add_argument("--quick", action="store_true",
                       help="the small suite CI runs (participant 1, half-size camera, a few minutes)")
    bench.add_argument("--out", type=Path, default=Path("out/bench"),
                       help="folder for recordings, runs, bench.json, bench.md and figures (default out/bench)")
    bench.add_argument("--update-benchmarks", type=Path, metavar="FILE.md",
                       help="replace the generated section of this markdown file (BENCHMARKS.md) with the results")
    bench.add_argument("--workers", type=int, help="worker processes (default: the number of cores)")
    bench.add_argument("--tests", help="comma-separated simulated tests instead of the suite's (a smaller run)")
    bench.add_argument("--participants", help="comma-separated participant numbers instead of the suite's")
    _config_args(bench)
    bench.set_defaults(func=cmd_bench)

    train = sub.add_parser("train", help="train the learned priors (Koopman matrices, contact classifier, ST-GCN)")
    train.add_argument("model", choices=TRAINABLE + ("all",),
                       help="koopman (EDMD matrices), contact (foot-contact classifier), stgcn (activity classifier), "
                            "stgcn-imu (the paper's IMU-only baseline), all")
    train.add_argument("--out", type=Path, required=True,
                       help="folder for the artifacts (required; never the shipped learning/models/)")
    train.add_argument("--motion", type=Path, nargs="+", metavar="FILE.csv",
                       help="koopman: train on these motion CSVs (with an activity column) instead of simulation")
    _config_args(train)
    _overwrite_arg(train)
    train.set_defaults(func=cmd_train)

    models = sub.add_parser("models", help="check the learned priors on your own motion data")
    models_sub = models.add_subparsers(dest="models_command", required=True, metavar="ACTION")
    evaluate = models_sub.add_parser("evaluate", help="Koopman 1/5/15-step errors (and activity accuracy) "
                                                      "on a motion CSV, next to constant-position/velocity")
    evaluate.add_argument("motion", type=Path, metavar="MOTION.csv")
    evaluate.add_argument("--koopman", type=Path, help="Koopman artifact (default: the shipped one)")
    evaluate.add_argument("--stgcn", type=Path, help="ST-GCN activity classifier scored where the CSV has an activity "
                                                     "column (default: the shipped one)")
    evaluate.add_argument("--json", type=Path, help="also write the numbers as JSON")
    _overwrite_arg(evaluate)
    evaluate.set_defaults(func=cmd_models_evaluate)

    cfg = sub.add_parser("config", help="print the resolved configuration (YAML), every key with its value")
    cfg.add_argument("--builtin", action="store_true",
                     help="the built-in defaults, ignoring configs/default.yaml (regenerates that file)")
    _config_args(cfg)
    cfg.set_defaults(func=cmd_config)

    ins = sub.add_parser("inspect", help="validate a recording and summarise it")
    ins.add_argument("recording", type=Path)
    ins.add_argument("--figure", type=Path, help="also write an overview PNG (depth frame, keypoints, truth)")
    ins.add_argument("--deep", action="store_true", help="decode every depth frame (default: check each one's "
                                                         "PNG header, size and end)")
    _overwrite_arg(ins)
    ins.set_defaults(func=cmd_inspect)

    cal = sub.add_parser("calibrate-depth", help="fit the depth noise model sigma(z) = a + b z + c z^2 to "
                                                 "frames of a flat wall")
    cal.add_argument("frames", type=Path, metavar="FRAMES",
                     help="recording folder of wall depth frames (depth/ PNGs, or camera.bag / camera.db3)")
    cal.add_argument("--out", type=Path, required=True, help="noise model YAML to write")
    cal.add_argument("--plot", type=Path, metavar="PNG", help="also plot the binned sigmas and the fit")
    _config_args(cal)
    _overwrite_arg(cal)
    cal.set_defaults(func=cmd_calibrate_depth)
    return parser


def _fix_mapping_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument("--fix-imu-mapping", action="store_true",
                   help="relabel IMUs whose labels look swapped (left/right, thigh/shank) against vision, as the "
                        "warning names (sets perception.imu.fix_mapping)")


def _mapping_override(args: argparse.Namespace) -> list[str]:
    return ["perception.imu.fix_mapping=true"] if getattr(args, "fix_imu_mapping", False) else []


def _processes_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument("--processes", type=int, metavar="N",
                   help="processes for the depth stage's frames (default: the cores, at most 4; the result is "
                        "the same)")


def _processes(args: argparse.Namespace) -> int:
    from pipeline.core.processes import cpu_count

    if args.processes is None:
        return min(4, cpu_count())
    if args.processes < 1:
        raise InputError("--processes", f"must be at least 1, found {args.processes}")
    return args.processes


def _overwrite_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument("--overwrite", action="store_true",
                   help="write into an --out that holds files koopgait did not write, replacing those named like "
                        "its outputs (other files, and any input, are never touched)")


def _config_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", type=Path, help="config YAML (default: configs/default.yaml)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override one config value, e.g. simulator.camera.subpixel_px=0.1 (repeatable)")


def cmd_simulate(args: argparse.Namespace) -> int:
    from pipeline.core.config import load_config
    from pipeline.simulator.recorder import simulate_recording, simulate_wall

    config = load_config(args.config, args.set).simulator
    progress = sys.stderr.isatty()
    if args.scene == "wall":
        if args.frames_per_distance < 1:
            raise InputError(None, "--frames-per-distance must be at least 1")
        summary = simulate_wall(args.out, args.distances, args.frames_per_distance, args.seed, config,
                                overwrite=args.overwrite, progress=progress)
    else:
        if args.participant < 0:
            raise InputError(None, f"--participant must be >= 0, found {args.participant}")
        summary = simulate_recording(args.out, args.test, args.participant, args.seed, config,
                                     motion_csv=args.motion, rig=args.rig, overwrite=args.overwrite,
                                     progress=progress)
    print(f"wrote {summary.path}: {summary.n_frames} depth frames over {summary.duration_s:.1f} s, "
          f"{summary.n_imu_samples} IMU samples")
    return 0


def cmd_run(args: argparse.Namespace) -> int:
    from pipeline.core.config import load_config
    from pipeline.run import process_recording

    config = load_config(args.config, _fusion_overrides(args))
    if args.rrd:
        from pipeline.rrd import check_rrd

        check_rrd(args.rrd)
        check_output_file(args.rrd, [args.recording, args.out], args.overwrite)
    processes = _processes(args)
    result = process_recording(args.recording, args.out, config, args.from_stage, args.to_stage or "outputs",
                               progress=sys.stderr.isatty(), processes=processes, overwrite=args.overwrite)
    for stage, seconds in result.timings_s.items():
        print(f"{stage:<12} {seconds:7.2f} s")
    if args.rrd:
        from pipeline.rrd import write_rrd
        from pipeline.sources import open_recording

        print(f"rerun recording: {write_rrd(open_recording(args.recording), args.out, args.rrd, config)}")
        record_output_file(args.rrd, "run")
    print(f"output: {result.out_dir}")
    return 0


def cmd_train(args: argparse.Namespace) -> int:
    from learning.train import ARTIFACTS, MODELS_DIR
    from pipeline.core.config import load_config
    from pipeline.core.outdir import OutputFolder
    from pipeline.training_data import train_model

    config = load_config(args.config, args.set)
    names = TRAINABLE if args.model == "all" else (args.model,)
    if args.motion and names != ("koopman",):
        raise InputError(None, "--motion trains the Koopman matrices only: use 'koopgait train koopman --motion ...'")
    if args.out.resolve() == MODELS_DIR.resolve():
        raise InputError(args.out, "is the shipped models folder, which koopgait never writes; choose another --out")
    if any(name.startswith("stgcn") for name in names):  # refused before any data is made or written
        from learning.artifacts import import_torch

        import_torch(f"koopgait train {args.model}")
    with OutputFolder(args.out, "train", inputs=[*(args.motion or ()), MODELS_DIR], overwrite=args.overwrite,
                      staged=False) as folder:
        for name in names:
            stem = ARTIFACTS[name].stem
            result = train_model(name, config, args.out / ARTIFACTS[name].name, progress=sys.stderr.isatty(),
                                 motion=args.motion or ())
            for path in sorted(args.out.glob(f"{stem}.*")):
                folder.record(path.name)
            print(f"{name}: {result.path} ({result.seconds:.1f} s; report {result.report_path})")
    return 0


def cmd_models_evaluate(args: argparse.Namespace) -> int:
    import json

    from learning.stgcn import format_confusion
    from learning.train import STGCN_MODEL
    from pipeline.core.outdir import output_file
    from pipeline.training_data import evaluate_motion_csv

    inputs = [p for p in (args.motion, args.koopman, args.stgcn) if p is not None]
    if args.json is not None:
        check_output_file(args.json, inputs, args.overwrite)
    evaluation = evaluate_motion_csv(args.motion, args.koopman, classifier=args.stgcn or STGCN_MODEL)
    print(evaluation.table())
    if evaluation.classifier is not None:
        print(format_confusion(evaluation.classifier.confusion))
    if args.json is not None:
        with output_file(args.json, "models evaluate", inputs, args.overwrite) as f:
            json.dump(evaluation.to_dict(), f, indent=2)
        print(f"json: {args.json}")
    return 0


def cmd_batch(args: argparse.Namespace) -> int:
    from pipeline.batch import run_batch

    result = run_batch(args.input, args.out, args.config, args.set + _mapping_override(args), workers=args.workers,
                       scheduler=args.scheduler, progress=sys.stderr.isatty(), from_stage=args.from_stage,
                       to_stage=args.to_stage, overwrite=args.overwrite)
    print(result.describe())
    return 1 if result.failed else 0


def cmd_evaluate(args: argparse.Namespace) -> int:
    import json

    from pipeline.core.errors import RecordingError
    from pipeline.outputs.evaluate import evaluate_estimate
    from pipeline.core.outdir import output_file
    from pipeline.sources import open_recording
    from pipeline.core.stages import load_stage

    if args.json is not None:
        check_output_file(args.json, [args.truth], args.overwrite)
    recording = open_recording(args.truth)
    if recording.truth is None:
        raise RecordingError(args.truth, "has no truth/joints.csv to evaluate against")
    graph = load_stage(args.out, "graph")
    if graph.header.get("recording_id") != recording.meta.id:
        raise InputError(args.out, f"was made from recording {graph.header.get('recording_id')!r}, "
                                   f"not {recording.meta.id!r}")
    scores = evaluate_estimate(graph.arrays["t_s"], graph.arrays["joints_m"], recording.truth.joints,
                               recording.meta.camera_pose)
    scores["method"] = graph.header.get("method")
    form = scores["form_error_m"]
    print(f"method {scores['method']}: form error median {100 * form['median']:.1f} cm, p95 "
          f"{100 * form['p95']:.1f} cm, max {100 * form['max']:.1f} cm; sudden jumps {scores['jumps']}")
    print(f"{'distance':<10} {'keyframes':>9} {'depth RMSE':>11} {'jitter p95':>11}")
    for name, b in scores["bins"].items():
        rmse = "-" if b["depth_rmse_m"] is None else f"{100 * b['depth_rmse_m']:.1f} cm"
        jitter = "-" if b["jitter_p95_m"] is None else f"{100 * b['jitter_p95_m']:.1f} cm"
        print(f"{name:<10} {b['keyframes']:>9} {rmse:>11} {jitter:>11}")
    if args.json is not None:
        with output_file(args.json, "evaluate", [args.truth], args.overwrite) as f:
            json.dump(scores, f, indent=2)
    return 0


def _fusion_overrides(args: argparse.Namespace) -> list[str]:
    """--set, then --method, --imus and --fix-imu-mapping as overrides (they win). Their values are checked here,
    so a bad one is reported as that option's, not as a --set error."""
    from pipeline.core.records import IMU_SENSORS

    overrides = list(args.set) + _mapping_override(args)
    method = getattr(args, "method", None)  # argparse checks it against its choices
    if method is not None:
        overrides.append(f"fusion.method={method}")
    if args.imus is not None:
        names = [s.strip() for s in args.imus.split(",")]
        if names == ["none"]:
            names = []
        elif not all(names):
            raise InputError("--imus", f"{quote(args.imus)} has an empty name; expected comma-separated IMUs from "
                                       f"{', '.join(IMU_SENSORS)}, or 'none'")
        for name in names:
            if name not in IMU_SENSORS or names.count(name) > 1:
                raise InputError("--imus", f"{'repeated' if name in IMU_SENSORS else 'unknown'} IMU {quote(name)}; "
                                           f"valid: {', '.join(IMU_SENSORS)}, or 'none'")
        overrides.append(f"fusion.imus=[{', '.join(names)}]")
    return overrides


def cmd_compare(args: argparse.Namespace) -> int:
    from pipeline.compare import compare_recording
    from pipeline.core.config import load_config

    config = load_config(args.config, _fusion_overrides(args))
    result = compare_recording(args.recording, args.out, config, progress=sys.stderr.isatty(),
                               processes=_processes(args), overwrite=args.overwrite)
    truth = result.summary["truth"]
    print(f"{'method':<9} {'form error median/p95/max (cm)' if truth else '':<31} {'jumps':>5}")
    for method, entry in result.summary["methods"].items():
        form = entry["scores"].get("form_error_m", {})
        text = " / ".join(f"{100 * form[k]:.1f}" for k in ("median", "p95", "max")) if form.get("n") else ""
        print(f"{method:<9} {text:<31} {entry['scores']['jumps']:>5}")
    print(f"output: {args.out} ({', '.join(p.name for p in result.files)})")
    return 0


def cmd_bench(args: argparse.Namespace) -> int:
    import shlex

    from pipeline.bench import parse_numbers, run_bench, suite_named

    suite = suite_named("quick" if args.quick else "full", tests=args.tests,
                        participants=None if args.participants is None else parse_numbers(args.participants))
    words = ["koopgait", "bench", *(["--quick"] if args.quick else []), "--out", str(args.out)]
    for flag, value in (("--update-benchmarks", args.update_benchmarks), ("--workers", args.workers),
                        ("--tests", args.tests), ("--participants", args.participants), ("--config", args.config)):
        words += [] if value is None else [flag, str(value)]
    command = shlex.join(words + [w for item in args.set for w in ("--set", item)])
    result = run_bench(suite, args.out, args.config, args.set, workers=args.workers, command=command,
                       update=args.update_benchmarks, progress=sys.stderr.isatty())
    print(result.describe())
    return 0


def cmd_config(args: argparse.Namespace) -> int:
    from pipeline.core.config import Config, config_yaml, load_config

    print(config_yaml(Config() if args.builtin else load_config(args.config, args.set)), end="")
    return 0


def cmd_inspect(args: argparse.Namespace) -> int:
    from pipeline.core.recording import check_depth_files
    from pipeline.sources import open_recording
    from pipeline.outputs.summary import describe, overview_figure

    if args.figure is not None:
        check_output_file(args.figure, [args.recording], args.overwrite)
    recording = open_recording(args.recording)
    check_depth_files(recording.depth_files, recording.meta.depth_intrinsics, deep=args.deep)
    print(describe(recording, decoded=args.deep))
    if args.figure is not None:
        overview_figure(recording, args.figure)
        record_output_file(args.figure, "inspect")
        print(f"figure: {args.figure}")
    return 0


def cmd_calibrate_depth(args: argparse.Namespace) -> int:
    from perception.calibrate import calibrate_depth_noise, plot_calibration
    from perception.noise import save_noise_model
    from pipeline.core.config import load_config
    from pipeline.sources import open_recording

    config = load_config(args.config, args.set).perception.depth
    for path in (args.out, args.plot):
        if path is not None:
            check_output_file(path, [args.frames], args.overwrite)
    calibration = calibrate_depth_noise(open_recording(args.frames), config, progress=sys.stderr.isatty())
    save_noise_model(calibration.model, args.out)
    record_output_file(args.out, "calibrate-depth")
    if args.plot is not None:
        plot_calibration(calibration, args.plot)
        record_output_file(args.plot, "calibrate-depth")
    m = calibration.model
    print(f"wrote {args.out}: sigma(z) = {m.a_m * 1000:.3f} mm + {m.b * 1000:.3f} mm/m z + "
          f"{m.c_per_m * 1000:.4f} mm/m^2 z^2 over {m.range_m[0]:.2f}-{m.range_m[1]:.2f} m")
    return 0


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    console = logging.StreamHandler()
    console.setLevel(logging.DEBUG if args.debug else logging.WARNING)
    console.setFormatter(logging.Formatter("%(levelname)s %(name)s: %(message)s"))
    root = logging.getLogger()
    root.addHandler(console)
    root.setLevel(logging.DEBUG if args.debug else logging.INFO)  # run.log records INFO (pipeline.run)
    return run_cli(lambda: args.func(args), args.debug)


if __name__ == "__main__":
    sys.exit(main())
