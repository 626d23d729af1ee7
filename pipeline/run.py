"""The stage runner: `process_recording` runs perception -> init -> graph -> outputs (DESIGN.md "Stages").

Each stage reads the previous stage's artifact from `OUT/stages/` and writes its own, so a run can start
or stop at any stage; every stage is timed, the resolved config is saved as `OUT/config.yaml` and the
log as `OUT/run.log`.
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
                      progress: bool = False) -> RunResult:
    """Run the stages from `from_stage` to `to_stage` on one recording, writing into `out_dir`."""
    from pipeline.sources import open_recording

    span = stage_span(from_stage, to_stage)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    handler = logging.FileHandler(out / "run.log")
    handler.setLevel(logging.INFO)
    handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
    logging.getLogger().addHandler(handler)
    try:
        with atomic_file(out / "config.yaml") as f:
            f.write(config_yaml(config))
        timings: dict[str, float] = {}
        start = time.perf_counter()
        recording = open_recording(recording_path)
        for stage in span:
            {"perception": _run_perception, "init": _run_init, "graph": _run_graph, "outputs": _run_outputs}[stage](
                recording, out, config, progress)
            timings[stage] = time.perf_counter() - start
            log.info("stage %s: %.2f s", stage, timings[stage])
            start = time.perf_counter()
        return RunResult(out, span, timings)
    finally:
        logging.getLogger().removeHandler(handler)
        handler.close()


def _run_perception(recording, out: Path, config: Config, progress: bool) -> None:
    from perception.stage import perceive, perception_arrays

    result = perceive(recording, config.perception, progress=progress)
    arrays, header = perception_arrays(result)
    save_stage(out, "perception", arrays, config_hash(config.perception), recording.meta.id, header)


def _run_init(recording, out: Path, config: Config, progress: bool) -> None:
    """The EKF initial guess (also the `ekf` method's estimate)."""
    from fusion.ekf import run_ekf
    from pipeline.estimate import contact_probability, fusion_inputs

    perception = load_perception(out)
    _check_same_recording(out, "perception", recording)
    ekf = run_ekf(fusion_inputs(recording, perception, config), config.fusion.ekf)
    arrays = {"t_s": ekf.t_s, "joints_m": ekf.joints_m, "joint_sigma_m": ekf.joint_sigma_m, "root_m": ekf.root_m,
              "R_world_link": ekf.R_world_link, "lengths_m": ekf.lengths_m}
    contacts = contact_probability(perception, ekf.t_s)
    if contacts is not None:
        arrays["contact_probability"] = contacts
    save_stage(out, "init", arrays, config_hash(config.fusion.ekf), recording.meta.id,
               {"n_rejected": ekf.n_rejected, "wall_s": ekf.wall_s})


def _run_graph(recording, out: Path, config: Config, progress: bool) -> None:
    """The estimate of config.fusion.method; vision and ekf skip the graph but are stored the same way."""
    import numpy as np

    from pipeline.estimate import fusion_inputs, run_graph

    method = config.fusion.method
    perception = load_perception(out)
    init = load_stage(out, "init")
    _check_same_recording(out, "init", recording)
    unknown = np.full(len(init.arrays["t_s"]), -1, np.int8)
    header: dict = {"method": method}
    if method == "vision":
        arrays = {"t_s": perception.keypoints.t_s, "joints_m": perception.vision_world_m, "activity": unknown}
    elif method == "ekf":
        arrays = {k: init.arrays[k] for k in ("t_s", "joints_m", "joint_sigma_m")} | {"activity": unknown}
    else:
        inputs = fusion_inputs(recording, perception, config, init.arrays.get("contact_probability"))
        initial = _Initial(init.arrays["root_m"], init.arrays["R_world_link"], init.arrays["lengths_m"])
        result = run_graph(inputs, initial, config)
        arrays = {"t_s": result.t_s, "joints_m": result.joints_m, "root_m": result.root_m,
                  "R_world_link": result.R_world_link, "lengths_m": result.lengths_m, "activity": result.activity}
        header |= {"iterations": result.iterations, "final_error": result.final_error,
                   "converged": result.converged, "timings_s": result.timings_s}
    save_stage(out, "graph", arrays, config_hash(config.fusion), recording.meta.id, header)


def _run_outputs(recording, out: Path, config: Config, progress: bool) -> None:
    """joints.csv, angles.csv, events.csv, outcomes.json, joints.trc/.c3d and report.html."""
    from pipeline.outputs import write_outputs

    write_outputs(recording, out, config)


@dataclass(frozen=True)
class _Initial:
    root_m: object
    R_world_link: object
    lengths_m: object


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
