"""The stage runner: `process_recording` runs keypoints -> perception -> init -> graph -> outputs (DESIGN.md
"Stages"); the keypoints stage only where the recording has colour images but no keypoints of its own.

Each stage reads the previous stage's artifact from `OUT/stages/` and writes its own, so a run can start
or stop at any stage; every stage is timed, the resolved config is saved as `OUT/config.yaml`, recording.yaml
with the camera pose used (given or measured) as `OUT/recording_resolved.yaml` and the log as `OUT/run.log`.
A run refused for a bad recording, artifact or --out leaves OUT as it was, or absent; a run that fails
later leaves the previous run's files as they were (pipeline.core.outdir).
"""

from __future__ import annotations

import contextlib
import logging
import time
from dataclasses import dataclass
from pathlib import Path

from pipeline.core.config import Config, config_hash, config_yaml
from pipeline.core.errors import InputError, KoopgaitError, atomic_file
from pipeline.core.outdir import OutputFolder, link_file, note_failure
from pipeline.core.recording import with_camera_pose
from pipeline.core.stages import STAGES, load_stage, save_stage, stage_path

log = logging.getLogger(__name__)

RUN_LOG = "run.log"
RESOLVED_RECORDING = "recording_resolved.yaml"


@dataclass(frozen=True)
class RunResult:
    out_dir: Path
    stages: tuple[str, ...]
    timings_s: dict[str, float]
    """Wall time per stage run, loading the recording included in the first."""


def stage_span(from_stage: str, to_stage: str) -> tuple[str, ...]:
    for name in (from_stage, to_stage):
        if name not in STAGES:
            raise InputError(None, f"unknown stage {name!r}; stages: {', '.join(STAGES)}")
    first, last = STAGES.index(from_stage), STAGES.index(to_stage)
    if first > last:
        raise InputError(None, f"--from {from_stage} comes after --to {to_stage}")
    return STAGES[first:last + 1]


def process_recording(recording_path: str | Path, out_dir: str | Path, config: Config,
                      from_stage: str = "keypoints", to_stage: str = "outputs",
                      progress: bool = False, processes: int = 1, overwrite: bool = False) -> RunResult:
    """Run the stages from `from_stage` to `to_stage` on one recording, writing into `out_dir`; the depth
    stage on `processes` processes (this one and helpers; the same result, sooner on idle cores).

    The recording, and for a later `from_stage` the artifact it reads, are checked, and `out_dir` is
    checked and locked (pipeline.core.outdir.OutputFolder: never an input, never a folder holding files koopgait
    did not write unless `overwrite`), before any stage runs. The run is assembled in a staging folder and
    replaces the previous run's files only when every stage has succeeded; a failed run leaves them as they
    were and appends its log and error to OUT/run.log. The keypoints stage is left out for a recording with
    keypoints of its own; a later stage of a recording without reads them from OUT/stages/keypoints.npz."""
    from pipeline.sources import open_recording, ros_topics

    span = stage_span(from_stage, to_stage)
    out = Path(out_dir)
    helpers = None
    held = _Held()  # what is logged while the inputs are checked reaches run.log too
    logging.getLogger().addHandler(held)
    try:
        if "perception" in span and processes > 1 and Path(recording_path).exists():
            from perception.depth import start_helpers

            helpers = start_helpers(processes)  # before the recording loads: their start-up overlaps it
        kept = [stage_path(out, s) for s in STAGES[:STAGES.index(span[0])] if s != "outputs"]
        try:
            colour = colour_options(recording_path, span)
            recording = open_recording(recording_path, realsense=colour,
                                       ros=ros_topics(config.perception.ros, images=colour is not None))
            span = _keypoint_span(recording, out, span)
            if kept and span[0] != "perception":  # the artifact it reads: present, readable, of this recording
                _check_same_recording(out, STAGES[STAGES.index(span[0]) - 1], recording)
        except KoopgaitError as exc:
            note_failure(out, "run", RUN_LOG, exc)
            raise
        with OutputFolder(out, "run", inputs=[recording_path], overwrite=overwrite, log_name=RUN_LOG) as folder:
            for path in kept:
                if path.exists():
                    link_file(path, folder.staging / path.relative_to(out))
            logging.getLogger().removeHandler(held)
            timings = run_stages(recording, folder.staging, config, span, progress, processes, helpers,
                                 held.records)
            helpers = None
        return RunResult(out, span, timings)
    finally:
        logging.getLogger().removeHandler(held)
        if helpers is not None:  # the run failed: wait, or a helper still starting outlives this process
            helpers.shutdown()


