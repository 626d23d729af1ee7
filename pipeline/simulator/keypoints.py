"""Simulated OpenPose BODY_25 detections of the 7 joints, in the depth image's pixels.

Per frame f, in this order:

1. Systematic markerless bias: each hip and knee carries a fixed 3-D offset, drawn once (RMS of its
   length `joint_offset_m`) and expressed in the body frame, so it moves with the person. The body
   frame, from the pelvis: x forward, y lateral (right hip -> left hip, made horizontal), z world up.
2. Pinhole projection; pixel noise, isotropic Gaussian with sigma growing linearly with the person's
   depth d (mean depth of the joints along the optical axis) from `pixel_noise_near_px` at d = 0 to
   `pixel_noise_far_px` at `far_distance_m` and beyond.
3. Confidence in [0.6, 0.95], falling with the person's depth and with the joint's pixel error.
4. Missed joints (confidence 0, x = y = 0): at random with `miss_probability`, and every joint behind
   the camera (depth < MIN_DEPTH_M) or whose noisy pixel lies outside the image.
5. Left/right leg swap episodes: outside an episode a new one starts with `swap_probability` per frame
   and lasts 1..swap_frames_max frames; in it the right and left hip/knee/ankle keypoints trade places.

MidHip (BODY_25 index 8) is the midpoint of the reported hips (missed when either is); every other
BODY_25 keypoint is (0, 0, 0). A frame with no reported joint has no person (P = 0).

Random numbers are drawn in a fixed order and amount whatever the config's magnitudes, so the same
seed with another config gives the same underlying draws (a noise-free run is the reference).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from pipeline.core.config import KeypointConfig
from pipeline.core.errors import ConfigError
from pipeline.core.records import CameraIntrinsics, CameraPose, _Frozen
from pipeline.core.skeleton import BODY25, BODY25_MIDHIP, MIRROR, N_JOINTS, frames_from_axes

log = logging.getLogger(__name__)

N_BODY25 = 25
CONFIDENCE_MAX = 0.95
CONFIDENCE_MIN = 0.6
MIN_DEPTH_M = 0.1
"""Joints closer to the camera plane than this (or behind it) are not detected."""
OFFSET_JOINTS = (1, 2, 4, 5)
"""Joints with a systematic markerless offset: the hips and knees."""


@dataclass(frozen=True)
class KeypointSimulation(_Frozen):
    """Simulated detector output per frame, and the errors injected into it.

    `missed` and the keypoints refer to the output slots (BODY25[j] holds joint j's keypoint as
    reported, i.e. the other leg's joint in a swapped frame).
    """

    people: tuple[np.ndarray, ...]
    """Per frame an array (P, 25, 3) of BODY_25 [x_px, y_px, confidence]; P = 1, or 0 with no joint seen."""
    swapped: np.ndarray
    """(F,) bool: frames inside a left/right leg swap episode."""
    swap_episodes: np.ndarray
    """(E, 2) int: [first, stop) frame of each swap episode."""
    missed: np.ndarray
    """(F, 7) bool: the joint's keypoint is missing (confidence 0)."""
    joint_offset_body_m: np.ndarray
    """(7, 3) systematic offset of each joint in the body frame (zero but for hips and knees)."""
    pixel_sigma_px: np.ndarray
    """(F,) pixel noise sigma per coordinate used in each frame."""

    def __post_init__(self):
        super().__post_init__()
        for frame in self.people:
            frame.flags.writeable = False

    @property
    def n_frames(self) -> int:
        return len(self.people)


def body_frames(joints_world_m: np.ndarray) -> np.ndarray:
    """Body frames (F, 3, 3) from joints (F, 7, 3): columns forward, lateral (right -> left hip, made
    horizontal), world up."""
    joints = np.asarray(joints_world_m, dtype=float)
    lateral = joints[:, 4] - joints[:, 1]
    up = np.broadcast_to(np.array([0.0, 0.0, 1.0]), lateral.shape)
    R = frames_from_axes(up, lateral)  # columns: lateral, up x lateral (= backward), up
    return np.stack([-R[..., 1], R[..., 0], R[..., 2]], axis=-1)


def _check(joints_world_m: np.ndarray, config: KeypointConfig) -> None:
    if joints_world_m.ndim != 3 or joints_world_m.shape[1:] != (N_JOINTS, 3):
        raise ValueError(f"simulate_keypoints: joints must be (F, {N_JOINTS}, 3), found {joints_world_m.shape}")
    for name in ("miss_probability", "swap_probability"):
        value = getattr(config, name)
        if not 0.0 <= value <= 1.0:
            raise ConfigError(None, f"simulator.keypoints.{name}: expected a probability, found {value}")
    for name in ("pixel_noise_near_px", "pixel_noise_far_px", "joint_offset_m"):
        if getattr(config, name) < 0:
            raise ConfigError(None, f"simulator.keypoints.{name}: must not be negative")
    if config.far_distance_m <= 0:
        raise ConfigError(None, "simulator.keypoints.far_distance_m: must be positive")
    if config.swap_frames_max < 1:
        raise ConfigError(None, "simulator.keypoints.swap_frames_max: must be at least 1")


def _swap_episodes(starts: np.ndarray, lengths: np.ndarray) -> np.ndarray:
    """Non-overlapping episodes (E, 2) [first, stop) from per-frame start draws (F,) and lengths (F,).

    A draw inside a running episode is ignored (a loop over the few starts, not over frames).
    """
    n = len(starts)
    episodes, free_from = [], 0
    for f in np.flatnonzero(starts):
        if f >= free_from:
            stop = min(int(f + lengths[f]), n)
            episodes.append((int(f), stop))
            free_from = stop
    return np.array(episodes, dtype=int).reshape(-1, 2)


def simulate_keypoints(
    joints_world_m: np.ndarray,
    intrinsics: CameraIntrinsics,
    pose: CameraPose,
    config: KeypointConfig,
    rng: np.random.Generator,
) -> KeypointSimulation:
    """Detector output for true joints (F, 7, 3) (world, one camera frame each; NaN rows are missed)."""
    joints = np.asarray(joints_world_m, dtype=float)
    _check(joints, config)
    n_frames = len(joints)

    # Draws, fixed in order and amount.
    offset_body = np.zeros((N_JOINTS, 3))
    per_axis = config.joint_offset_m / np.sqrt(3.0)  # RMS of the 3-D length is joint_offset_m
    offset_body[list(OFFSET_JOINTS)] = rng.normal(0.0, per_axis, (len(OFFSET_JOINTS), 3))
    noise_unit = rng.standard_normal((n_frames, N_JOINTS, 2))
    miss_draw = rng.random((n_frames, N_JOINTS))
    swap_starts = rng.random(n_frames) < config.swap_probability
    swap_lengths = rng.integers(1, config.swap_frames_max + 1, n_frames)

    detected_world = joints + np.einsum("fab,jb->fja", body_frames(joints), offset_body)
    p_camera = pose.to_camera(detected_world)  # (F, 7, 3)
    depth = p_camera[..., 2]
    finite = np.all(np.isfinite(p_camera), axis=-1)

    true_depth = pose.to_camera(joints)[..., 2]
    seen = np.isfinite(true_depth)
    person_depth = np.where(seen, true_depth, 0.0).sum(1) / np.maximum(seen.sum(1), 1)
    person_depth = np.where(seen.any(1), np.clip(person_depth, 0.0, None), config.far_distance_m)
    far_fraction = np.clip(person_depth / config.far_distance_m, 0.0, 1.0)  # (F,)
    sigma = config.pixel_noise_near_px + (config.pixel_noise_far_px - config.pixel_noise_near_px) * far_fraction

    with np.errstate(divide="ignore", invalid="ignore"):
        uv_true = intrinsics.project(np.where(finite[..., None] & (depth[..., None] > 0), p_camera, np.nan))
    noise = noise_unit * sigma[:, None, None]
    uv = uv_true + noise
    in_image = (
        finite
        & (depth >= MIN_DEPTH_M)
        & (uv[..., 0] >= 0.0) & (uv[..., 0] < intrinsics.width_px)
        & (uv[..., 1] >= 0.0) & (uv[..., 1] < intrinsics.height_px)
    )
    missed = ~in_image | (miss_draw < config.miss_probability)

    error_scale = 3.0 * max(config.pixel_noise_near_px, config.pixel_noise_far_px, 1e-12)
    error_fraction = np.clip(np.linalg.norm(noise, axis=-1) / error_scale, 0.0, 1.0)  # (F, 7)
    confidence = CONFIDENCE_MAX - (CONFIDENCE_MAX - CONFIDENCE_MIN) * (
        0.5 * far_fraction[:, None] + 0.5 * error_fraction
    )

    episodes = _swap_episodes(swap_starts, swap_lengths)
    swapped = np.zeros(n_frames, dtype=bool)
    for first, stop in episodes:
        swapped[first:stop] = True
    mirror = list(MIRROR)
    uv = np.where(swapped[:, None, None], uv[:, mirror], uv)
    confidence = np.where(swapped[:, None], confidence[:, mirror], confidence)
    missed = np.where(swapped[:, None], missed[:, mirror], missed)

    body25 = np.zeros((n_frames, N_BODY25, 3))
    reported = ~missed
    body25[:, list(BODY25), :2] = np.where(reported[..., None], uv, 0.0)
    body25[:, list(BODY25), 2] = np.where(reported, confidence, 0.0)
    hips = reported[:, 1] & reported[:, 4]
    body25[:, BODY25_MIDHIP, :2] = np.where(hips[:, None], 0.5 * (uv[:, 1] + uv[:, 4]), 0.0)
    body25[:, BODY25_MIDHIP, 2] = np.where(hips, 0.5 * (confidence[:, 1] + confidence[:, 4]), 0.0)

    present = reported.any(axis=1)
    empty = np.zeros((0, N_BODY25, 3))
    people = tuple(body25[f : f + 1].copy() if present[f] else empty.copy() for f in range(n_frames))
    log.debug(
        "simulated keypoints for %d frames: %d without a person, %.1f%% joints missed, %d swap episodes",
        n_frames, int((~present).sum()), 100.0 * missed.mean() if n_frames else 0.0, len(episodes),
    )
    return KeypointSimulation(
        people=people,
        swapped=swapped,
        swap_episodes=episodes,
        missed=missed,
        joint_offset_body_m=offset_body,
        pixel_sigma_px=sigma,
    )
