"""The depth stage (DESIGN.md "Stages", perception): the depth of every joint, per camera frame, in Open3D.

Per frame: the keypoints' padded bounding box -> point cloud of that box only (Open3D tensor
`create_from_depth_image`, every k-th pixel to stay within a point budget) -> points near the floor
removed (the floor plane is fitted once per recording) -> statistical outlier removal -> voxel
downsampling -> for each keypoint, the points projecting within a radius of it: the median of their
nearest substantial depth cluster is the depth of the body surface; the joint centre lies
`surface_offset_m` behind it. The sigma combines the noise model, the cluster's spread, the number of independent noise
samples in the window, and the uncertainty of the offset. Over the recording, a joint whose window
holds only the other leg's surface (a side view) is put behind that leg, or made invalid
(`hidden_leg_joints`); a knee the person's own hips hide, seen from behind while seated, loses its depth
(`hidden_knees`).

Depth is z along the optical axis of the depth camera (x right, y down, z forward), metres. Planes are
(n_x, n_y, n_z, d) with n . p + d = 0, unit n, oriented so that the camera (p = 0) is on the positive
side: d is the camera's distance from the plane.

`window_median_depth` is the plain numpy baseline (median of valid pixels in a small window).
"""

from __future__ import annotations

import functools
import logging
import math
from collections import deque
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from contextlib import closing
from dataclasses import dataclass, replace
from typing import Iterator, NamedTuple

import numpy as np

from pipeline.core.config import DepthStageConfig
from pipeline.core.errors import HelperProcessError, InputError, RecordingError
from pipeline.core.records import CameraIntrinsics, Keypoints2D, Recording, _Frozen
from pipeline.core.recording import META_FILE
from pipeline.core.skeleton import LEG_PAIRS, LINKS, N_JOINTS, ROOT, SIDES, link_lengths_from_stature
from perception.noise import DepthNoiseModel, load_noise_model

log = logging.getLogger(__name__)

UNITS_CHECK_FRAMES = 5
"""Frames, spread over the recording, whose valid depths must have a plausible median."""
CLUSTER_ITERATIONS = 3
"""Re-centring passes of the nearest-cluster median."""
CLUSTER_STARTS = (0.05, 0.2, 0.35, 0.5, 0.65, 0.8)
"""Quantiles of a window's depths that depth clusters start from."""
WEIGHT_SIGMA_FRACTION = 0.5
"""A window's points weigh exp(-d^2 / 2 s^2) with s this fraction of its radius (d: pixels to the keypoint)."""
FLOOR_MAX_PLANES = 3
"""Planes tried for the floor (the walls of a hallway are planes too)."""
FLOOR_MIN_POINTS = 100
REFINE_ITERATIONS = 100
REFINE_TOLERANCE = 1e-12
"""Reweighted least-squares refits of a RANSAC plane: at most this many, until it moves less than this."""
SCALE_FACTORS = (2.0, 0.5, 4.0, 0.25, 10.0, 0.1, 100.0, 0.01, 1000.0, 0.001)
"""Factors by which a wrong depth_scale_m multiplies every depth (a doubled unit, mm read as cm, ...)."""
SCALE_FACTOR_TOLERANCE = 0.15
"""A floor distance within this relative distance of a factor times the camera height points to that factor."""
CAMERA_HEIGHT_TOLERANCE_M = 0.1
"""A floor farther than this from camera_to_world's camera height is worth a warning."""
FLOOR_POSE_TILT_DEG = 2.0
FLOOR_POSE_HEIGHT_M = 0.03
"""A floor tilted more than this from camera_to_world's up, or this far from its camera height, is a warning."""
LEVEL_UP = np.array([0.0, -1.0, 0.0])
"""World up in the optical frame (y down) of a level camera: the floor's normal without a camera pose."""
ADULT_STATURE_M = (1.4, 2.1)
"""Statures the legs' lengths may imply (DESIGN.md: thigh ~0.245, shank ~0.246 of stature)."""
MIN_LEG_FRAMES = 10
"""Frames a thigh or shank is seen in for its length to count towards the stature."""
MAD_TO_SIGMA = 1.4826
MEDIAN_VARIANCE_FACTOR = math.pi / 2
"""Variance of a sample median over that of the mean, for Gaussian samples."""


@dataclass(frozen=True)
class JointDepth(_Frozen):
    """Depth of the 7 joints per camera frame (perception stage output), camera frame, metres."""

    t_s: np.ndarray
    """(F,) camera frame times."""
    depth_m: np.ndarray
    """(F, 7) depth of the joint centre along the optical axis (surface + offset; a joint the other leg
    hides lies behind that leg's: hidden_leg_joints); NaN where invalid."""
    surface_depth_m: np.ndarray
    """(F, 7) depth of the body surface the camera sees at the keypoint; NaN where invalid."""
    sigma_m: np.ndarray
    """(F, 7) standard deviation of depth_m; NaN where invalid."""
    n_points: np.ndarray
    """(F, 7) int32 points in the joint's depth cluster."""
    valid: np.ndarray
    """(F, 7) bool."""
    floor_plane: np.ndarray
    """(4,) the floor (n, d) in the camera frame, n up; NaN where no floor was found."""
    noise: DepthNoiseModel
    """The noise model the sigmas come from."""
    pair_mixed: np.ndarray | None = None
    """(F, 3) bool per LEG_PAIRS (hips, knees, ankles): both joints' windows took in both legs
    (mixed_pair_overlap), so their depths measure the pair's mean depth, not each joint's. None: none."""


class FrameJointDepth(NamedTuple):
    """One frame's joint depths, all (7,) but pair_mixed (3,); see JointDepth."""

    depth_m: np.ndarray
    surface_depth_m: np.ndarray
    sigma_m: np.ndarray
    n_points: np.ndarray
    valid: np.ndarray
    pair_mixed: np.ndarray


class Plane(NamedTuple):
    """A plane found in a point cloud."""

    plane: np.ndarray
    """(4,) n, d with the camera on the positive side."""
    inliers: np.ndarray
    """(K,) indices into the points it was fitted to."""


# --- point clouds and planes ----------------------------------------------------------------------------


@functools.lru_cache(maxsize=None)
def _open3d():
    """The open3d module, imported on first use; in a worker process (pipeline.core.processes) its thread pool
    (TBB, which takes every core by default) capped to the worker's share of the cores."""
    import open3d as o3d

    from pipeline.core.processes import worker_threads

    threads = worker_threads()
    if threads is not None:
        o3d.utility.set_max_threads(threads)
    return o3d