def colour_options(recording_path, span: tuple[str, ...]):
    """RealSense options decoding the camera file's colour stream (else its left infrared) where the keypoints
    stage may need it (None where not: a ROS bag's image topic is then not read either)."""
    from pipeline.core.recording import KEYPOINTS_CSV, KEYPOINTS_DIR

    root = Path(recording_path)
    if span[0] != "keypoints" or (root / KEYPOINTS_CSV).exists() or (root / KEYPOINTS_DIR).is_dir():
        return None
    from perception.readers import RealSenseOptions

    return RealSenseOptions(image="auto")


def _keypoint_span(recording, out: Path, span: tuple[str, ...]) -> tuple[str, ...]:
    """`span` without the keypoints stage for a recording with keypoints of its own; for one without, the
    check that the keypoints can be detected (span from keypoints) or were (OUT's keypoints artifact, read
    by a span from perception)."""
    from perception.stage import check_detectable

    if recording.keypoints is not None:
        if span == ("keypoints",):
            raise InputError(recording.path, "has keypoints of its own; the keypoints stage detects them only "
                                             "for a recording without")
        return tuple(s for s in span if s != "keypoints")
    if span[0] == "keypoints" or not stage_path(out, "keypoints").exists():
        check_detectable(recording)
    if span[0] == "perception":
        _check_same_recording(out, "keypoints", recording)
    return span


def run_stages(recording, work_dir: Path, config: Config, span: tuple[str, ...], progress: bool = False,
               processes: int = 1, helpers=None, held: list[logging.LogRecord] = ()) -> dict[str, float]:
    """The stages of `span` in `work_dir` (a staging folder holding the artifacts the first one reads):
    config.yaml, run.log (starting with the `held` records), stages/ and the outputs; the wall time of each
    stage. `helpers` (the depth stage's processes) are shut down here."""
    renderer = None
    try:
        with stage_log(work_dir, config, held):
            timings: dict[str, float] = {}
            start = time.perf_counter()
            recording = _detected_keypoints(recording, work_dir)
            for stage in span:
                if stage == "keypoints":
                    _run_keypoints(recording, work_dir, config, progress)
                    recording = _detected_keypoints(recording, work_dir)
                    timings[stage] = time.perf_counter() - start
                    log.info("stage %s: %.2f s", stage, timings[stage])
                    start = time.perf_counter()
                    continue
                if stage != "perception":
                    recording = posed_recording(recording, work_dir)
                if stage != "perception" and renderer is None and processes > 1 and span[-1] == "outputs" \
                        and config.outputs.report:
                    from pipeline.outputs.report import start_renderer

                    renderer = start_renderer()  # stages ahead of the report: its imports on a spare core
                if stage == "perception":
                    _run_perception(recording, work_dir, config, progress, processes, helpers)
                    if helpers is not None:
                        helpers.shutdown(wait=False)  # their exit (~0.2 s) off this process's path
                        helpers = None
                elif stage == "outputs":
                    _run_outputs(recording, work_dir, config, progress, renderer)
                else:
                    {"init": _run_init, "graph": _run_graph}[stage](recording, work_dir, config, progress)
                timings[stage] = time.perf_counter() - start
                log.info("stage %s: %.2f s", stage, timings[stage])
                start = time.perf_counter()
            return timings
    finally:
        if helpers is not None:
            helpers.shutdown()
        if renderer is not None:
            renderer.shutdown(wait=False, cancel_futures=True)


@contextlib.contextmanager
def stage_log(work_dir: Path, config: Config, held: list[logging.LogRecord] = ()):
    """`work_dir`/config.yaml written, and `work_dir`/run.log receiving the INFO and later records while the
    block runs (starting with the `held` ones)."""
    work_dir.mkdir(parents=True, exist_ok=True)
    with atomic_file(work_dir / "config.yaml") as f:
        f.write(config_yaml(config))
    handler = logging.FileHandler(work_dir / RUN_LOG)
    handler.setLevel(logging.INFO)
    handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
    for record in held:
        handler.emit(record)
    root = logging.getLogger()
    root.addHandler(handler)
    try:
        yield
    finally:
        root.removeHandler(handler)
        handler.close()


