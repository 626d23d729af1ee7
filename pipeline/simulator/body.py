"""Records the simulator passes between its parts: the body's motion and surface, and the scene."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline.core.records import CameraPose, _Frozen


@dataclass(frozen=True)
class BodyShape(_Frozen):
    """The body surface the depth camera sees: capsules around the links, a torso, a head, feet."""

    link_radius_m: np.ndarray
    """(6,) capsule radius per link (pelvis links, thighs, shanks)."""
    torso_radius_m: float
    """Capsule from the hip centre to `torso_top_m` above the sternum."""
    torso_top_m: float
    head_radius_m: float
    """Sphere centred `head_height_m` above the sternum."""
    head_height_m: float
    foot_radius_m: float
    """Capsule from the ankle to the toe."""


@dataclass(frozen=True)
class BodyMotion(_Frozen):
    """Ground-truth motion on a uniform clock (the simulator's dense clock, or a sensor's)."""

    t_s: np.ndarray
    """(T,) uniform."""
    joints_world_m: np.ndarray
    """(T, 7, 3)"""
    R_world_link: np.ndarray
    """(T, 6, 3, 3) link frames, z along the link, x lateral (right -> left hip)."""
    toes_world_m: np.ndarray
    """(T, 2, 3) right and left toe tips (for the foot surface)."""
    activity: np.ndarray
    """(T,) int8 codes into records.ACTIVITIES."""
    contact: np.ndarray
    """(T, 2) bool: right, left foot on the floor."""
    link_lengths_m: np.ndarray
    """(6,)"""

    @property
    def rate_hz(self) -> float:
        return float(1.0 / np.median(np.diff(self.t_s)))

    def every(self, step: int) -> "BodyMotion":
        """Every `step`-th sample (a sensor's clock when `step` divides the dense rate)."""
        return BodyMotion(
            self.t_s[::step], self.joints_world_m[::step], self.R_world_link[::step],
            self.toes_world_m[::step], self.activity[::step], self.contact[::step], self.link_lengths_m,
        )


@dataclass(frozen=True)
class Box(_Frozen):
    """A static box in the scene (chair seat, backrest, a wall)."""

    centre_world_m: np.ndarray
    """(3,)"""
    size_m: np.ndarray
    """(3,) full extents along the box's own axes."""
    yaw_rad: float = 0.0
    """Rotation of the box about the world z axis."""


@dataclass(frozen=True)
class Scene:
    """Static geometry: the floor (z = 0, `floor_half_size_m` around the origin) and boxes."""

    boxes: tuple[Box, ...]
    floor_half_size_m: float = 30.0


def look_at_pose(position_m: np.ndarray, yaw_rad: float, pitch_deg: float) -> CameraPose:
    """Camera at `position_m` looking along heading `yaw_rad` (world, about z), tilted down by pitch.

    The optical frame is x right, y down, z forward.
    """
    pitch = np.deg2rad(pitch_deg)
    forward = np.array([np.cos(yaw_rad) * np.cos(pitch), np.sin(yaw_rad) * np.cos(pitch), -np.sin(pitch)])
    right = np.array([np.sin(yaw_rad), -np.cos(yaw_rad), 0.0])
    down = np.cross(forward, right)
    R = np.stack([right, down, forward], axis=1)
    return CameraPose(R_world_camera=R, t_world_camera_m=np.asarray(position_m, dtype=float))
