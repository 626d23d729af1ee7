"""The `koopgait` command line: parse, load, call, write. The work lives in the stage modules.

Heavy libraries are imported inside the subcommands, so `koopgait --help` is instant.
"""

from __future__ import annotations

import argparse
import logging
import sys
import textwrap
from pathlib import Path

from pipeline import __version__
from pipeline.core.errors import InputError, exit_codes_text, quote, run_cli
from pipeline.core.outdir import check_output_file, record_output_file

STAGE_NAMES = ("keypoints", "perception", "init", "graph", "outputs")
TRAINABLE = ("cv", "koopman", "contact", "stgcn", "stgcn-imu")
"""`koopgait train` models (learning.train.ARTIFACTS), in the order `all` trains them."""
TESTS_HELP = "10mwt (10 m walk), tug (Timed Up and Go), 5xsts (five-times sit-to-stand), gait4m, free"
DESCRIPTION = ("Lower-body tracking and clinical gait outcomes (10 m walk, Timed Up and Go, five-times "
               "sit-to-stand, cadence, step length) from four IMUs and a RealSense D435 depth camera. "
               "'koopgait COMMAND --help' describes each command; the options -v, -q, --log-level and --debug "
               "go before or after the command.")
LOG_LEVELS = ("DEBUG", "INFO", "WARNING", "ERROR", "CRITICAL")