class _Held(logging.Handler):
    """The INFO and later records logged before the run's log file is open."""

    def __init__(self):
        super().__init__(logging.INFO)
        self.records: list[logging.LogRecord] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.records.append(record)


def _run_keypoints(recording, out: Path, config: Config, progress: bool) -> None:
    """Stage 0: keypoints detected on the colour frames, in depth-image pixels (perception.stage)."""
    from perception.stage import detect_keypoints, keypoint_arrays

    detections = detect_keypoints(recording, config.perception.detector, progress)
    arrays = keypoint_arrays(detections)
    save_stage(out, "keypoints", arrays, config_hash(config.perception.detector), recording.meta.id,
               {"detector": config.perception.detector.name, "n_with_person": int(arrays["person"].sum())})


def _detected_keypoints(recording, out_dir: Path):
    """The recording with the keypoints of OUT's keypoints artifact, where it has none of its own."""
    if recording.keypoints is not None or not stage_path(out_dir, "keypoints").exists():
        return recording
    from perception.stage import with_keypoints

    return with_keypoints(recording, load_stage(out_dir, "keypoints").arrays)


def _run_perception(recording, out: Path, config: Config, progress: bool, processes: int = 1,
                    helpers=None) -> None:
    from perception.stage import perceive, perception_arrays

    result = perceive(recording, config.perception, progress=progress, processes=processes, helpers=helpers)
    arrays, header = perception_arrays(result)
    save_stage(out, "perception", arrays, config_hash(config.perception), recording.meta.id, header)
    write_resolved_recording(with_camera_pose(recording, result.camera_pose), out)


def write_resolved_recording(recording, out: Path) -> None:
    """OUT/recording_resolved.yaml: recording.yaml with the camera_to_world the run used (given or measured).
    Not named recording.yaml, so a batch never takes a run's folder for a recording."""
    from pipeline.core.recording import write_meta

    write_meta(out / RESOLVED_RECORDING, recording.meta)  # out is the run's staging folder


def posed_recording(recording, out_dir: str | Path):
    """The recording with the camera_to_world its perception stage in `out_dir` used (given or measured);
    as it is where there is no perception artifact, or one written before the pose was stored."""
    path = stage_path(out_dir, "perception")
    if not path.exists():
        return recording
    pose = load_perception(out_dir).camera_pose
    return recording if pose is None else with_camera_pose(recording, pose)


def _run_init(recording, out: Path, config: Config, progress: bool) -> None:
    """The EKF initial guess (also the `ekf` method's estimate)."""
    from fusion.ekf import run_ekf
    from pipeline.estimate import contact_probability, fusion_inputs

    perception = load_perception(out)
    ekf = run_ekf(fusion_inputs(recording, perception, config), config.fusion.ekf)
    save_stage(out, "init", init_arrays(ekf, contact_probability(perception, ekf.t_s)),
               config_hash(config.fusion.ekf), recording.meta.id, {"n_rejected": ekf.n_rejected, "wall_s": ekf.wall_s})


def init_arrays(ekf, contacts=None) -> dict:
    """The init stage's artifact arrays: the EKF's estimate (root, rotations, lengths: the graph's starting
    point; joints and their sigmas) and the contact probabilities (K, 2), where there are any."""
    arrays = {"t_s": ekf.t_s, "joints_m": ekf.joints_m, "joint_sigma_m": ekf.joint_sigma_m, "root_m": ekf.root_m,
              "R_world_link": ekf.R_world_link, "lengths_m": ekf.lengths_m}
    if contacts is not None:
        arrays["contact_probability"] = contacts
    return arrays


