"""The outputs stage (DESIGN.md "Stages", 4): joints, joint angles, gait events, clinical outcomes,
exports and the report, from the graph stage's artifact (and the init stage's contacts and sigmas).

Every file is rendered in memory first and only then written, each through `atomic_file`: a failure
while computing leaves the folder as it was, and a crash while writing never leaves half a file. Output
files of an earlier run that this run does not write (the report switched off, no sigma) are removed.

    OUT/joints.csv       motion CSV (t_s, {joint}_{x,y,z}, {joint}_sigma_m, activity), world frame, metres;
                         the 3-D sigma per joint is the graph artifact's (the graph's marginals, with
                         outputs.joint_sigma_floor_m added: calibrated_sigmas) or else the EKF's (none
                         for the vision method); outcomes.json says which
    OUT/angles.csv       t_s, hip and knee flexion per side in degrees (pipeline.outputs.outcomes)
    OUT/events.csv       t_s, foot, event (heel strikes and toe-offs)
    OUT/outcomes.json    clinical outcomes with units and the times/keyframes they came from; "notes": the
                         warnings about the recording (perception stage) and about outcomes left out;
                         "definitions": what each of the test's outcomes is (outcomes.outcome_definitions);
                         "camera_pose": the camera_to_world used (source given | measured, height_m,
                         pitch_deg, roll_deg, yaw_deg; perception.stage.resolve_camera_pose)
    OUT/joints.trc       OpenSim TRC
    OUT/joints.c3d       C3D (ezc3d), with the gait events
    OUT/report.html      one self-contained page (config outputs.report)
"""

from __future__ import annotations

import json
import logging
import math
from pathlib import Path

import numpy as np

from pipeline import __version__
from pipeline.core.config import Config, config_hash
from pipeline.core.errors import InputError, atomic_file
from pipeline.core.records import Recording
from pipeline.core.stages import load_stage, stage_path

log = logging.getLogger(__name__)

OUTPUT_FILES = ("joints.csv", "angles.csv", "events.csv", "outcomes.json", "joints.trc",
                "joints.c3d", "report.html")


def _jsonable(value):
    """Plain JSON data: numpy scalars and arrays to Python, NaN/inf to None."""
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple, np.ndarray)):
        return [_jsonable(v) for v in (value.tolist() if isinstance(value, np.ndarray) else value)]
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def _on_keyframes(t_s: np.ndarray, source_t_s: np.ndarray, values: np.ndarray) -> np.ndarray:
    """values (N, ...) sampled at source_t_s, at t_s (K,): as is when the clocks agree, else linearly."""
    if len(source_t_s) == len(t_s) and np.allclose(source_t_s, t_s, atol=1e-6):
        return values
    flat = values.reshape(len(source_t_s), -1)
    out = np.stack([np.interp(t_s, source_t_s, flat[:, c], left=np.nan, right=np.nan)
                    for c in range(flat.shape[1])], -1)
    return out.reshape((len(t_s),) + values.shape[1:])


def calibrated_sigmas(sigma_m: np.ndarray, cov_m2: np.ndarray | None, floor_m
                      ) -> tuple[np.ndarray, np.ndarray | None]:
    """The graph's joint sigmas (K, 7, 3) and covariances (K, 21, 21, joint-major, or None) with each
    joint's floor_m (7,) (config outputs.joint_sigma_floor_m) added in quadrature to every coordinate:
    an error independent of the graph's, the same for the three axes."""
    floor = np.asarray(floor_m, dtype=float)
    sigma = np.sqrt(np.asarray(sigma_m, dtype=float) ** 2 + floor[:, None] ** 2)
    if cov_m2 is not None:
        cov_m2 = np.asarray(cov_m2, dtype=float) + np.diag(np.repeat(floor ** 2, 3))
    return sigma, cov_m2


