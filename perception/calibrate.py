"""Calibrate the depth noise model sigma(z) = a + b z + c z^2 from frames of a flat wall (DESIGN.md, use 3).

Per frame: back-project (Open3D), extract up to `max_planes` planes with RANSAC (a wall frame also sees
the floor), keep the largest plane that faces the camera, and take every pixel whose ray meets that
plane before any other plane found. The residual of a pixel is its depth minus the depth where its ray
meets the plane, along the optical axis: exactly the error the noise model describes. The plane is
refitted to the pixels within `refit_sigmas` robust sigmas of it, which also drops flying pixels and
other outliers. Residuals are binned by the plane's depth (not the measured depth, which would cut the
noise distribution at the bin edges); each bin gives the RMS residual and its standard error; a, b,
c >= 0 follow by weighted least squares, reweighted with the fitted model.
"""

from __future__ import annotations

import logging
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline.core.config import DepthStageConfig
from pipeline.core.errors import InputError
from pipeline.core.records import CameraIntrinsics, Recording, _Frozen
from perception.depth import (MAD_TO_SIGMA, check_depth_units, fit_plane, point_cloud, positions,
                              ray_depth_on_plane, segment_planes)
from perception.noise import DepthNoiseModel

log = logging.getLogger(__name__)

SD_VARIANCE = 0.5
"""Variance of a sample standard deviation, in units of sigma^2 / n, for Gaussian samples."""
REFIT_ITERATIONS = 2
MIN_PLANE_POINTS = 100
"""A plane holds at least this many points, whatever min_plane_fraction says."""
MIN_OCCLUDER_ANGLE_DEG = 30.0
"""Another plane counts as an occluder of the calibration plane when at least this far from parallel."""
REWEIGHT_ITERATIONS = 3
CHECK_FRAMES = 5
"""The first frames must show the wall: at least one of them ..."""
MIN_WALL_FRACTION = 0.5
"""... holds a plane facing the camera that covers this fraction of its valid depth pixels (a simulated wall
at 10 m covers 60%, the floor most of the rest; a walking recording's largest surface about 35%). Without
it the recording is refused after those frames, not after fitting planes to all of them."""


@dataclass(frozen=True)
class NoiseCalibration(_Frozen):
    """A fitted noise model and the binned measurements it was fitted to."""

    model: DepthNoiseModel
    z_m: np.ndarray
    """(B,) median plane depth of each bin."""
    sigma_m: np.ndarray
    """(B,) RMS residual along the optical axis (about the bin's mean)."""
    sigma_se_m: np.ndarray
    """(B,) its standard error, as if the samples were independent (they are spatially correlated, so
    this is a lower bound)."""
    count: np.ndarray
    """(B,) samples per bin."""
    frame_plane_depth_m: np.ndarray
    """(F,) median plane depth of each frame's samples; NaN where the frame held no plane."""


def plane_residuals(depth_m: np.ndarray, intrinsics: CameraIntrinsics, config: DepthStageConfig.Calibration,
                    seed: int) -> tuple[np.ndarray, np.ndarray] | None:
    """Plane depth z (N,) and residual (N,) along the optical axis of the pixels of one frame (H, W) that
    see its calibration plane; None when the frame holds no plane facing the camera."""
    points = positions(point_cloud(depth_m, intrinsics, stride=config.stride)).astype(float)
    min_points = max(MIN_PLANE_POINTS, int(config.min_plane_fraction * len(points)))
    if len(points) < min_points:
        return None
    z_ref = float(np.median(points[:, 2]))
    threshold = max(config.ransac_threshold_min_m, config.ransac_threshold_per_m * z_ref**2)
    planes = list(segment_planes(points, threshold, config.max_planes, min_points, config.ransac_iterations, seed))
    facing = [float(np.median(np.abs(points[i] @ p[:3]) / np.linalg.norm(points[i], axis=1))) for p, i in planes]
    chosen = [k for k, cos in enumerate(facing) if cos >= config.min_facing_cos]
    if not chosen:
        return None
    plane = planes[chosen[0]].plane
    # Other planes occlude it (the floor in front of a wall); a plane nearly parallel to it would hide it
    # completely, so such a plane is a slab of its own outliers, not a surface.
    others = [p.plane for k, p in enumerate(planes)
              if k != chosen[0] and abs(p.plane[:3] @ plane[:3]) < np.cos(np.deg2rad(MIN_OCCLUDER_ANGLE_DEG))]
    for _ in range(REFIT_ITERATIONS + 1):
        z_plane = ray_depth_on_plane(plane, points)
        seen = np.isfinite(z_plane)
        for other in others:  # the ray must meet the chosen plane before any other plane
            with np.errstate(invalid="ignore"):
                seen &= ~(ray_depth_on_plane(other, points) < z_plane)
        if seen.sum() < min_points:
            return None
        relative = (points[:, 2] - z_plane) / z_plane**2  # the window scales as stereo noise does
        centre = np.median(relative[seen])
        scale = MAD_TO_SIGMA * np.median(np.abs(relative[seen] - centre))
        with np.errstate(invalid="ignore"):
            keep = seen & (np.abs(relative - centre) <= config.refit_sigmas * scale)
        plane = fit_plane(points[keep])
    z_plane = ray_depth_on_plane(plane, points[keep])
    return z_plane, points[keep, 2] - z_plane