def _run_graph(recording, out: Path, config: Config, progress: bool) -> None:
    """The estimate of config.fusion.method; vision and ekf skip the graph but are stored the same way."""
    import numpy as np

    from pipeline.estimate import fusion_inputs, run_graph

    method = config.fusion.method
    perception = load_perception(out)
    init = load_stage(out, "init")
    unknown = np.full(len(init.arrays["t_s"]), -1, np.int8)
    header: dict = {"method": method}
    if method == "vision":
        arrays = {"t_s": perception.keypoints.t_s, "joints_m": perception.vision_world_m, "activity": unknown}
    elif method == "ekf":
        arrays = {k: init.arrays[k] for k in ("t_s", "joints_m", "joint_sigma_m")} | {"activity": unknown}
        header["joint_sigma"] = "EKF"
    else:
        inputs = fusion_inputs(recording, perception, config, init.arrays.get("contact_probability"))
        initial = _Initial(init.arrays["root_m"], init.arrays["R_world_link"], init.arrays["lengths_m"],
                           init.arrays["joint_sigma_m"])
        arrays, graph_header = graph_arrays(run_graph(inputs, initial, config))
        header |= graph_header
    save_stage(out, "graph", arrays, config_hash(config.fusion), recording.meta.id, header)


def graph_arrays(result) -> tuple[dict, dict]:
    """The graph stage's artifact arrays and header fields of a fusion.graph.GraphResult."""
    arrays = {"t_s": result.t_s, "joints_m": result.joints_m, "root_m": result.root_m,
              "R_world_link": result.R_world_link, "lengths_m": result.lengths_m, "activity": result.activity}
    header: dict = {}
    if result.joint_sigma_m is not None:  # the graph's marginals (marginals, batch; fixed_lag_sigma)
        arrays["joint_sigma_m"] = result.joint_sigma_m
        header["joint_sigma"] = "graph marginals"
    if result.joint_cov_m2 is not None:  # the batch's: the joints of a keyframe correlated
        arrays["joint_cov_m2"] = result.joint_cov_m2
    header |= {"iterations": result.iterations, "final_error": result.final_error,
               "converged": result.converged, "timings_s": result.timings_s,
               "progression_scale": result.progression_scale,
               "roll_velocity_m_s": None if result.roll_velocity_m_s is None else result.roll_velocity_m_s.tolist(),
               "notes": list(result.notes),
               "segments": [list(b) for b in result.segments], "imus": imu_calibrations(result.imu)}
    return arrays, header


def imu_calibrations(imus) -> dict:
    """Per IMU the graph used (fusion.factors.ImuCalibration): its sensor-to-link rotation R_link_sensor, whether
    that was calibrated or given, the calibration's RMS axis residual (rad; None when given) and the gyro bias
    subtracted (perception's, from still periods, or zero: run.log says which)."""
    import numpy as np

    return {c.sensor: {"R_link_sensor": np.asarray(c.R_link_sensor).tolist(),
                       "mounting": "calibrated" if c.mounting_calibrated else "given",
                       "residual_rad": None if not np.isfinite(c.residual_rad) else float(c.residual_rad),
                       "gyro_bias_rad_s": np.asarray(c.gyro_bias_rad_s).tolist()}
            for c in imus}


def _run_outputs(recording, out: Path, config: Config, progress: bool, renderer=None) -> None:
    """joints.csv, angles.csv, events.csv, outcomes.json, joints.trc/.c3d and report.html (rendered by
    `renderer`, a report.start_renderer process, if given)."""
    from pipeline.outputs.stage import write_outputs

    write_outputs(recording, out, config, renderer)


@dataclass(frozen=True)
class _Initial:
    root_m: object
    R_world_link: object
    lengths_m: object
    joint_sigma_m: object
    """The EKF's: it weighs the keyframes of the IMU mounting calibration (far ones count less)."""


def _check_same_recording(out: Path, stage: str, recording) -> None:
    artifact_id = load_stage(out, stage).header.get("recording_id")
    if artifact_id != recording.meta.id:
        raise InputError(out / "stages" / f"{stage}.npz", f"comes from recording {artifact_id!r}, not "
                                                         f"{recording.meta.id!r}; re-run from that stage")


def load_perception(out_dir: str | Path):
    """The perception stage's result, read back from its artifact."""
    from perception.stage import perception_from_arrays

    artifact = load_stage(out_dir, "perception")
    return perception_from_arrays(artifact.arrays, artifact.header)
