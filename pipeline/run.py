"""The stage runner: `process_recording` runs perception -> init -> graph -> outputs (DESIGN.md "Stages").

Each stage reads the previous stage's artifact from `OUT/stages/` and writes its own, so a run can start
or stop at any stage; every stage is timed, the resolved config is saved as `OUT/config.yaml` and the
log as `OUT/run.log`. Nothing is written before the inputs are checked and the first stage has its
result: a run refused for a bad recording or artifact leaves OUT as it was, or absent.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from pathlib import Path

from pipeline.config import Config, config_hash, config_yaml
from pipeline.errors import InputError, atomic_file
from pipeline.stages import STAGES, load_stage, save_stage

log = logging.getLogger(__name__)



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
                      from_stage: str = "perception", to_stage: str = "outputs",
                      progress: bool = False, processes: int = 1) -> RunResult:
    """Run the stages from `from_stage` to `to_stage` on one recording, writing into `out_dir`; the depth
    stage on `processes` processes (this one and helpers; the same result, sooner on idle cores).

    The recording, and for a later `from_stage` the artifact it reads, are checked before anything is
    written; `out_dir`, its config.yaml and run.log appear with the first stage's result."""
    from pipeline.sources import open_recording

    span = stage_span(from_stage, to_stage)
    output = _Output(Path(out_dir), config)
    root = logging.getLogger()
    root.addHandler(output.log)
    renderer = helpers = None
    try:
        timings: dict[str, float] = {}
        start = time.perf_counter()
        if span[0] == "perception" and processes > 1 and Path(recording_path).exists():
            from perception.depth import start_helpers

            helpers = start_helpers(processes)  # before the recording loads: their start-up overlaps it
        recording = open_recording(recording_path)
        if span[0] != STAGES[0]:  # the artifact the first stage reads: present, readable, of this recording
            _check_same_recording(output.path, STAGES[STAGES.index(span[0]) - 1], recording)
        for stage in span:
            if stage != "perception" and renderer is None and processes > 1 and span[-1] == "outputs" \
                    and config.outputs.report:
                from pipeline.report import start_renderer

                renderer = start_renderer()  # stages ahead of the report: its imports on a spare core
            if stage == "perception":
                _run_perception(recording, output, config, progress, processes, helpers)
                if helpers is not None:
                    helpers.shutdown(wait=False)  # their exit (~0.2 s) off this process's path
                    helpers = None
            elif stage == "outputs":
                _run_outputs(recording, output, config, progress, renderer)
            else:
                {"init": _run_init, "graph": _run_graph}[stage](recording, output, config, progress)
            timings[stage] = time.perf_counter() - start
            log.info("stage %s: %.2f s", stage, timings[stage])
            start = time.perf_counter()
        return RunResult(output.path, span, timings)
    finally:
        if helpers is not None:  # the run failed: wait, or a helper still starting outlives this process
            helpers.shutdown()
        if renderer is not None:
            renderer.shutdown(wait=False, cancel_futures=True)
        root.removeHandler(output.log)
        output.log.close()


class _RunLog(logging.Handler):
    """The run's log records (INFO and up): held in memory until OUT/run.log is opened, then written there."""

    def __init__(self):
        super().__init__(logging.INFO)
        self.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
        self._held: list[logging.LogRecord] = []
        self._file: logging.FileHandler | None = None

    def emit(self, record: logging.LogRecord) -> None:
        if self._file is None:
            self._held.append(record)
        else:
            self._file.emit(record)

    def open(self, path: Path) -> None:
        with self.lock:
            self._file = logging.FileHandler(path)
            self._file.setFormatter(self.formatter)
            for record in self._held:
                self._file.emit(record)
            self._held.clear()

    def close(self) -> None:
        if self._file is not None:
            self._file.close()
        super().close()


