"""`koopgait run ... --rrd FILE`: a rerun recording (https://rerun.io, the optional extra `koopgait[viz]`,
rerun-sdk) of one processed recording, for interactive 3-D viewing over time (`rerun FILE`).

Entities, world frame (z up), on the timeline `time` (seconds from the recording's first depth frame):

    world/camera                      camera-to-world transform and the depth camera's pinhole
    world/camera/image/keypoints      the tracked 2-D keypoints (the 7 joints), depth-image pixels
    world/person_points               the person's filtered point cloud (the depth stage's Open3D filters)
    world/skeleton/<method>           the estimated joints and links per keyframe
    world/skeleton/truth              the ground truth at the keyframes, when the recording has it

It reads the perception and graph stage artifacts of OUT, so it runs after those stages (at the end of
`koopgait run`, or later with `--from outputs`). The file is written beside its final name and renamed
when complete. An .rrd holds rerun's own wall-clock log times, so unlike koopgait's other outputs it is
not byte-reproducible.
"""

from __future__ import annotations

import importlib.util
import os
from pathlib import Path

import numpy as np

from pipeline.core.config import Config
from pipeline.core.errors import InputError, MissingExtraError
from pipeline.core.outdir import temporary_sibling
from pipeline.core.records import Recording
from pipeline.core.skeleton import JOINTS, LINKS

VIZ_EXTRA = "pip install 'koopgait[viz]'"
MAX_POINTS_PER_FRAME = 5000
"""The point cloud is thinned to this many points per frame (rerun files stay tens of MB)."""


def check_rrd(path: str | Path) -> None:
    """Refuse early, before any work: a file name that is not .rrd, or rerun-sdk not installed."""
    if Path(path).suffix != ".rrd":
        raise InputError(path, "the rerun recording must be a .rrd file")
    if importlib.util.find_spec("rerun") is None:
        raise MissingExtraError(f"--rrd needs rerun-sdk, which is not installed: {VIZ_EXTRA}")


def _links(joints_m: np.ndarray) -> list[np.ndarray]:
    """Line strips of one skeleton (7, 3); links with a missing joint are left out."""
    return [joints_m[[p, c]] for p, c in LINKS if np.isfinite(joints_m[[p, c]]).all()]


def write_rrd(recording: Recording, out_dir: str | Path, path: str | Path, config: Config) -> Path:
    """Write the rerun recording of OUT's perception and graph artifacts to `path`; returns it."""
    check_rrd(path)
    import rerun as rr

    from perception.depth import person_points, usable_keypoints
    from pipeline.outputs.evaluate import truth_at
    from pipeline.run import load_perception
    from pipeline.core.stages import load_stage

    path = Path(path)
    perception = load_perception(out_dir)
    graph = load_stage(out_dir, "graph")
    method = graph.header.get("method", "estimate")
    keypoints, depth = perception.keypoints, perception.depth
    K = recording.meta.depth_intrinsics
    pose = recording.meta.camera_pose
    t0 = float(recording.depth_t_s[0])
    path.parent.mkdir(parents=True, exist_ok=True)
    partial = temporary_sibling(path, "partial")
    stream = rr.RecordingStream("koopgait", recording_id=recording.meta.id)
    try:
        stream.save(partial)
        stream.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        stream.log("world/camera", rr.Transform3D(translation=pose.t_world_camera_m, mat3x3=pose.R_world_camera),
                   static=True)
        stream.log("world/camera/image", rr.Pinhole(image_from_camera=K.matrix, width=K.width_px,
                                                    height=K.height_px, camera_xyz=rr.ViewCoordinates.RDF),
                   static=True)
        depth_config = config.perception.depth
        for i, t in enumerate(recording.depth_t_s):
            stream.set_time("time", duration=float(t) - t0)
            ok = usable_keypoints(keypoints.uv_px[i], keypoints.confidence[i], K, depth_config.min_keypoint_confidence)
            if not ok.any():
                continue
            stream.log("world/camera/image/keypoints",
                       rr.Points2D(keypoints.uv_px[i][ok], labels=[JOINTS[j] for j in np.flatnonzero(ok)]))
            points, _ = person_points(recording.depth_m(i), keypoints.uv_px[i][ok], K, depth.floor_plane, depth.noise,
                                      depth_config)
            points = points[:: max(1, -(-len(points) // MAX_POINTS_PER_FRAME))]
            stream.log("world/person_points", rr.Points3D(pose.to_world(points), radii=0.01))
        skeletons = {method: np.asarray(graph.arrays["joints_m"], dtype=float)}
        t_keyframes = np.asarray(graph.arrays["t_s"], dtype=float)
        if recording.truth is not None:
            skeletons["truth"] = truth_at(recording.truth.joints, t_keyframes)
        for name, joints in skeletons.items():
            for t, frame in zip(t_keyframes, joints):
                stream.set_time("time", duration=float(t) - t0)
                seen = np.isfinite(frame).all(axis=1)
                stream.log(f"world/skeleton/{name}/joints", rr.Points3D(frame[seen], radii=0.03,
                                                                        labels=[JOINTS[j] for j in np.flatnonzero(seen)]))
                stream.log(f"world/skeleton/{name}/links", rr.LineStrips3D(_links(frame), radii=0.015))
        stream.flush()
        stream.disconnect()
        os.replace(partial, path)
    except BaseException:
        partial.unlink(missing_ok=True)
        raise
    return path