def calibrate_depth_noise(recording: Recording, config: DepthStageConfig, progress: bool = False) -> NoiseCalibration:
    """Fit the noise model to a recording of flat-wall frames; refuses a recording whose first CHECK_FRAMES
    frames show no wall, frames with no plane, a plane depth span under calibration.min_span_m, or fewer
    than three populated bins."""
    from scipy.optimize import lsq_linear
    from tqdm import tqdm

    cal = config.calibration
    check_depth_units(recording, config)
    K = recording.meta.depth_intrinsics
    z_parts, residual_parts = [], []
    plane_depth = np.full(recording.n_frames, np.nan)
    best = 0.0
    for i in tqdm(range(recording.n_frames), desc="wall frames", unit="frame", disable=not progress):
        depth = recording.depth_m(i)
        found = plane_residuals(depth, K, cal, cal.seed + i)
        if i < CHECK_FRAMES:
            strided = depth[::cal.stride, ::cal.stride]
            valid = np.count_nonzero(np.isfinite(strided) & (strided > 0))
            best = max(best, len(found[0]) / valid if found is not None and valid else 0.0)
            if i == min(CHECK_FRAMES, recording.n_frames) - 1 and best < MIN_WALL_FRACTION:
                raise InputError(recording.path, f"frames 0-{i} hold no flat surface facing the camera that covers "
                                                 f"{MIN_WALL_FRACTION:.0%} of their valid depth (the largest: "
                                                 f"{best:.0%}); record frames of a flat wall")
        if found is None:
            log.warning("%s: frame %d holds no plane facing the camera; skipped", recording.path, i)
            continue
        z_parts.append(found[0].astype(np.float32))
        residual_parts.append(found[1].astype(np.float32))
        plane_depth[i] = np.median(found[0])
    if not z_parts:
        raise InputError(recording.path, f"no plane facing the camera in any of its {recording.n_frames} frames "
                                         f"(a plane holds at least {cal.min_plane_fraction:.0%} of a frame's "
                                         "points); record frames of a flat wall")
    lo, hi = np.nanmin(plane_depth), np.nanmax(plane_depth)
    if hi - lo < cal.min_span_m:
        raise InputError(recording.path, f"the wall frames span plane depths {lo:.2f}-{hi:.2f} m, only "
                                         f"{hi - lo:.2f} m; calibration needs at least {cal.min_span_m:g} m "
                                         f"(e.g. a wall at 1, 2, ..., 10 m)")
    z, residual = np.concatenate(z_parts), np.concatenate(residual_parts)
    bins = _bin_statistics(z, residual, cal)
    if len(bins[0]) < 3:
        raise InputError(recording.path, f"only {len(bins[0])} depth bins hold {cal.min_bin_samples} samples; "
                                         "the fit of a, b, c needs at least 3")
    z_bin, sigma, count = bins
    if np.any(sigma <= 0):
        raise InputError(recording.path, f"no depth noise at {z_bin[np.argmin(sigma)]:.2f} m: the frames look "
                                         "rendered or smoothed; calibrate on the camera's raw depth")
    design = np.stack([np.ones_like(z_bin), z_bin, z_bin**2], axis=1)
    scale = sigma
    for _ in range(REWEIGHT_ITERATIONS):
        se = scale * np.sqrt(SD_VARIANCE / count)
        coef = lsq_linear(design / se[:, None], sigma / se, bounds=(0.0, np.inf)).x
        scale = np.maximum(design @ coef, 1e-3 * sigma.min())
    model = DepthNoiseModel(float(coef[0]), float(coef[1]), float(coef[2]),
                            range_m=(round(float(z_bin[0]), 3), round(float(z_bin[-1]), 3)),
                            source=f"koopgait calibrate-depth: {recording.meta.id}, {K.width_px}x{K.height_px} px, "
                                   f"{len(z_parts)} frames")
    log.info("noise model: a %.4g m, b %.4g, c %.4g /m over %.2f-%.2f m (%d bins)", *coef, z_bin[0], z_bin[-1],
             len(z_bin))
    return NoiseCalibration(model, z_bin, sigma, sigma * np.sqrt(SD_VARIANCE / count), count, plane_depth)