def point_cloud(depth_m: np.ndarray, intrinsics: CameraIntrinsics, box: tuple[int, int, int, int] | None = None,
                stride: int = 1):
    """Open3D tensor point cloud (camera frame) of the valid pixels of depth (H, W) metres inside `box`,
    its points in sorted_points order.

    `box` = (u0, v0, u1, v1), end exclusive (default: the whole frame); every `stride`-th pixel along
    rows and columns. depth_max is set from the data (Open3D's default of 3 m drops everything beyond).
    """
    o3d = _open3d()

    u0, v0, u1, v1 = box if box is not None else (0, 0, depth_m.shape[1], depth_m.shape[0])
    crop = np.ascontiguousarray(depth_m[v0:v1, u0:u1], dtype=np.float32)
    K = intrinsics.matrix
    K[0, 2] -= u0
    K[1, 2] -= v0
    # Open3D keeps depth < depth_max, compared in float32: the next float32 above the largest depth.
    depth_max = float(np.nextafter(crop.max(initial=np.float32(0.0)), np.float32(np.inf)))
    pcd = o3d.t.geometry.PointCloud.create_from_depth_image(
        o3d.t.geometry.Image(o3d.core.Tensor.from_numpy(crop)), o3d.core.Tensor(K),
        depth_scale=1.0, depth_max=depth_max, stride=int(stride),
    )
    return o3d.t.geometry.PointCloud(o3d.core.Tensor.from_numpy(np.ascontiguousarray(sorted_points(positions(pcd)))))


def positions(pcd) -> np.ndarray:
    """(N, 3) float32 points of an Open3D tensor point cloud."""
    return pcd.point.positions.numpy().reshape(-1, 3)


def sorted_points(points_m: np.ndarray) -> np.ndarray:
    """Points (N, 3) sorted by x, then y, then z. Open3D builds a cloud (and downsamples one) in parallel
    threads and hands its points out in an order that varies from run to run (40 of 50 clouds of one depth
    frame): every order-dependent step after it (RANSAC's draws, neighbour ties, sums) would pass that on."""
    return points_m[np.lexsort((points_m[:, 2], points_m[:, 1], points_m[:, 0]))]


def fit_plane(points_m: np.ndarray, weights: np.ndarray | None = None) -> np.ndarray:
    """(Weighted) least-squares orthogonal plane (4,) through points (N, 3), camera on the positive side."""
    p = np.asarray(points_m, dtype=float)
    w = np.ones(len(p)) if weights is None else np.asarray(weights, dtype=float)
    centre = (w @ p) / w.sum()
    offset = p - centre
    normal = np.linalg.eigh((offset * w[:, None]).T @ offset)[1][:, 0]
    d = -float(normal @ centre)
    return np.append(normal, d) * (1.0 if d >= 0 else -1.0)


def ray_depth_on_plane(plane: np.ndarray, points_m: np.ndarray) -> np.ndarray:
    """Depth z (N,) where the camera ray through each point (N, 3) meets the plane; NaN if never in front."""
    rays = points_m / points_m[:, 2:3]
    with np.errstate(divide="ignore", invalid="ignore"):
        z = -plane[3] / (rays @ plane[:3])
    return np.where(z > 0, z, np.nan)


PLANE_DECIMALS = 9
"""Decimals a fitted plane's coefficients are rounded to (see _refine_plane)."""