class _Output:
    """The output folder, made on first use: `open()` creates OUT and writes config.yaml and run.log when a
    stage has a result to save. `path` may not exist before."""

    def __init__(self, path: Path, config: Config):
        if path.exists() and not path.is_dir():
            raise InputError(path, "exists and is not a folder; choose another --out")
        self.path, self.log = path, _RunLog()
        self._config = config
        self._open = False

    def open(self) -> Path:
        if not self._open:
            try:
                self.path.mkdir(parents=True, exist_ok=True)
            except OSError as exc:
                raise InputError(self.path, f"cannot create the output folder ({exc.strerror or exc})") from None
            with atomic_file(self.path / "config.yaml") as f:
                f.write(config_yaml(self._config))
            self.log.open(self.path / "run.log")
            self._open = True
        return self.path


def _run_perception(recording, output: _Output, config: Config, progress: bool, processes: int = 1,
                    helpers=None) -> None:
    from perception.stage import perceive, perception_arrays

    result = perceive(recording, config.perception, progress=progress, processes=processes, helpers=helpers)
    arrays, header = perception_arrays(result)
    save_stage(output.open(), "perception", arrays, config_hash(config.perception), recording.meta.id, header)


def _run_init(recording, output: _Output, config: Config, progress: bool) -> None:
    """The EKF initial guess (also the `ekf` method's estimate)."""
    from fusion.ekf import run_ekf
    from pipeline.estimate import contact_probability, fusion_inputs

    perception = load_perception(output.path)
    ekf = run_ekf(fusion_inputs(recording, perception, config), config.fusion.ekf)
    arrays = {"t_s": ekf.t_s, "joints_m": ekf.joints_m, "joint_sigma_m": ekf.joint_sigma_m, "root_m": ekf.root_m,
              "R_world_link": ekf.R_world_link, "lengths_m": ekf.lengths_m}
    contacts = contact_probability(perception, ekf.t_s)
    if contacts is not None:
        arrays["contact_probability"] = contacts
    save_stage(output.open(), "init", arrays, config_hash(config.fusion.ekf), recording.meta.id,
               {"n_rejected": ekf.n_rejected, "wall_s": ekf.wall_s})


def _run_graph(recording, output: _Output, config: Config, progress: bool) -> None:
    """The estimate of config.fusion.method; vision and ekf skip the graph but are stored the same way."""
    import numpy as np

    from pipeline.estimate import fusion_inputs, run_graph

    method = config.fusion.method
    perception = load_perception(output.path)
    init = load_stage(output.path, "init")
    unknown = np.full(len(init.arrays["t_s"]), -1, np.int8)
    header: dict = {"method": method}
    if method == "vision":
        arrays = {"t_s": perception.keypoints.t_s, "joints_m": perception.vision_world_m, "activity": unknown}
    elif method == "ekf":
        arrays = {k: init.arrays[k] for k in ("t_s", "joints_m", "joint_sigma_m")} | {"activity": unknown}
    else:
        inputs = fusion_inputs(recording, perception, config, init.arrays.get("contact_probability"))
        initial = _Initial(init.arrays["root_m"], init.arrays["R_world_link"], init.arrays["lengths_m"],
                           init.arrays["joint_sigma_m"])
        result = run_graph(inputs, initial, config)
        arrays = {"t_s": result.t_s, "joints_m": result.joints_m, "root_m": result.root_m,
                  "R_world_link": result.R_world_link, "lengths_m": result.lengths_m, "activity": result.activity}
        header |= {"iterations": result.iterations, "final_error": result.final_error,
                   "converged": result.converged, "timings_s": result.timings_s,
                   "progression_scale": result.progression_scale}
    save_stage(output.open(), "graph", arrays, config_hash(config.fusion), recording.meta.id, header)


def _run_outputs(recording, output: _Output, config: Config, progress: bool, renderer=None) -> None:
    """joints.csv, angles.csv, events.csv, outcomes.json, joints.trc/.c3d and report.html (rendered by
    `renderer`, a report.start_renderer process, if given)."""
    from pipeline.outputs import write_outputs

    write_outputs(recording, output.open(), config, renderer)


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