def _distances(text: str) -> list[float]:
    try:
        values = [float(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated metres, found {text!r}") from None
    if not values or min(values) <= 0:
        raise argparse.ArgumentTypeError(f"expected positive distances in metres, found {text!r}")
    return values


def _logging_options(top: bool) -> argparse.ArgumentParser:
    """-v, -q, --log-level, --debug: on the top parser with their defaults, on every subcommand with none
    (argparse.SUPPRESS), so `koopgait --debug run ...` and `koopgait run ... --debug` both work and neither
    place clobbers the other. -v after the command counts apart (verbose_after) and adds up in main."""
    parent = argparse.ArgumentParser(add_help=False)
    group = parent.add_argument_group("console output (before or after the command)")
    unset = {} if top else {"default": argparse.SUPPRESS}
    group.add_argument("-v", "--verbose", action="count", dest="verbose" if top else "verbose_after",
                       **({"default": 0} if top else unset),
                       help="more on the console: -v progress notes (INFO), -vv everything (DEBUG); the default "
                            "shows warnings and errors")
    group.add_argument("-q", "--quiet", action="store_true", **({"default": False} if top else unset),
                       help="errors only on the console (no warnings, no progress bars)")
    group.add_argument("--log-level", type=str.upper, choices=LOG_LEVELS, metavar="LEVEL",
                       **({"default": None} if top else unset),
                       help=f"console log level, one of {', '.join(LOG_LEVELS)} (overrides -v and -q)")
    group.add_argument("--debug", action="store_true", **({"default": False} if top else unset),
                       help="DEBUG logging on the console, and a traceback instead of the one-line error")
    return parent


class _SubParsers(argparse._SubParsersAction):
    """Subcommands that take the logging options too."""

    def add_parser(self, name, **kwargs):
        parser = super().add_parser(name, parents=[_logging_options(top=False)], **kwargs)
        parser.register("action", "parsers", _SubParsers)  # and their own subcommands (models evaluate)
        return parser


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="koopgait", description=textwrap.fill(DESCRIPTION, 79),
                                     parents=[_logging_options(top=True)],
                                     epilog=f"exit codes:\n{exit_codes_text()}",
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.register("action", "parsers", _SubParsers)
    parser.add_argument("--version", action="version", version=f"koopgait {__version__}",
                        help="print koopgait's version and exit")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND", help="one of:")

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

    run = sub.add_parser("run", help="process a recording: [keypoints ->] perception -> init -> graph -> outputs")
    run.add_argument("recording", type=Path, help="the recording folder (recording.yaml, depth/, imu.csv, ...)")
    run.add_argument("--out", type=Path, required=True, help="output folder (stage artifacts in OUT/stages/)")
    run.add_argument("--from", dest="from_stage", default="keypoints", choices=STAGE_NAMES,
                     help="first stage to run (reads the previous stage's artifact); keypoints runs only for a "
                          "recording with colour images and no keypoints")
    run.add_argument("--to", dest="to_stage", choices=STAGE_NAMES,
                     help="last stage to run (default: outputs)")
    run.add_argument("--method", choices=("vision", "ekf", "baseline", "cv", "koopman"),
                     help="skeleton estimate (default koopman; sets fusion.method)")
    run.add_argument("--imus", help="comma-separated IMUs the graph uses, e.g. r_shank,l_shank, or 'none' "
                                    "(sets fusion.imus)")
    run.add_argument("--rrd", type=Path, metavar="FILE.rrd",
                     help="also write a rerun recording (point clouds, keypoints, skeleton over time) for "
                          "interactive 3-D viewing; needs the extra koopgait[viz]")
    run.add_argument("--imu", nargs="+", type=Path, metavar="FILE",
                     help="with a camera file (.bag/.db3) as RECORDING: the IMUs' export files; the recording is "
                          "imported into OUT/recording (as 'koopgait import') and the run written to OUT/run")
    _intake_args(run, required=False)
    _fix_mapping_arg(run)
    _workers_arg(run)
    _config_args(run)
    _overwrite_arg(run)
    run.set_defaults(func=cmd_run)

    live = sub.add_parser("live", help="the fixed-lag graph on a stream (a recording played back, or a connected "
                                       "RealSense): outcomes printed as they complete, the run's outputs at the end")
    live.add_argument("source", help="a recording folder (or one holding its .bag/.db3), played back; or realsense, "
                                     "realsense:SERIAL for a connected camera (Ctrl-C ends the session)")
    live.add_argument("--out", type=Path, required=True, help="output folder (the same files as koopgait run)")
    live.add_argument("--realtime", action="store_true",
                      help="play a recording at the speed it was recorded (default: as fast as it is processed); "
                           "the output is the same, the latency is a live camera's")
    live.add_argument("--method", choices=("baseline", "cv", "koopman"),
                      help="the graph's motion prior (default koopman; sets fusion.method)")
    live.add_argument("--test", choices=("10mwt", "tug", "5xsts", "gait4m", "fga", "free"),
                      help=f"with realsense: {TESTS_HELP}")
    live.add_argument("--participant", help="with realsense: pseudonymous participant code, e.g. P07")
    _config_args(live)
    _overwrite_arg(live)
    live.set_defaults(func=cmd_live)

    imp = sub.add_parser("import", help="a RealSense .bag/.db3 and the IMUs' own export files (Movella DOT, Xsens "
                                        "MT Manager, APDM Opal, Shimmer, CSV) -> a recording folder")
    imp.add_argument("camera", type=Path, metavar="CAMERA_FILE_OR_FOLDER",
                     help="the RealSense recording (.bag or .db3), or a folder holding one")
    imp.add_argument("--imu", nargs="+", type=Path, required=True, metavar="FILE",
                     help="IMU export files: Movella DOT .csv, Xsens MT Manager .txt, APDM Opal .h5, Shimmer Consensys "
                          ".csv, or any CSV described under csv: in --imu-map")
    imp.add_argument("--out", type=Path, required=True, help="the recording folder to write")
    _intake_args(imp, required=True)
    _config_args(imp)
    _overwrite_arg(imp)
    imp.set_defaults(func=cmd_import)

    batch = sub.add_parser("batch", help="process every recording under a folder (or in a session YAML)")
    batch.add_argument("input", type=Path, help="a folder searched for recording.yaml, or a session YAML")
    batch.add_argument("--out", type=Path, required=True, help="output folder: OUT/<recording>/, summary.csv")
    batch.add_argument("--workers", type=int, help="local worker processes (default: min(cores, 4))")
    batch.add_argument("--scheduler", help="address of a Dask distributed scheduler, e.g. tcp://10.0.0.5:8786")
    batch.add_argument("--from", dest="from_stage", default="keypoints", choices=STAGE_NAMES,
                       help="first stage to run in each recording's OUT/<recording>/ (reads the previous stage's "
                            "artifact there)")
    batch.add_argument("--to", dest="to_stage", choices=STAGE_NAMES, help="last stage (default: outputs)")
    _fix_mapping_arg(batch)
    _config_args(batch)
    _overwrite_arg(batch)
    batch.set_defaults(func=cmd_batch)

    ev = sub.add_parser("evaluate", help="score a run's skeleton against ground truth (the paper's protocol)")
    ev.add_argument("run_out", type=Path, metavar="RUN_OUT",
                    help="the output folder of a 'koopgait run' (its skeleton, OUT/stages/graph, is scored)")
    ev.add_argument("--truth", type=Path, required=True, help="the recording folder with truth/joints.csv")
    ev.add_argument("--json", type=Path, metavar="FILE.json", help="also write the numbers as JSON")
    _overwrite_arg(ev)
    ev.set_defaults(func=cmd_evaluate)

    cmp_ = sub.add_parser("compare", help="run every method (vision, ekf, baseline, cv, koopman) on one recording "
                                          "from one perception; side-by-side table and the paper's Figs. 4-6")
    cmp_.add_argument("recording", type=Path, help="the recording folder")
    cmp_.add_argument("--out", type=Path, required=True,
                      help="output folder: OUT/<method>/, OUT/compare.csv|json|html, OUT/fig*.png")
    cmp_.add_argument("--imus", help="comma-separated IMUs the graph uses, or 'none' (sets fusion.imus)")
    _fix_mapping_arg(cmp_)
    _workers_arg(cmp_)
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
                       help="cv (constant-velocity prior's noise), koopman (EDMD matrices), contact (foot-contact "
                            "classifier), stgcn (activity classifier), "
                            "stgcn-imu (the paper's IMU-only baseline), all")
    train.add_argument("--out", type=Path, required=True,
                       help="folder for the artifacts (required; never the shipped learning/models/)")
    train.add_argument("--motion", type=Path, nargs="+", metavar="FILE.csv",
                       help="koopman: train on these motion CSVs (with an activity column) instead of simulation")
    _config_args(train)
    _overwrite_arg(train)
    train.set_defaults(func=cmd_train)

    models = sub.add_parser("models", help="check the learned priors on your own motion data")
    models_sub = models.add_subparsers(dest="models_command", required=True, metavar="ACTION", help="one of:")
    evaluate = models_sub.add_parser("evaluate", help="Koopman 1/5/15-step errors (and activity accuracy) "
                                                      "on a motion CSV, next to constant-position/velocity")
    evaluate.add_argument("motion", type=Path, metavar="MOTION.csv",
                          help="motion CSV (t_s, {joint}_x/y/z in metres, optional activity column)")
    evaluate.add_argument("--koopman", type=Path, help="Koopman artifact (default: the shipped one)")
    evaluate.add_argument("--stgcn", type=Path, help="ST-GCN activity classifier scored where the CSV has an activity "
                                                     "column (default: the shipped one)")
    evaluate.add_argument("--json", type=Path, metavar="FILE.json", help="also write the numbers as JSON")
    _overwrite_arg(evaluate)
    evaluate.set_defaults(func=cmd_models_evaluate)

    cfg = sub.add_parser("config", help="print the resolved configuration (YAML), every key with its value, or "
                                        "explain a key")
    cfg.add_argument("--builtin", action="store_true",
                     help="the built-in defaults, ignoring configs/default.yaml (regenerates that file)")
    cfg.add_argument("--explain", metavar="KEY",
                     help="what a key means (e.g. perception.depth.voxel_size_m): its type, range and default; a "
                          "section (e.g. perception.depth) lists its keys")
    _config_args(cfg)
    cfg.set_defaults(func=cmd_config)

    ins = sub.add_parser("inspect", help="validate a recording and summarise it")
    ins.add_argument("recording", type=Path, help="the recording folder")
    ins.add_argument("--figure", type=Path, metavar="PNG",
                     help="also write an overview PNG (depth frame, keypoints, truth)")
    ins.add_argument("--deep", action="store_true", help="decode every depth frame (default: check each one's "
                                                         "PNG header, size and end)")
    _config_args(ins)
    _overwrite_arg(ins)
    ins.set_defaults(func=cmd_inspect)

    kp = sub.add_parser("keypoints", help="detect the 2-D keypoints of a recording's colour or infrared images "
                                          "or of a video (MediaPipe Pose by default) as OpenPose BODY_25 JSON")
    kp.add_argument("input", type=Path, metavar="INPUT",
                    help="a recording folder (color/NNNNNN.png, or its camera file's colour or left infrared "
                         "stream), a RealSense .bag/.db3, a ROS bag with perception.ros.image set (keypoints in "
                         "depth-image pixels), or a video file (image pixels)")
    kp.add_argument("--out", type=Path, required=True, help="folder to write keypoints/NNNNNN_keypoints.json into")
    _config_args(kp)
    _overwrite_arg(kp)
    kp.set_defaults(func=cmd_keypoints)

    cal = sub.add_parser("calibrate-depth", help="fit the depth noise model sigma(z) = a + b z + c z^2 to "
                                                 "frames of a flat wall")
    cal.add_argument("frames", type=Path, metavar="FRAMES",
                     help="recording folder of wall depth frames (depth/ PNGs, or camera.bag / camera.db3)")
    cal.add_argument("--out", type=Path, required=True, help="noise model YAML to write")
    cal.add_argument("--figure", type=Path, metavar="PNG", help="also write a PNG of the binned sigmas and the fit")
    _config_args(cal)
    _overwrite_arg(cal)
    cal.set_defaults(func=cmd_calibrate_depth)
    return parser


def _intake_args(p: argparse.ArgumentParser, required: bool) -> None:
    when = "" if required else "with --imu: "
    p.add_argument("--imu-map", type=Path, metavar="MAP.yaml",
                   help=f"{when}which device is which segment (sensors: {{serial or label: r_thigh, ...}}), the "
                        "layout of a generic CSV (csv:), the clock offset (clock_offset_s:)")
    p.add_argument("--test", choices=("10mwt", "tug", "5xsts", "gait4m", "fga", "free"), required=required,
                   help=f"{when}{TESTS_HELP}")
    p.add_argument("--participant", required=required, help=f"{when}pseudonymous participant code, e.g. P07")
    p.add_argument("--rig", type=Path, metavar="RIG.yaml",
                   help=f"{when}camera pose (camera: position_m, yaw_deg, pitch_deg); default a level camera 1 m up")
    p.add_argument("--keypoints", type=Path, metavar="DIR_OR_CSV",
                   help=f"{when}2-D keypoints (OpenPose JSON folder or keypoints.csv); default: detected on the "
                        "camera file's colour frames")
    p.add_argument("--keypoints-in", choices=("depth", "color"),
                   help=f"{when}the image --keypoints' pixels are in: depth (default; the depth image or the left "
                        "infrared one) or color (registered to the depth image in the run with the camera "
                        "file's lens models and extrinsics)")
    p.add_argument("--imu-clock-offset", type=float, metavar="S",
                   help=f"{when}t_camera = t_imu + S; default: estimated by cross-correlation in the run")


def _import(args: argparse.Namespace, out: Path, config) -> object:
    from pipeline.intake import import_recording

    return import_recording(args.camera if hasattr(args, "camera") else args.recording, args.imu, out, args.test,
                            args.participant, imu_map=args.imu_map, rig=args.rig, keypoints=args.keypoints,
                            keypoints_in=args.keypoints_in or "depth", clock_offset_s=args.imu_clock_offset,
                            detector_config=config.perception.detector,
                            overwrite=args.overwrite, progress=_progress(args))


def cmd_import(args: argparse.Namespace) -> int:
    from pipeline.core.config import load_config

    summary = _import(args, args.out, load_config(args.config, args.set))
    print(f"wrote {summary.path}: {summary.n_frames} frames over {summary.duration_s:.1f} s, IMUs "
          f"{', '.join(summary.sensors)}, camera {'linked' if summary.camera_linked else 'copied'}, keypoints "
          f"{summary.keypoints}")
    return 0


def _fix_mapping_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument("--fix-imu-mapping", action="store_true",
                   help="relabel IMUs whose labels look swapped (left/right, thigh/shank) against vision, as the "
                        "warning names (sets perception.imu.fix_mapping)")
    p.add_argument("--camera-pose", choices=("given", "measured"),
                   help="camera_to_world: given (recording.yaml's, where there is one; the default) or measured "
                        "from the floor and the first walk (sets perception.camera_pose)")


def _mapping_override(args: argparse.Namespace) -> list[str]:
    """--fix-imu-mapping and --camera-pose as config overrides."""
    overrides = ["perception.imu.fix_mapping=true"] if getattr(args, "fix_imu_mapping", False) else []
    pose = getattr(args, "camera_pose", None)  # argparse checks it against its choices
    return overrides + ([] if pose is None else [f"perception.camera_pose={pose}"])


def _workers_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument("--workers", type=int, metavar="N",
                   help="worker processes for the depth stage's frames (default: the cores, at most 4; the result "
                        "is the same for any number)")


def _workers(args: argparse.Namespace) -> int:
    from pipeline.core.processes import cpu_count

    if args.workers is None:
        return min(4, cpu_count())
    if args.workers < 1:
        raise InputError("--workers", f"must be at least 1, found {args.workers}")
    return args.workers


def _overwrite_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument("--overwrite", action="store_true",
                   help="write into an --out that holds files koopgait did not write, replacing those named like "
                        "its outputs (other files, and any input, are never touched)")


def _config_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", type=Path, metavar="FILE.yaml", help="config YAML (default: configs/default.yaml)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override one config value, e.g. simulator.camera.subpixel_px=0.1 (repeatable)")


def cmd_simulate(args: argparse.Namespace) -> int:
    from pipeline.core.config import load_config
    from pipeline.simulator.recorder import simulate_recording, simulate_wall

    config = load_config(args.config, args.set).simulator
    progress = _progress(args)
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
    if args.imu:
        if args.test is None or args.participant is None:
            raise InputError("--imu", "a camera file with --imu needs --test and --participant too")
        if args.from_stage not in ("keypoints", "perception"):
            raise InputError("--imu", "imports the recording anew: run from the start (no --from)")
        summary = _import(args, args.out / "recording", config)
        print(f"imported {summary.path}: {summary.n_frames} frames, IMUs {', '.join(summary.sensors)}")
        args.recording, args.out = summary.path, args.out / "run"
    else:
        intake = ("imu_map", "test", "participant", "rig", "keypoints", "keypoints_in", "imu_clock_offset")
        given = [f"--{n.replace('_', '-')}" for n in intake if getattr(args, n) is not None]
        if given:
            raise InputError(given[0], "only goes with --imu (a camera file and IMU export files)")
    if args.rrd:
        from pipeline.rrd import check_rrd

        check_rrd(args.rrd)
        check_output_file(args.rrd, [args.recording, args.out], args.overwrite)
    processes = _workers(args)
    result = process_recording(args.recording, args.out, config, args.from_stage, args.to_stage or "outputs",
                               progress=_progress(args), processes=processes, overwrite=args.overwrite)
    for stage, seconds in result.timings_s.items():
        print(f"{stage:<12} {seconds:7.2f} s")
    if args.rrd:
        from pipeline.rrd import write_rrd
        from pipeline.run import posed_recording
        from pipeline.sources import open_recording, ros_topics

        recording = posed_recording(open_recording(args.recording, ros=ros_topics(config.perception.ros)),
                                    args.out)
        print(f"rerun recording: {write_rrd(recording, args.out, args.rrd, config)}")
        record_output_file(args.rrd, "run")
    print(f"output: {result.out_dir}")
    return 0


def cmd_live(args: argparse.Namespace) -> int:
    from pipeline.core.config import load_config
    from pipeline.live import live_session

    config = load_config(args.config, args.set + ([f"fusion.method={args.method}"] if args.method else []))
    camera = args.source.startswith("realsense")
    given = [f"--{n}" for n in ("test", "participant") if getattr(args, n) is not None]
    if given and not camera:
        raise InputError(given[0], "only goes with a connected camera (realsense); a recording has its own")
    summary = live_session(args.source if camera else Path(args.source), args.out, config, realtime=args.realtime,
                           overwrite=args.overwrite, test=args.test, participant=args.participant)
    latency = summary.latency_s
    print(f"live: {summary.n_frames} frames over {summary.duration_s:.1f} s; latency per keyframe median "
          f"{1e3 * latency['median_s']:.0f} ms, p95 {1e3 * latency['p95_s']:.0f} ms (the window itself "
          f"{1e3 * latency['window_s']:.0f} ms); stopped: {summary.stopped}")
    print(f"output: {summary.out_dir}")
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
            result = train_model(name, config, args.out / ARTIFACTS[name].name, progress=_progress(args),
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
                       scheduler=args.scheduler, progress=_progress(args), from_stage=args.from_stage,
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
    from pipeline.run import posed_recording

    recording = posed_recording(open_recording(args.truth), args.run_out)  # the pose the run used
    if recording.truth is None:
        raise RecordingError(args.truth, "has no truth/joints.csv to evaluate against")
    graph = load_stage(args.run_out, "graph")
    if graph.header.get("recording_id") != recording.meta.id:
        raise InputError(args.run_out, f"was made from recording {graph.header.get('recording_id')!r}, "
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
    result = compare_recording(args.recording, args.out, config, progress=_progress(args),
                               processes=_workers(args), overwrite=args.overwrite)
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
                       update=args.update_benchmarks, progress=_progress(args))
    print(result.describe())
    return 0


def cmd_config(args: argparse.Namespace) -> int:
    from pipeline.core.config import Config, config_yaml, explain, load_config

    config = Config() if args.builtin else load_config(args.config, args.set)
    print(config_yaml(config) if args.explain is None else explain(args.explain, config), end="")
    return 0


def cmd_inspect(args: argparse.Namespace) -> int:
    from pipeline.core.config import load_config
    from pipeline.core.recording import check_depth_files
    from pipeline.sources import open_recording, ros_topics
    from pipeline.outputs.summary import describe, overview_figure

    if args.figure is not None:
        check_output_file(args.figure, [args.recording], args.overwrite)
    config = load_config(args.config, args.set)
    recording = open_recording(args.recording, ros=ros_topics(config.perception.ros))
    check_depth_files(recording.depth_files, recording.meta.depth_intrinsics, deep=args.deep)
    print(describe(recording, decoded=args.deep))
    if args.figure is not None:
        overview_figure(recording, args.figure)
        record_output_file(args.figure, "inspect")
        print(f"figure: {args.figure}")
    return 0


def cmd_keypoints(args: argparse.Namespace) -> int:
    from perception.detector import keypoints_command
    from pipeline.core.config import load_config

    from pipeline.sources import ros_topics

    config = load_config(args.config, args.set)
    result = keypoints_command(args.input, args.out, config.perception.detector, progress=_progress(args),
                               overwrite=args.overwrite, ros=ros_topics(config.perception.ros, images=True))
    print(f"wrote {args.out / 'keypoints'}: {result.n_frames} frames, a person in {result.n_with_person} "
          f"({'depth' if result.registered else 'image'} pixels)")
    return 0


def cmd_calibrate_depth(args: argparse.Namespace) -> int:
    from perception.calibrate import calibrate_depth_noise, plot_calibration
    from perception.noise import save_noise_model
    from pipeline.core.config import load_config
    from pipeline.sources import open_recording

    config = load_config(args.config, args.set).perception.depth
    for path in (args.out, args.figure):
        if path is not None:
            check_output_file(path, [args.frames], args.overwrite)
    calibration = calibrate_depth_noise(open_recording(args.frames), config, progress=_progress(args))
    save_noise_model(calibration.model, args.out)
    record_output_file(args.out, "calibrate-depth")
    if args.figure is not None:
        plot_calibration(calibration, args.figure)
        record_output_file(args.figure, "calibrate-depth")
    m = calibration.model
    print(f"wrote {args.out}: sigma(z) = {m.a_m * 1000:.3f} mm + {m.b * 1000:.3f} mm/m z + "
          f"{m.c_per_m * 1000:.4f} mm/m^2 z^2 over {m.range_m[0]:.2f}-{m.range_m[1]:.2f} m")
    return 0


def _console_level(parser: argparse.ArgumentParser, args: argparse.Namespace) -> int:
    """WARNING; -v INFO, -vv DEBUG; -q ERROR; --log-level as given; --debug DEBUG (-v and -q may come before
    and after the command)."""
    verbose = args.verbose + getattr(args, "verbose_after", 0)
    if args.quiet and verbose:
        parser.error("-q/--quiet and -v/--verbose contradict each other; give one")
    if args.debug:
        return logging.DEBUG
    if args.log_level is not None:
        return getattr(logging, args.log_level)
    if args.quiet:
        return logging.ERROR
    return (logging.WARNING, logging.INFO)[verbose] if verbose < 2 else logging.DEBUG


def _progress(args: argparse.Namespace) -> bool:
    """Progress bars on a terminal, unless the console shows errors only."""
    return sys.stderr.isatty() and getattr(args, "console_level", logging.WARNING) <= logging.WARNING


def main(argv: list[str] | None = None) -> int:
    parser = _parser()
    args = parser.parse_args(argv)
    args.console_level = _console_level(parser, args)
    console = logging.StreamHandler()
    console.setLevel(args.console_level)
    console.setFormatter(logging.Formatter("%(levelname)s %(name)s: %(message)s"))
    root = logging.getLogger()
    level = root.level
    root.addHandler(console)
    root.setLevel(min(args.console_level, logging.INFO))  # run.log records INFO (pipeline.run)
    try:
        return run_cli(lambda: args.func(args), args.debug)
    finally:
        root.removeHandler(console)
        root.setLevel(level)


if __name__ == "__main__":
    sys.exit(main())