def _refine_plane(points_m: np.ndarray, inliers: np.ndarray, threshold_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Plane (4,) refitted to a RANSAC pick by iteratively reweighted least squares (Tukey weights, zero
    beyond threshold_m), and the indices of the points within threshold_m of it.

    The refit brings any RANSAC pick near the plane to the same plane up to rounding (last bits); it is
    then run once more, from the points within threshold_m of that plane, so the plane
    returned is a function of that discrete set alone. Its coefficients are rounded to PLANE_DECIMALS
    (1 nm, 1e-9 of the unit normal): runs in other processes were seen to differ by ~1e-15 still, and the
    rounding makes them bit for bit the same (unless a value lies within 1e-15 of a rounding boundary).
    """
    points_m = np.asarray(points_m, dtype=float)  # once, not in every refit (exact: float32 -> float64)
    plane = _reweighted_fit(points_m, fit_plane(points_m[inliers]), threshold_m)
    plane = _reweighted_fit(points_m, fit_plane(points_m[_within(points_m, plane, threshold_m)]), threshold_m)
    plane = np.round(plane, PLANE_DECIMALS) + 0.0  # + 0.0: no negative zero
    return plane, _within(points_m, plane, threshold_m)


def _reweighted_fit(points_m: np.ndarray, plane: np.ndarray, threshold_m: float) -> np.ndarray:
    """Tukey-weighted least-squares refits of a plane (4,) to points (N, 3), from `plane`, until it settles."""
    for _ in range(REFINE_ITERATIONS):
        r = (points_m @ plane[:3] + plane[3]) / threshold_m
        near = np.abs(r) < 1.0
        if near.sum() < 3:
            break
        new = fit_plane(points_m[near], (1.0 - r[near] ** 2) ** 2)
        converged = np.max(np.abs(new - plane)) < REFINE_TOLERANCE
        plane = new
        if converged:
            break
    return plane


def _within(points_m: np.ndarray, plane: np.ndarray, threshold_m: float) -> np.ndarray:
    """Indices (sorted) of the points (N, 3) within threshold_m of the plane (4,)."""
    return np.flatnonzero(np.abs(points_m @ plane[:3] + plane[3]) <= threshold_m)


RANSAC_CHUNK = 64
"""Plane hypotheses scored at once by seeded_ransac ..."""
RANSAC_SCORED_POINTS = 4096
"""... on at most this many of the points (every k-th), the inliers of the best then taken from all."""


def seeded_ransac(points_m: np.ndarray, threshold_m: float, iterations: int, rng: np.random.Generator) -> np.ndarray:
    """Inlier indices of the plane through 3 of the points (N, 3) that has the most points within
    threshold_m (counted on every k-th point, at most RANSAC_SCORED_POINTS), over `iterations` triples
    drawn from rng (the first best on a tie): the same points and rng state give the same plane in every
    run, whatever the thread count."""
    p = np.asarray(points_m, dtype=float)
    scored = p[::max(1, -(-len(p) // RANSAC_SCORED_POINTS))]
    triples = rng.integers(0, len(p), size=(int(iterations), 3))
    a, b, c = p[triples[:, 0]], p[triples[:, 1]], p[triples[:, 2]]
    normal = np.cross(b - a, c - a)
    length = np.linalg.norm(normal, axis=1)
    ok = length > 1e-12
    normal, a = normal[ok] / length[ok, None], a[ok]
    if not len(normal):
        return np.zeros(0, np.int64)
    d = -np.sum(normal * a, axis=1)
    counts = np.concatenate([
        (np.abs(scored[:, 0:1] * n[:, 0] + scored[:, 1:2] * n[:, 1] + scored[:, 2:3] * n[:, 2] + dd)
         <= threshold_m).sum(axis=0)
        for n, dd in ((normal[i:i + RANSAC_CHUNK], d[i:i + RANSAC_CHUNK])
                      for i in range(0, len(normal), RANSAC_CHUNK))])
    best = int(np.argmax(counts))
    return np.flatnonzero(np.abs(p @ normal[best] + d[best]) <= threshold_m)


def segment_planes(points_m: np.ndarray, threshold_m: float, max_planes: int, min_points: int,
                   iterations: int, seed: int) -> Iterator[Plane]:
    """Up to `max_planes` planes in points (N, 3), largest first (found as they are asked for: a caller
    that stops at the first it wants pays for no more), each by seeded_ransac on the points the previous
    ones left, then refitted (`_refine_plane`); stops at a plane with fewer than `min_points` inliers.
    (Open3D's `segment_plane` runs its iterations in parallel threads and its pick varied from run to
    run: a floor with two planes 3 cm apart and nearly the same support took either, and the wall
    calibration's noise model differed in its 4th digit between two runs of `koopgait bench`.)"""
    rng = np.random.default_rng(int(seed))
    remaining = np.arange(len(points_m))
    for _ in range(max_planes):
        if len(remaining) < max(min_points, 3):
            return
        inliers = seeded_ransac(points_m[remaining], threshold_m, iterations, rng)
        if len(inliers) < min_points:
            return
        plane, inliers = _refine_plane(points_m[remaining], inliers, threshold_m)
        yield Plane(plane, remaining[inliers])
        remaining = np.delete(remaining, inliers)


# --- the recording-level checks and the floor ---------------------------------------------------------


def check_depth_units(recording: Recording, config: DepthStageConfig) -> None:
    """Refuse a recording whose valid depths are implausible (wrong depth_scale_m or wrong PNG units)."""
    index = np.unique(np.linspace(0, recording.n_frames - 1, min(UNITS_CHECK_FRAMES, recording.n_frames)).astype(int))
    depths = [d[d > 0] for d in (recording.depth_m(int(i)) for i in index)]
    values = np.concatenate(depths) if depths else np.empty(0)
    if values.size == 0:
        log.warning("%s: no valid depth in frames %s; every joint depth will be invalid", recording.path,
                    index.tolist())
        return
    median = float(np.median(values))
    lo, hi = config.plausible_depth_m
    if not lo <= median <= hi:
        scale = recording.meta.depth_scale_m
        raise RecordingError(recording.path / "depth", f"median valid depth is {median:.4g} m (counts x "
                             f"depth_scale_m {scale:g} m), outside the plausible {lo:g}-{hi:g} m: the depth PNGs "
                             f"are probably not in units of depth_scale_m (recording.yaml)")


def stature_from_joints(joints_m: np.ndarray) -> float:
    """The stature (m) that the thighs and shanks of joints (F, 7, 3) imply: the mean over those links seen
    in at least MIN_LEG_FRAMES frames of median length / its ratio to stature (link_lengths_from_stature);
    NaN where none is."""
    ratio = link_lengths_from_stature(1.0)
    statures = []
    for link, (parent, child) in enumerate(LINKS):
        if parent != ROOT:  # thighs and shanks: the sternum-hip links vary with the trunk's build
            length = np.linalg.norm(joints_m[:, child] - joints_m[:, parent], axis=-1)
            if np.isfinite(length).sum() >= MIN_LEG_FRAMES:
                statures.append(np.nanmedian(length) / ratio[link])
    return float(np.mean(statures)) if statures else float("nan")


def _scale_factor(ratio: float) -> float | None:
    """The SCALE_FACTORS entry within SCALE_FACTOR_TOLERANCE of ratio, or None."""
    for factor in SCALE_FACTORS:
        if abs(ratio / factor - 1.0) <= SCALE_FACTOR_TOLERANCE:
            return factor
    return None


def check_depth_scale(recording: Recording, floor_plane: np.ndarray, joints_m: np.ndarray, refuse: bool = True
                      ) -> tuple[str, ...]:
    """Notes (each logged as a warning) where the floor's distance from the camera (floor_plane (4,), NaN
    without a floor) disagrees with camera_to_world's camera height, or the legs of the back-projected
    joints (F, 7, 3) imply a stature outside ADULT_STATURE_M. A floor off by a wrong depth unit's factor
    (SCALE_FACTORS) with legs that the same factor makes adult is a wrong depth_scale_m: a RecordingError
    naming the likely value when `refuse`, else a note."""
    scale = recording.meta.depth_scale_m
    height = float(recording.meta.camera_pose.t_world_camera_m[2])
    floor = float(floor_plane[3])
    stature = stature_from_joints(joints_m)
    lo, hi = ADULT_STATURE_M

    def adult(h: float) -> bool:
        return bool(lo <= h <= hi)

    factor = _scale_factor(floor / height) if height > 0 and np.isfinite(floor) else None
    notes = []
    if factor is not None:
        floor_text = (f"the floor is {floor:.3f} m from the camera, {floor / height:.2f} times the camera height "
                      f"in camera_to_world ({height:.3f} m)")
        if np.isfinite(stature) and not adult(stature) and adult(stature / factor):
            text = (f"depth_scale_m {scale:g} is probably wrong, likely {scale / factor:g}: {floor_text}, and the "
                    f"legs imply a stature of {stature:.2f} m ({stature / factor:.2f} m at {scale / factor:g})")
            if refuse:
                raise RecordingError(recording.path / META_FILE, f"{text}; correct depth_scale_m, or set "
                                     "perception.depth.depth_scale_refuse=false to go on with it")
            notes.append(text)
        else:
            legs = "" if not np.isfinite(stature) else f"; the legs imply a stature of {stature:.2f} m"
            notes.append(f"{floor_text}{legs}: camera_to_world's height or depth_scale_m {scale:g} (then likely "
                         f"{scale / factor:g}) is wrong")
    elif np.isfinite(floor) and abs(floor - height) > CAMERA_HEIGHT_TOLERANCE_M:
        notes.append(f"the floor is {floor:.3f} m from the camera but camera_to_world puts the camera "
                     f"{height:.3f} m above it: check camera_to_world")
    if np.isfinite(stature) and not adult(stature) and factor is None:
        likely = [scale / f for f in SCALE_FACTORS if adult(stature / f)]
        hint = f"depth_scale_m {scale:g} (likely {likely[0]:g}?)" if likely else f"depth_scale_m {scale:g}"
        notes.append(f"the legs imply a stature of {stature:.2f} m, outside the adult {lo:g}-{hi:g} m: check "
                     f"{hint} and the keypoints")
    for note in notes:
        log.warning("%s: %s", recording.path / META_FILE, note)
    return tuple(notes)


def usable_keypoints(uv_px: np.ndarray, confidence: np.ndarray, intrinsics: CameraIntrinsics,
                     min_confidence: float = 0.0) -> np.ndarray:
    """(..., 7) bool: detected (finite, confident) and inside the image."""
    u, v = uv_px[..., 0], uv_px[..., 1]
    with np.errstate(invalid="ignore"):
        inside = (u >= 0) & (u <= intrinsics.width_px - 1) & (v >= 0) & (v <= intrinsics.height_px - 1)
    return np.isfinite(u) & np.isfinite(v) & (confidence > min_confidence) & inside


def _roi_box(uv_px: np.ndarray, intrinsics: CameraIntrinsics, config: DepthStageConfig) -> tuple[int, int, int, int]:
    """Padded bounding box (u0, v0, u1, v1), end exclusive, of keypoints (K, 2), clipped to the image."""
    lo, hi = uv_px.min(axis=0), uv_px.max(axis=0)
    pad = config.roi_pad_px + config.roi_pad_fraction * float(np.max(hi - lo))
    u0, v0 = np.maximum(np.floor(lo - pad), 0).astype(int)
    u1 = int(min(np.ceil(hi[0] + pad) + 1, intrinsics.width_px))
    v1 = int(min(np.ceil(hi[1] + pad) + 1, intrinsics.height_px))
    return int(u0), int(v0), u1, v1


def fit_floor(recording: Recording, keypoints: Keypoints2D, config: DepthStageConfig) -> np.ndarray:
    """The floor plane (4,) in the camera frame, fitted once: RANSAC over the lowest rows of the first
    frames, the person's box left out; the plane whose normal is nearest the camera pose's up direction
    (within floor_max_tilt_deg; without a pose, a level camera's up, LEVEL_UP). NaN (4,) with a warning when
    no such plane is found."""
    K = recording.meta.depth_intrinsics
    row0 = int(round(K.height_px * (1.0 - config.floor_rows_fraction)))
    clouds = []
    for i in range(min(config.floor_frames, recording.n_frames)):
        depth = recording.depth_m(i)
        depth[:row0] = 0.0
        ok = usable_keypoints(keypoints.uv_px[i], keypoints.confidence[i], K, config.min_keypoint_confidence)
        if ok.any():
            u0, v0, u1, v1 = _roi_box(keypoints.uv_px[i][ok], K, config)
            depth[v0:v1, u0:u1] = 0.0
        if depth.any():
            clouds.append(positions(point_cloud(depth, K, stride=config.floor_stride)))
    points = np.concatenate(clouds) if clouds else np.empty((0, 3), np.float32)
    pose = recording.meta.camera_pose
    up = LEVEL_UP if pose is None else pose.R_world_camera.T @ np.array([0.0, 0.0, 1.0])
    planes = segment_planes(points, config.floor_ransac_threshold_m, FLOOR_MAX_PLANES, FLOOR_MIN_POINTS,
                            config.floor_ransac_iterations, config.seed)
    cos_tilt = np.cos(np.deg2rad(config.floor_max_tilt_deg))
    for plane, inliers in planes:
        if plane[:3] @ up >= cos_tilt:
            log.info("%s: floor: %d points, camera %.3f m above it, tilt %.1f deg from the %s", recording.path,
                     len(inliers), plane[3], np.rad2deg(np.arccos(min(plane[:3] @ up, 1.0))),
                     "level camera's up" if pose is None else "pose's up")
            return plane
    log.warning("%s: no floor plane within %g deg of the %s in the first %d frames; points "
                "near the floor are kept", recording.path, config.floor_max_tilt_deg,
                "level camera's up" if pose is None else "camera pose's up", config.floor_frames)
    return np.full(4, np.nan)


# --- joint depth -------------------------------------------------------------------------------------------


def _invalid_frame() -> FrameJointDepth:
    nan = np.full(N_JOINTS, np.nan)
    return FrameJointDepth(nan, nan.copy(), nan.copy(), np.zeros(N_JOINTS, np.int32), np.zeros(N_JOINTS, bool),
                           np.zeros(len(LEG_PAIRS), bool))


def filtered_points(depth_m: np.ndarray, intrinsics: CameraIntrinsics, box: tuple[int, int, int, int] | None,
                    floor_plane: np.ndarray, noise: DepthNoiseModel,
                    config: DepthStageConfig) -> tuple[np.ndarray, int]:
    """Points (N, 3) of the box after floor removal, outlier removal and voxel downsampling, and the
    pixel stride used (from the point budget max_points).

    A point is floor when it lies less than floor_clearance_m + floor_clearance_sigmas sigma_perp above
    the floor plane, sigma_perp = sigma(z) |n . p| / z being its depth noise across the plane (far away,
    the rays graze the floor and depth noise barely moves a point off it)."""
    u0, v0, u1, v1 = box if box is not None else (0, 0, depth_m.shape[1], depth_m.shape[0])
    n_valid = int(np.count_nonzero(depth_m[v0:v1, u0:u1]))
    if n_valid == 0:
        return np.empty((0, 3), np.float32), 1
    stride = max(1, math.ceil(math.sqrt(n_valid / config.max_points))) if config.max_points > 0 else 1
    pcd = point_cloud(depth_m, intrinsics, box, stride)
    if np.all(np.isfinite(floor_plane)):
        o3d = _open3d()
        points = positions(pcd).astype(float)
        along_normal = points @ floor_plane[:3]
        across_sigma = noise.sigma_m(points[:, 2]) * np.abs(along_normal) / points[:, 2]
        clearance = config.floor_clearance_m + config.floor_clearance_sigmas * across_sigma
        pcd = pcd.select_by_mask(o3d.core.Tensor.from_numpy(along_normal + floor_plane[3] > clearance))
    if len(pcd.point.positions) > config.sor_neighbors:
        pcd, _ = pcd.remove_statistical_outliers(config.sor_neighbors, config.sor_std_ratio)
    if config.voxel_size_m > 0 and len(pcd.point.positions) > 0:
        pcd = pcd.voxel_down_sample(config.voxel_size_m)
    return sorted_points(positions(pcd)), stride


def _sorted_median(sorted_rows: np.ndarray, start: np.ndarray, count: np.ndarray) -> np.ndarray:
    """Median of sorted_rows[j, start[j, c] : start[j, c] + count[j, c]] for rows sorted ascending (J, M)
    and start, count (J, C) -> (J, C); NaN where count is 0."""
    last = sorted_rows.shape[1] - 1
    lower = np.take_along_axis(sorted_rows, np.clip(start + (count - 1) // 2, 0, last), axis=1)
    upper = np.take_along_axis(sorted_rows, np.clip(start + count // 2, 0, last), axis=1)
    return np.where(count > 0, 0.5 * (lower + upper), np.nan)


def _nearest_cluster(z_m: np.ndarray, weight: np.ndarray, count: np.ndarray, noise: DepthNoiseModel,
                     config: DepthStageConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The nearest substantial depth cluster of each row of depths (J, M), sorted ascending with `count`
    (J,) >= 1 values each (the rest padded with inf) and a weight (J, M) each: the cluster's median (J,),
    size (J,) and robust spread (J,).

    Clusters start at several quantiles of the row (CLUSTER_STARTS) and are re-centred on the median of
    the depths within max(cluster_band_m, cluster_band_sigmas sigma(z)) of them. The nearest one that
    holds cluster_min_fraction of the row's weight wins (the heaviest, where none does): background and
    flying pixels behind the body do not pull the estimate, nor a few points of another limb in front.
    """
    index = np.clip(np.ceil(np.asarray(CLUSTER_STARTS)[None, :] * count[:, None]).astype(int) - 1, 0, None)
    centre = np.take_along_axis(z_m, index, axis=1)  # (J, C)
    for _ in range(CLUSTER_ITERATIONS):
        band = np.maximum(config.cluster_band_m, config.cluster_band_sigmas * noise.sigma_m(centre))
        start = np.sum(z_m[:, None, :] < (centre - band)[..., None], axis=-1)
        size = np.sum(z_m[:, None, :] <= (centre + band)[..., None], axis=-1) - start
        centre = _sorted_median(z_m, start, size)
    cumulative = np.concatenate([np.zeros((len(z_m), 1)), np.cumsum(weight, axis=1)], axis=1)
    share = np.take_along_axis(cumulative, start + size, axis=1) - np.take_along_axis(cumulative, start, axis=1)
    substantial = share >= config.cluster_min_fraction * cumulative[:, -1:]
    chosen = np.where(substantial.any(axis=1), np.argmin(np.where(substantial, centre, np.inf), axis=1),
                      np.argmax(share, axis=1))[:, None]
    centre, start, size = (np.take_along_axis(a, chosen, axis=1) for a in (centre, start, size))
    columns = np.arange(z_m.shape[1])[None, :]
    member = (columns >= start) & (columns < start + size)
    deviation = np.sort(np.where(member, np.abs(z_m - centre), np.inf), axis=1)
    spread = MAD_TO_SIGMA * _sorted_median(deviation, np.zeros_like(size), size)
    return centre[:, 0], size[:, 0], spread[:, 0]


def _window(z_m: np.ndarray, d2_px: np.ndarray, radius_px: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The depths of the points within radius_px of each keypoint, from point depths (N,) and squared
    pixel distances (J, N): sorted ascending (J, M) padded with inf, their weights (J, M) (Gaussian in
    pixel distance, sigma WEIGHT_SIGMA_FRACTION radius; 0 as padding) and counts (J,)."""
    inside = d2_px <= radius_px**2
    counts = inside.sum(axis=1)
    width = max(int(counts.max(initial=0)), 1)
    order = np.argsort(np.where(inside, z_m[None, :], np.inf), axis=1, kind="stable")[:, :width]
    padding = np.arange(width)[None, :] >= counts[:, None]
    depths = np.where(padding, np.inf, z_m[order])
    sigma_px = WEIGHT_SIGMA_FRACTION * radius_px
    weights = np.where(padding, 0.0, np.exp(-0.5 * np.take_along_axis(d2_px, order, axis=1) / sigma_px**2))
    return depths, weights, counts


def sample_joint_depth(points_m: np.ndarray, uv_px: np.ndarray, ok: np.ndarray, stride: int,
                       intrinsics: CameraIntrinsics, noise: DepthNoiseModel,
                       config: DepthStageConfig) -> FrameJointDepth:
    """Joint depths from filtered points (N, 3) and keypoints (7, 2) (`ok` (7,) marks the usable ones),
    `stride` the pixel stride the points were taken at.

    Each window has radius clip(fx sample_radius_m / z, sample_radius_min_px, sample_radius_max_px)
    pixels, z the person's depth (the median depth of the points inside the keypoints' box): a fixed
    size on the body near the camera, and never smaller than the keypoints' own pixel noise far away.
    A left/right pair whose windows overlap (mixed_pair_overlap) is marked mixed.
    """
    out = _invalid_frame()
    joints = np.flatnonzero(ok)
    if len(points_m) == 0 or len(joints) == 0:
        return out
    z = points_m[:, 2].astype(float)
    uv = intrinsics.project(points_m)
    lo, hi = uv_px[joints].min(axis=0), uv_px[joints].max(axis=0)
    on_person = np.all((uv >= lo) & (uv <= hi), axis=1)
    person_z = float(np.median(z[on_person])) if on_person.any() else float(np.median(z))
    radius = float(np.clip(intrinsics.fx_px * config.sample_radius_m / person_z,
                           config.sample_radius_min_px, config.sample_radius_max_px))
    d2_px = np.sum((uv[None, :, :] - uv_px[joints, None, :]) ** 2, axis=-1)  # (J, N)
    depths, weights, count = _window(z, d2_px, radius)
    has = count > 0
    joints, depths, weights, count = joints[has], depths[has], weights[has], count[has]
    if len(joints) == 0:
        return out
    surface, n, spread = _nearest_cluster(depths, weights, count, noise, config)
    pixel_sigma = np.maximum(noise.sigma_m(surface), spread)
    covered_px = np.minimum(n * stride**2, np.pi * radius**2)
    independent = np.maximum(1.0, covered_px / (4 * np.pi * config.noise_correlation_px**2))
    sigma = np.sqrt(MEDIAN_VARIANCE_FACTOR * pixel_sigma**2 / independent + config.offset_sigma_m**2)
    valid = (n >= config.min_points) & (covered_px >= config.min_cluster_px)
    joints, surface, sigma, n = joints[valid], surface[valid], sigma[valid], n[valid]
    out.surface_depth_m[joints] = surface
    out.depth_m[joints] = surface + np.asarray(config.surface_offset_m)[joints]
    out.sigma_m[joints] = sigma
    out.n_points[joints] = n
    out.valid[joints] = True
    right, left = (list(side) for side in zip(*LEG_PAIRS))
    apart_px = np.linalg.norm(uv_px[right] - uv_px[left], axis=-1)
    with np.errstate(invalid="ignore"):
        out.pair_mixed[:] = out.valid[right] & out.valid[left] & (apart_px < config.mixed_pair_overlap * 2 * radius)
    return out



def hidden_leg_joints(frames: FrameJointDepth, t_s: np.ndarray, uv_px: np.ndarray, fx_px: float,
                      config: DepthStageConfig) -> FrameJointDepth:
    """Joint depths (arrays (F, 7), as stacked from sample_joint_depth) with the joints the other leg hides
    moved behind it, or made invalid; t_s (F,) frame times, uv_px (F, 7, 2) the keypoints sampled at.

    Seen from the side, a left/right pair's keypoints lie on one spot of the image and both windows find
    the nearer leg's surface (leg_overlap_m): one of the two is the nearer leg's joint, the other lies
    sqrt(s^2 - d^2) behind it (s = leg_separation_m, d their distance across the ray). Which leg is
    nearer comes from the pairs seen apart within leg_order_window_s (their depths tell, the same leg
    staying nearer until the person turns); the hidden joint's depth is then the nearer one's plus that
    distance, sigma leg_separation_sigma_m added. With no such pair, neither joint's depth is kept. Left
    as measured: pairs whose depth sigma cannot tell the legs apart (above s / leg_order_sigmas), and
    frames where the pairs seen apart disagree (fewer than leg_order_agreement of their votes net: the
    legs take turns being nearer, as walking towards the camera, and are not one behind the other).
    """
    depth, surface, sigma = frames.depth_m.copy(), frames.surface_depth_m.copy(), frames.sigma_m.copy()
    n_points, valid, mixed = frames.n_points.copy(), frames.valid.copy(), frames.pair_mixed.copy()
    right, left = (list(side) for side in zip(*LEG_PAIRS))
    both = valid[:, right] & valid[:, left]  # (F, 3)
    across_m = (np.linalg.norm(uv_px[:, left] - uv_px[:, right], axis=-1)
                * np.fmin(depth[:, right], depth[:, left]) / fx_px)
    difference = depth[:, left] - depth[:, right]  # > 0: the left leg farther
    pair_sigma = np.hypot(sigma[:, right], sigma[:, left])
    with np.errstate(invalid="ignore"):
        resolvable = both & (config.leg_order_sigmas * pair_sigma < config.leg_separation_m)
        apart = resolvable & (across_m >= config.leg_overlap_m)
        hidden = (resolvable & (across_m < config.leg_overlap_m)
                  & (np.abs(difference) <= config.leg_order_sigmas * pair_sigma))
        votes = np.where(apart & (np.abs(difference) > config.leg_order_sigmas * pair_sigma),
                         np.sign(difference), 0.0)
    if not hidden.any():
        return frames
    lo = np.searchsorted(t_s, t_s - config.leg_order_window_s, side="left")
    hi = np.searchsorted(t_s, t_s + config.leg_order_window_s, side="right")

    def window_sum(per_frame: np.ndarray) -> np.ndarray:
        cumulative = np.concatenate([[0.0], np.cumsum(per_frame)])
        return cumulative[hi] - cumulative[lo]

    net, count = window_sum(votes.sum(axis=1)), window_sum(np.abs(votes).sum(axis=1))
    left_farther = np.where(np.abs(net) >= config.leg_order_agreement * count, np.sign(net), np.nan)
    hidden &= ~np.isnan(left_farther)[:, None]  # the legs take turns being nearer: not one behind the other
    behind = np.sqrt(np.maximum(config.leg_separation_m**2 - across_m**2, 0.0))
    mixed &= ~hidden  # the hidden joint's depth is now its own (behind the nearer leg), or none
    for p, (r, l) in enumerate(LEG_PAIRS):
        for j, nearer, sign in ((l, r, 1.0), (r, l, -1.0)):
            moved = hidden[:, p] & (left_farther == sign)
            depth[moved, j] = depth[moved, nearer] + behind[moved, p]
            sigma[moved, j] = np.hypot(sigma[moved, nearer], config.leg_separation_sigma_m)
        unknown = hidden[:, p] & (left_farther == 0)
        for j in (r, l):
            depth[unknown, j] = surface[unknown, j] = sigma[unknown, j] = np.nan
            n_points[unknown, j] = 0
            valid[unknown, j] = False
    log.info("legs: %d joint-frames hidden by the other leg, %d moved behind it, %d left without depth",
             int(hidden.sum()), int((hidden & (left_farther[:, None] != 0)).sum()),
             int(2 * (hidden & (left_farther[:, None] == 0)).sum()))
    return FrameJointDepth(depth, surface, sigma, n_points, valid, mixed)


def _thighs(depth_m: np.ndarray, valid: np.ndarray, sigma_m: np.ndarray, uv_px: np.ndarray,
            intrinsics: CameraIntrinsics) -> tuple[np.ndarray, np.ndarray]:
    """(F, 2) per frame, right and left: the 3-D distance from hip to knee of the joints at keypoints uv_px
    (F, 7, 2) and depths (F, 7) (NaN where either depth is missing), and the two depths' combined sigma."""
    depth = np.where(valid, depth_m, np.nan)
    points = intrinsics.back_project(uv_px, depth)  # (F, 7, 3), NaN without depth
    pairs = (SIDES["r"][:2], SIDES["l"][:2])
    distance = np.stack([np.linalg.norm(points[:, knee] - points[:, hip], axis=-1) for hip, knee in pairs], -1)
    sigma = np.stack([np.hypot(sigma_m[:, hip], sigma_m[:, knee]) for hip, knee in pairs], -1)
    return distance, sigma


def thigh_samples(depth_m: np.ndarray, valid: np.ndarray, sigma_m: np.ndarray, uv_px: np.ndarray,
                  intrinsics: CameraIntrinsics) -> np.ndarray:
    """(F, 2) per frame, right and left: the hip-to-knee distance less two sigmas (_thighs), what
    hidden_knees takes each thigh's length from (their 90th percentile)."""
    distance, sigma = _thighs(depth_m, valid, sigma_m, uv_px, intrinsics)
    return distance - 2 * sigma


def hidden_knees(frames: FrameJointDepth, uv_px: np.ndarray, intrinsics: CameraIntrinsics,
                 config: DepthStageConfig, earlier: np.ndarray | None = None) -> FrameJointDepth:
    """Joint depths (arrays (F, 7), as stacked) with the knees the person's own body hides made invalid;
    uv_px (F, 7, 2) the keypoints sampled at; `earlier` (N, 2): the thigh_samples of frames before these
    (a live stream's), pooled with theirs for the thighs' lengths.

    Seated or rising, the thigh points forward from the hip. Seen from behind (the right hip on the
    image's right of the left one, by more than hidden_knee_facing_m across the ray), a thigh pointing
    along the ray puts the knee behind the hip and buttocks, and the knee's window finds their surface:
    the thigh comes out short. A knee whose 3-D distance from its hip is below hidden_knee_fraction of
    the thigh's length, by more than hidden_knee_sigmas of their depths' combined sigma, is taken as
    hidden and its depth dropped (the graph places it from the thigh's length, the image and the IMUs).
    The thigh's length is the 90th percentile over the recording of those distances less two sigmas
    (thigh_samples): hidden knees shorten them, depth noise lengthens them (far away by much more than
    the thigh's length). Facing the camera the knee is in front and seen.
    """
    depth = np.where(frames.valid, frames.depth_m, np.nan)
    right, left = SIDES["r"][0], SIDES["l"][0]
    across_m = (uv_px[:, right, 0] - uv_px[:, left, 0]) * np.fmin(depth[:, right], depth[:, left]) / intrinsics.fx_px
    with np.errstate(invalid="ignore"):
        from_behind = across_m > config.hidden_knee_facing_m
    thigh, sigma = _thighs(frames.depth_m, frames.valid, frames.sigma_m, uv_px, intrinsics)
    pooled = thigh - 2 * sigma
    if earlier is not None:
        pooled = np.concatenate([np.asarray(earlier, dtype=float).reshape(-1, 2), pooled])
    hidden = np.zeros_like(frames.valid)
    for side, knee in enumerate((SIDES["r"][1], SIDES["l"][1])):
        seen = np.isfinite(pooled[:, side])
        if seen.sum() < MIN_THIGH_FRAMES:
            continue
        length = float(np.quantile(pooled[seen, side], 0.9))
        with np.errstate(invalid="ignore"):
            hidden[:, knee] = (from_behind & (thigh[:, side] < config.hidden_knee_fraction * length)
                               & (length - thigh[:, side] > config.hidden_knee_sigmas * sigma[:, side]))
    if not hidden.any():
        return frames
    mixed = frames.pair_mixed.copy()
    mixed[:, KNEE_PAIR] &= ~hidden.any(axis=1)  # only knees are hidden here
    log.info("knees: %d joint-frames hidden behind the person's own hips (seen from behind, thigh along the ray)",
             int(hidden.sum()))
    return FrameJointDepth(np.where(hidden, np.nan, frames.depth_m), np.where(hidden, np.nan, frames.surface_depth_m),
                           np.where(hidden, np.nan, frames.sigma_m), np.where(hidden, 0, frames.n_points),
                           frames.valid & ~hidden, mixed)


KNEE_PAIR = LEG_PAIRS.index((SIDES["r"][1], SIDES["l"][1]))
"""The knees' index in LEG_PAIRS."""
MIN_THIGH_FRAMES = 10
"""hidden_knees needs a thigh seen with both depths in this many frames to know its length."""


def frame_joint_depth(depth_m: np.ndarray, uv_px: np.ndarray, confidence: np.ndarray,
                      intrinsics: CameraIntrinsics, floor_plane: np.ndarray, noise: DepthNoiseModel,
                      config: DepthStageConfig) -> FrameJointDepth:
    """The joint depths of one frame: depth (H, W) metres (0 invalid), keypoints (7, 2) px, confidence (7,),
    the floor plane (4,) (NaN: keep the floor)."""
    ok = usable_keypoints(uv_px, confidence, intrinsics, config.min_keypoint_confidence)
    if not ok.any():
        return _invalid_frame()
    points, stride = person_points(depth_m, uv_px[ok], intrinsics, floor_plane, noise, config)
    return sample_joint_depth(points, uv_px, ok, stride, intrinsics, noise, config)


def needed_rows(uv_px: np.ndarray, confidence: np.ndarray, intrinsics: CameraIntrinsics,
                config: DepthStageConfig) -> tuple[int, int] | None:
    """The rows (v0, v1) of a frame's depth that frame_joint_depth reads for keypoints (7, 2), confidence
    (7,): its region of interest's; (0, 0) without usable keypoints; None (all) without config.roi."""
    if not config.roi:
        return None
    ok = usable_keypoints(uv_px, confidence, intrinsics, config.min_keypoint_confidence)
    if not ok.any():
        return (0, 0)
    _, v0, _, v1 = _roi_box(uv_px[ok], intrinsics, config)
    return (v0, v1)


def person_points(depth_m: np.ndarray, uv_px: np.ndarray, intrinsics: CameraIntrinsics, floor_plane: np.ndarray,
                  noise: DepthNoiseModel, config: DepthStageConfig) -> tuple[np.ndarray, int]:
    """The filtered points (N, 3) (camera frame) of the person's region of interest, the padded box of the
    detected keypoints uv_px (J, 2) (the whole frame without config.roi), and the pixel stride used."""
    box = _roi_box(uv_px, intrinsics, config) if config.roi else None
    return filtered_points(depth_m, intrinsics, box, floor_plane, noise, config)


MIN_FRAMES_PER_PROCESS = 100
"""Each process of the depth stage takes at least this many frames (a helper's start-up must pay)."""
PIECE_FRAMES = 30
"""The depth stage's processes share the frames in pieces of this many (_shared_frames)."""


def _frames_joint_depth(recording: Recording, indices: range, uv_px: np.ndarray, confidence: np.ndarray,
                        floor: np.ndarray, noise: DepthNoiseModel, config: DepthStageConfig,
                        progress=None) -> list[FrameJointDepth]:
    """frame_joint_depth of the frames `indices` (uv_px, confidence: theirs, in that order), each frame's
    depth decoded only over the rows it reads (needed_rows: a third of them on a 10MWT)."""
    K = recording.meta.depth_intrinsics
    out = []
    rows = [needed_rows(uv_px[j], confidence[j], K, config) for j in range(len(indices))]
    with closing(recording.depth_frames(indices, rows=rows)) as depths:
        for j, depth in enumerate(depths):
            out.append(frame_joint_depth(depth, uv_px[j], confidence[j], K, floor, noise, config))
            if progress is not None:
                progress.update()
    return out


def _warm_up() -> None:
    """Open3D imported in a helper process (~1 s) while the caller does other work."""
    _open3d()


@dataclass(frozen=True)
class DepthHelpers:
    """Helper processes of the depth stage (estimate_joint_depth), `count` of them."""

    pool: ProcessPoolExecutor
    count: int

    def shutdown(self, wait: bool = True) -> None:
        """Stop them; wait=False returns at once, the processes exiting on their own (~0.2 s)."""
        self.pool.shutdown(wait=wait, cancel_futures=True)


def start_helpers(processes: int) -> DepthHelpers | None:
    """The processes - 1 helpers of a depth stage on `processes` processes (None for one), started now:
    started before the recording is loaded, their start-up (~1 s, Open3D's import) overlaps this
    process's. The caller shuts them down."""
    if processes <= 1:
        return None
    from pipeline.core.processes import cpu_count, worker_pool

    pool = worker_pool(processes - 1, max(1, cpu_count() // processes))
    for _ in range(processes - 1):
        pool.submit(_warm_up)
    return DepthHelpers(pool, processes - 1)


def estimate_joint_depth(recording: Recording, config: DepthStageConfig, keypoints: Keypoints2D | None = None,
                         noise: DepthNoiseModel | None = None, progress: bool = False,
                         processes: int = 1, helpers: DepthHelpers | None = None,
                         floor_plane: np.ndarray | None = None, earlier_thighs: np.ndarray | None = None
                         ) -> JointDepth:
    """The depth stage over a whole recording: joint depths (F, 7) at the keypoints (default: the
    recording's own), floor plane fitted once (or `floor_plane`, fit_floor's, given), sigmas from `noise`
    (default: config.noise_model); `earlier_thighs`: the thigh_samples of the frames before these (a live
    stream's), for hidden_knees.

    With processes > 1 (depth frames in PNG files, at least MIN_FRAMES_PER_PROCESS for each) this process
    shares the frames with helper processes (pipeline.core.processes.worker_pool) in pieces (_shared_frames):
    every frame's depth depends on that frame alone, so the result is the same in every bit, and so is
    the error of a bad frame (the first one's). A helper that dies (killed, out of memory) is a
    HelperProcessError naming its frames. `helpers` (start_helpers): helpers started earlier, used
    instead of starting processes - 1 new ones (and left to the caller to shut down)."""
    from tqdm import tqdm

    keypoints = recording.keypoints if keypoints is None else keypoints
    if keypoints is None:
        raise InputError(recording.path, "no keypoints: the depth stage samples depth at the joints' keypoints")
    if recording.meta.keypoints_in != "depth":
        raise InputError(recording.path, f"keypoints are in the {recording.meta.keypoints_in} image; the depth "
                                         "stage needs them in depth-image pixels "
                                         "(perception.stage.keypoints_in_depth_pixels)")
    if keypoints.uv_px.shape != (recording.n_frames, N_JOINTS, 2):
        raise InputError(recording.path, f"keypoints have shape {keypoints.uv_px.shape}; expected "
                                         f"({recording.n_frames}, {N_JOINTS}, 2), one row per depth frame")
    noise = load_noise_model(config.noise_model or None) if noise is None else noise
    F = recording.n_frames
    processes = max(1, min(helpers.count + 1 if helpers else int(processes), F // MIN_FRAMES_PER_PROCESS))
    if recording.camera is not None or not recording.depth_files:
        processes = 1  # a camera file plays back in order: one reader
    own = helpers is None and processes > 1
    if own:
        helpers = start_helpers(processes)
    try:
        check_depth_units(recording, config)
        floor = fit_floor(recording, keypoints, config) if floor_plane is None else floor_plane
        with tqdm(desc="joint depth", unit="frame", total=F, disable=not progress) as bar:
            if processes > 1:
                frames = _shared_frames(recording, keypoints, floor, noise, config, helpers, bar)
            else:
                frames = _frames_joint_depth(recording, range(F), keypoints.uv_px, keypoints.confidence, floor,
                                             noise, config, bar)
    finally:
        if own:
            helpers.shutdown()
    stacked = FrameJointDepth(*(np.stack(column) for column in zip(*frames)))
    stacked = hidden_leg_joints(stacked, recording.depth_t_s, keypoints.uv_px,
                                recording.meta.depth_intrinsics.fx_px, config)
    stacked = hidden_knees(stacked, keypoints.uv_px, recording.meta.depth_intrinsics, config, earlier_thighs)
    result = JointDepth(t_s=recording.depth_t_s.copy(), floor_plane=floor, noise=noise, **stacked._asdict())
    log.info("joint depth: %.1f%% of joints valid over %d frames", 100 * result.valid.mean(), recording.n_frames)
    return result


def _shared_frames(recording: Recording, keypoints: Keypoints2D, floor: np.ndarray, noise: DepthNoiseModel,
                   config: DepthStageConfig, helpers: DepthHelpers, bar) -> list[FrameJointDepth]:
    """_frames_joint_depth of every frame, in pieces of PIECE_FRAMES shared with the helpers: this process
    takes pieces from the start, the helpers from the end (each two ahead), until none is left, so the
    process that starts late (Open3D's import, the floor fit) or runs slower does fewer. A bad frame's
    error is the first bad frame's, as on one process: this process's pieces all come before the
    helpers', and a helper's error waits until every piece before it is done."""
    F = recording.n_frames
    pieces = deque(range(a, min(a + PIECE_FRAMES, F)) for a in range(0, F, PIECE_FRAMES))
    slim = replace(recording, keypoints=None, imu=(), truth=None, keypoint_people=None)
    done: dict[int, list[FrameJointDepth]] = {}
    sent: dict = {}  # future -> its piece
    failed: dict[int, BaseException] = {}  # a helper's piece -> the error of its bad frame

    def send() -> None:
        while pieces and not failed and len(sent) < 2 * helpers.count:
            piece = pieces.pop()
            try:
                future = helpers.pool.submit(_frames_joint_depth, slim, piece, keypoints.uv_px[piece.start:piece.stop],
                                             keypoints.confidence[piece.start:piece.stop], floor, noise, config)
            except BrokenProcessPool:  # a helper died starting (or warming up)
                raise _helper_died(recording, piece.start, piece.stop) from None
            sent[future] = piece

    def collect(wait: bool) -> None:
        for future in [f for f in sent if wait or f.done()]:
            piece = sent.pop(future)
            try:
                done[piece.start] = future.result()
            except BrokenProcessPool:
                lost = [piece, *sent.values()]
                raise _helper_died(recording, min(p.start for p in lost), max(p.stop for p in lost)) from None
            except Exception as exc:  # noqa: BLE001 - a bad frame's error, raised once the pieces before are done
                failed[piece.start] = exc
            bar.update(len(piece))

    send()
    while pieces:
        piece = pieces.popleft()
        done[piece.start] = _frames_joint_depth(recording, piece, keypoints.uv_px[piece.start:piece.stop],
                                                keypoints.confidence[piece.start:piece.stop], floor, noise,
                                                config, bar)
        collect(wait=False)
        send()
    collect(wait=True)
    if failed:
        raise failed[min(failed)]
    return [frame for start in sorted(done) for frame in done[start]]


def _helper_died(recording: Recording, first: int, end: int) -> HelperProcessError:
    return HelperProcessError(f"{recording.path}: the depth stage's helper process for frames {first}-{end - 1} "
                              "died (killed or out of memory?); run again, or with --workers 1")


# --- baseline ------------------------------------------------------------------------------------------------


def window_median_depth(depth_m: np.ndarray, uv_px: np.ndarray, half_window_px: int = 2) -> np.ndarray:
    """Baseline: median of the valid pixels of depth (H, W) in a (2h+1)^2 window at each keypoint (J, 2)
    -> surface depth (J,), NaN where the keypoint is missing or the window holds no valid depth."""
    h, w = depth_m.shape
    ok = np.all(np.isfinite(uv_px), axis=-1)
    centre = np.rint(np.where(ok[:, None], uv_px, 0.0)).astype(int)
    offsets = np.arange(-half_window_px, half_window_px + 1)
    u = np.clip(centre[:, 0, None, None] + offsets[None, None, :], 0, w - 1)
    v = np.clip(centre[:, 1, None, None] + offsets[None, :, None], 0, h - 1)
    values = depth_m[v, u].reshape(len(uv_px), -1).astype(float)
    inside = (centre[:, 0] >= 0) & (centre[:, 0] < w) & (centre[:, 1] >= 0) & (centre[:, 1] < h)
    values[~(ok & inside)] = 0.0
    values[values <= 0] = np.nan
    out = np.full(len(uv_px), np.nan)
    has = ~np.all(np.isnan(values), axis=1)
    out[has] = np.nanmedian(values[has], axis=1)
    return out