def write_outputs(recording: Recording, out_dir: str | Path, config: Config, renderer=None) -> tuple[Path, ...]:
    """Compute every output of one processed recording and write them into out_dir; returns their paths.
    The report is rendered by `renderer` (report.start_renderer) while the rest is computed, if given."""
    from pipeline.outputs import exports
    from pipeline.outputs.outcomes import ANGLE_NAMES, outcome_definitions
    from pipeline.outputs.report import in_renderer

    out = Path(out_dir)
    cfg = config.outputs
    graph = load_stage(out, "graph")
    if graph.header.get("recording_id") != recording.meta.id:
        raise InputError(stage_path(out, "graph"), f"comes from recording {graph.header.get('recording_id')!r}, "
                                                   f"not {recording.meta.id!r}; re-run from that stage")
    init = load_stage(out, "init") if stage_path(out, "init").exists() else None
    perception = load_stage(out, "perception").header if stage_path(out, "perception").exists() else {}
    perception_notes = perception.get("notes", [])
    camera_pose = {k: v for k, v in perception.get("camera_pose", {}).items()
                   if k not in ("R_world_camera", "t_world_camera_m")}
    t_s = np.asarray(graph.arrays["t_s"], dtype=float)
    joints = np.asarray(graph.arrays["joints_m"], dtype=float)
    activity = np.asarray(graph.arrays.get("activity", np.full(len(t_s), -1)), dtype=np.int8)
    method = graph.header.get("method", "unknown")
    contact = sigma = cov = None
    if init is not None and "contact_probability" in init.arrays:
        contact = _on_keyframes(t_s, init.arrays["t_s"], init.arrays["contact_probability"])
    if "joint_sigma_m" in graph.arrays:
        sigma, cov = graph.arrays["joint_sigma_m"], graph.arrays.get("joint_cov_m2")
        sigma_source = {"graph marginals": f"{method} graph: marginal covariances at its solution"
                                           + (" (fixed lag: as each keyframe left the window)"
                                              if cov is None else ""),
                        "EKF": "EKF estimate"}.get(graph.header.get("joint_sigma"), f"{method} estimate")
        if graph.header.get("joint_sigma") == "graph marginals" and any(cfg.joint_sigma_floor_m):
            sigma, cov = calibrated_sigmas(sigma, cov, cfg.joint_sigma_floor_m)
            sigma_source += (", with each joint's floor (outputs.joint_sigma_floor_m, "
                             f"{', '.join(f'{1000 * f:g}' for f in cfg.joint_sigma_floor_m)} mm) added in quadrature")
    elif init is not None and "joint_sigma_m" in init.arrays and method != "vision":
        sigma = _on_keyframes(t_s, init.arrays["t_s"], init.arrays["joint_sigma_m"])
        sigma_source = ("EKF initial guess (init stage); the graph's own marginals are not computed "
                        "(fusion.graph.marginals or fusion.graph.fixed_lag_sigma off)")

    meta = recording.meta
    truth = recording.truth if cfg.report else None
    angles, (events, event_source), outcomes, true_outcomes = in_renderer(
        renderer, _outcome_products, t_s, joints, activity, contact, meta.test, meta.course, truth, cfg, sigma, cov)()
    outcomes = {"recording_id": meta.id, "participant": meta.participant, "method": method,
                "koopgait_version": __version__, "config_hash": config_hash(cfg), **outcomes}
    # the recording's, the estimator's, then the outcomes'
    outcomes["notes"] = [*perception_notes, *graph.header.get("notes", []), *outcomes.get("notes", [])]
    if camera_pose:
        outcomes["camera_pose"] = camera_pose
    if graph.header.get("imus"):
        outcomes["imus"] = graph.header["imus"]
    if sigma is not None:
        outcomes["joint_sigma"] = sigma_source
    outcomes["definitions"] = outcome_definitions(meta.test, cfg)
    report = _report(recording, t_s, joints, activity, angles, events, outcomes, true_outcomes, method, config,
                     renderer) if cfg.report else None
    files: dict[str, bytes] = {
        "joints.csv": exports.motion_csv_bytes(t_s, joints, activity, sigma),
        "angles.csv": exports.angles_csv_bytes(t_s, angles, ANGLE_NAMES),
        "events.csv": exports.events_csv_bytes(events),
        "outcomes.json": (json.dumps(_jsonable(outcomes), indent=2, allow_nan=False) + "\n").encode(),
        "joints.trc": exports.trc_bytes(t_s, joints, cfg.export_units, cfg.trc_axes),
        "joints.c3d": exports.c3d_bytes(t_s, joints, cfg.export_units, events),
    }
    if report is not None:
        files["report.html"] = report().encode()
    paths = []
    for name in OUTPUT_FILES:
        if name in files:
            path = out / name
            with atomic_file(path, "wb") as f:
                f.write(files[name])
            paths.append(path)
    stale = [out / name for name in OUTPUT_FILES if name not in files and (out / name).exists()]
    for path in stale:  # from an earlier run with other options; it no longer matches the estimate
        path.unlink()
    log.info("outputs: %s (events from %s)%s", ", ".join(p.name for p in paths), event_source,
             f"; removed stale {', '.join(p.name for p in stale)}" if stale else "")
    return tuple(paths)


def _outcome_products(t_s, joints, activity, contact, test: str, course, truth, cfg, sigma=None, cov=None):
    """Joint angles, (gait events, their source), clinical outcomes of the estimate (their intervals from
    the joint sigmas (K, 7, 3) or covariances (K, 21, 21), if any), and those of `truth` (a recording's
    truth, or None): what the outputs compute from the skeleton (scipy.signal's filters and peaks)."""
    from pipeline.outputs.outcomes import clinical_outcomes, gait_events, joint_angles, outcomes_of_truth

    return (joint_angles(t_s, joints, cfg.angle_lowpass_hz, cfg), gait_events(t_s, joints, contact, cfg),
            clinical_outcomes(t_s, joints, activity, test, course, contact, cfg, sigma, cov),
            None if truth is None else outcomes_of_truth(truth, test, course, cfg))


def _report(recording: Recording, t_s, joints, activity, angles, events, outcomes, true_outcomes,
            method: str, config: Config, renderer=None):
    """A function that returns the report's HTML (report.render_report: drawn by `renderer` if given)."""
    from pipeline.outputs.evaluate import evaluate_estimate
    from pipeline.outputs.outcomes import ANGLE_NAMES
    from pipeline.outputs.report import ReportData, render_report

    truth = recording.truth
    scores = None if truth is None else evaluate_estimate(t_s, joints, truth.joints, recording.meta.camera_pose)
    data = ReportData(recording.meta.id, recording.meta.test, method, t_s, joints, activity, angles,
                      ANGLE_NAMES, events, outcomes, recording.meta.camera_pose,
                      None if truth is None else truth.joints, true_outcomes, scores)
    return render_report(data, config.outputs.report_dpi, renderer)
