"""What fusion reads: per-keyframe measurements as plain arrays in one frozen, validated record.

Perception (or a test) fills it; fusion never sees images, files or learned models. Keyframes are the
camera frames. Missing measurements are NaN; their sigmas are then ignored.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np

from pipeline.core.errors import InputError
from pipeline.core.records import SENSOR_LINK, CameraIntrinsics, CameraPose, ImuStream, _Frozen
from pipeline.core.skeleton import N_JOINTS, N_LINKS


def _problem(text: str) -> InputError:
    return InputError(None, f"fusion inputs: {text}")


@dataclass(frozen=True)
class ImuInput(_Frozen):
    """One IMU as fusion uses it: samples on the camera clock, its link, and what is known of it."""

    stream: ImuStream
    """Gyro (N, 3) rad/s in the sensor frame; t_s (N,) already on camera time."""
    link: int
    """Link index (pipeline.core.skeleton.LINKS) the sensor is strapped to."""
    R_link_sensor: np.ndarray | None = None
    """(3, 3) sensor-to-link rotation; None: calibrated from the recording (factors.calibrate_imus)."""
    gyro_bias_rad_s: np.ndarray | None = None
    """(3,) bias to subtract (zeros for a bias-corrected stream); None: estimated from still periods."""

    @classmethod
    def for_sensor(cls, stream: ImuStream, R_link_sensor: np.ndarray | None = None,
                   gyro_bias_rad_s: np.ndarray | None = None) -> "ImuInput":
        """The input for one of records.IMU_SENSORS (its link from records.SENSOR_LINK)."""
        if stream.sensor not in SENSOR_LINK:
            raise _problem(f"unknown IMU sensor {stream.sensor!r}; expected one of {', '.join(SENSOR_LINK)}")
        return cls(stream, SENSOR_LINK[stream.sensor], R_link_sensor, gyro_bias_rad_s)


@dataclass(frozen=True)
class FusionInputs(_Frozen):
    """Everything the EKF and the factor graph use, for K keyframes (shapes in the field docs)."""

    t_s: np.ndarray
    """(K,) keyframe times on the camera clock, strictly increasing."""
    uv_px: np.ndarray
    """(K, 7, 2) keypoint pixels in the depth image; NaN where missing."""
    pixel_sigma_px: np.ndarray
    """(K, 7) keypoint sigma per pixel coordinate (from the detector's confidence)."""
    depth_m: np.ndarray
    """(K, 7) sampled depth of each joint centre along the optical axis; NaN where missing."""
    depth_sigma_m: np.ndarray
    """(K, 7) sigma of each depth sample (from the calibrated noise model sigma(z))."""
    intrinsics: CameraIntrinsics
    camera_pose: CameraPose
    imus: tuple[ImuInput, ...] = ()
    """Any subset of the leg IMUs, none included."""
    contact_probability: np.ndarray | None = None
    """(K, 2) P(right, left foot on the floor), or None (no contact factors)."""
    activity: np.ndarray | None = None
    """(K,) activity codes (index into records.ACTIVITIES, -1 unknown), used when no classifier runs."""
    depth_surface_offset_m: np.ndarray | None = None
    """(7,) when depth_m is the surface depth: how far each joint centre lies behind the surface the
    camera sees (about the limb radius); the depth model is then z_joint - offset. None: zeros."""
    depth_pair_mixed: np.ndarray | None = None
    """(K, 3) bool per left/right pair (skeleton.LEG_PAIRS: hips, knees, feet): the pair's two depths measure
    its mean depth only (perception.depth.JointDepth.pair_mixed). None: no pair is mixed."""

    def __post_init__(self):
        def as_float(name, shape):
            value = getattr(self, name)
            if value is None:
                return
            array = np.array(value, dtype=float)
            if array.shape != shape:
                raise _problem(f"{name} must have shape {shape}, found {array.shape}")
            object.__setattr__(self, name, array)

        t = np.array(self.t_s, dtype=float)
        if t.ndim != 1 or len(t) < 2:
            raise _problem(f"t_s must be 1-D with at least two keyframes, found shape {t.shape}")
        if not np.all(np.isfinite(t)) or np.any(np.diff(t) <= 0):
            raise _problem("t_s must be finite and strictly increasing")
        object.__setattr__(self, "t_s", t)
        K = len(t)
        as_float("uv_px", (K, N_JOINTS, 2))
        as_float("pixel_sigma_px", (K, N_JOINTS))
        as_float("depth_m", (K, N_JOINTS))
        as_float("depth_sigma_m", (K, N_JOINTS))
        as_float("contact_probability", (K, 2))
        as_float("depth_surface_offset_m", (N_JOINTS,))
        if self.depth_pair_mixed is not None:
            mixed = np.array(self.depth_pair_mixed)
            if mixed.shape != (K, 3) or mixed.dtype != bool:
                raise _problem(f"depth_pair_mixed must be ({K}, 3) booleans, found {mixed.shape} {mixed.dtype}")
            object.__setattr__(self, "depth_pair_mixed", mixed)
        if self.activity is not None:
            activity = np.array(self.activity)
            if activity.shape != (K,) or not np.issubdtype(activity.dtype, np.integer):
                raise _problem(f"activity must be ({K},) integers, found {activity.shape} {activity.dtype}")
            object.__setattr__(self, "activity", activity.astype(int))
        seen_uv = np.all(np.isfinite(self.uv_px), axis=-1)
        if np.any(seen_uv & ~(self.pixel_sigma_px > 0)):
            raise _problem("pixel_sigma_px must be positive wherever a keypoint is given")
        seen_z = np.isfinite(self.depth_m)
        if np.any(seen_z & ~(self.depth_sigma_m > 0)):
            raise _problem("depth_sigma_m must be positive wherever a depth is given")
        if self.contact_probability is not None:
            p = self.contact_probability
            if np.any(np.isfinite(p) & ((p < 0) | (p > 1))):
                raise _problem("contact_probability must lie in [0, 1]")
        links = [imu.link for imu in self.imus]
        if any(not 0 <= link < N_LINKS for link in links) or len(set(links)) != len(links):
            raise _problem(f"IMU links must be distinct link indices, found {links}")
        for imu in self.imus:
            if imu.stream.gyro_rad_s.shape != (len(imu.stream.t_s), 3) or len(imu.stream.t_s) < 2:
                raise _problem(f"IMU {imu.stream.sensor}: gyro must be (N, 3) with N >= 2 samples")
            if np.any(np.diff(imu.stream.t_s) <= 0):
                raise _problem(f"IMU {imu.stream.sensor}: t_s must be strictly increasing")
            if imu.R_link_sensor is not None and np.shape(imu.R_link_sensor) != (3, 3):
                raise _problem(f"IMU {imu.stream.sensor}: R_link_sensor must be (3, 3)")
            if imu.gyro_bias_rad_s is not None and np.shape(imu.gyro_bias_rad_s) != (3,):
                raise _problem(f"IMU {imu.stream.sensor}: gyro_bias_rad_s must be (3,)")
        super().__post_init__()

    @property
    def n_keyframes(self) -> int:
        return len(self.t_s)

    def measured(self) -> np.ndarray:
        """(K, 7) bool: the keypoint is given (depth may still be missing)."""
        return np.all(np.isfinite(self.uv_px), axis=-1)

    def subset(self, first: int, stop: int) -> "FusionInputs":
        """Keyframes [first, stop) (the IMU streams are kept whole)."""
        values = {}
        for f in fields(self):
            value = getattr(self, f.name)
            if isinstance(value, np.ndarray) and f.name != "depth_surface_offset_m":
                value = value[first:stop]
            values[f.name] = value
        return FusionInputs(**values)