def _bin_statistics(z_m: np.ndarray, residual_m: np.ndarray, config: DepthStageConfig.Calibration):
    """Per populated bin of plane depth (bins centred on multiples of bin_width_m): median depth, RMS
    residual about the bin's mean, count (B,) each.

    The residuals are already cut at refit_sigmas robust sigmas, so the plain RMS is robust here; a MAD
    would not do: depth is quantised in disparity, and the median of quantised values sits on the grid.
    """
    index = np.floor(z_m / config.bin_width_m + 0.5).astype(np.int64)
    order = np.argsort(index, kind="stable")
    index, z_m, residual_m = index[order], z_m[order], residual_m[order].astype(float)
    starts = np.flatnonzero(np.r_[True, np.diff(index) != 0])[1:]
    rows = [(float(np.median(group_z)), float(np.std(group_r)), len(group_r))
            for group_z, group_r in zip(np.split(z_m, starts), np.split(residual_m, starts))
            if len(group_r) >= config.min_bin_samples]
    if not rows:
        return [np.empty(0)] * 3
    return [np.array(column, dtype=float) for column in zip(*rows)]


def plot_calibration(calibration: NoiseCalibration, path: str | Path,
                     reference: DepthNoiseModel | None = None) -> None:
    """PNG of the binned sigmas (with standard errors), the fitted model and, if given, a reference model;
    below, the bins' deviation from the fit in percent."""
    from matplotlib.figure import Figure

    path = Path(path)
    cal, model = calibration, calibration.model
    z = np.linspace(0.8 * cal.z_m.min(), 1.05 * cal.z_m.max(), 200)
    fig = Figure(figsize=(7, 6), layout="constrained")
    top, bottom = fig.subplots(2, 1, sharex=True, height_ratios=(3, 1))
    top.errorbar(cal.z_m, cal.sigma_m * 1000, yerr=cal.sigma_se_m * 1000, fmt="o", ms=4, label="binned RMS")
    top.plot(z, model.sigma_m(z) * 1000, label=f"fit: {model.a_m * 1000:.2f} mm + {model.b * 1000:.2f} mm/m z "
                                              f"+ {model.c_per_m * 1000:.3f} mm/m$^2$ z$^2$")
    if reference is not None:
        top.plot(z, reference.sigma_m(z) * 1000, "--", label="reference")
    top.set_ylabel("depth sigma (mm)")
    top.set_yscale("log")
    top.legend()
    top.grid(True, alpha=0.3)
    bottom.axhline(0.0, color="k", lw=0.8)
    bottom.plot(cal.z_m, 100 * (cal.sigma_m / model.sigma_m(cal.z_m) - 1), "o", ms=4)
    bottom.set_xlabel("plane depth z (m)")
    bottom.set_ylabel("bin / fit - 1 (%)")
    bottom.grid(True, alpha=0.3)
    if not path.parent.is_dir():
        raise InputError(path, f"folder {path.parent} does not exist")
    fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=".png", dir=path.parent)
    os.close(fd)
    try:
        fig.savefig(tmp, dpi=120)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
