"""The typed, strict config tree: frozen dataclasses, one docstring per field, loaded from YAML.

`load_config(path, overrides)` reads `configs/default.yaml` (or a user file), applies `key.sub=value`
overrides, and refuses unknown keys (listing the valid ones) and values of the wrong type.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path

import yaml

from pipeline.errors import ConfigError

DEFAULT_CONFIG = Path(__file__).resolve().parent.parent / "configs" / "default.yaml"


@dataclass(frozen=True)
class DepthCameraConfig:
    """The simulated Intel RealSense D435 depth stream (DESIGN.md "Sensor numbers")."""

    width_px: int = 848
    height_px: int = 480
    fx_px: float = 424.0
    fy_px: float = 424.0
    rate_hz: float = 30.0
    baseline_m: float = 0.05
    """Stereo baseline; the right imager sits this far along the optical x axis."""
    subpixel_px: float = 0.08
    """RMS disparity error: sigma_z = z^2 subpixel / (fx baseline)."""
    disparity_step_px: float = 0.03125
    """Disparity quantisation (1/32 px)."""
    noise_correlation_px: float = 1.5
    """Spatial correlation (Gaussian sigma, pixels) of the disparity noise."""
    range_max_m: float = 12.0
    """No valid depth beyond this distance."""
    fill_falloff_start_m: float = 10.0
    """Valid-pixel probability falls linearly from 1 here to 0 at range_max_m."""
    hole_probability: float = 0.01
    """Chance that a pixel is a random hole."""
    grazing_hole_cos: float = 0.15
    """Pixels whose surface normal is this close to perpendicular to the ray (|cos|) are holes."""
    flying_pixel_probability: float = 0.3
    """Chance that a pixel at a depth edge takes a depth between foreground and background."""
    edge_jump_m: float = 0.3
    """Depth difference between neighbours that counts as an edge."""
    height_m: float = 1.0
    """Camera height above the floor."""
    pitch_deg: float = 5.0
    """Downward tilt of the optical axis."""


@dataclass(frozen=True)
class ImuConfig:
    """Simulated IMUs (DESIGN.md "Sensor numbers")."""

    rate_hz: float = 120.0
    gyro_noise_density_deg_s_rt_hz: float = 0.01
    soft_tissue_factor: float = 5.0
    """Inflation of the gyro and accelerometer noise for skin-mounted sensors."""
    gyro_bias_deg_h: float = 10.0
    """RMS turn-on gyro bias per axis."""
    gyro_bias_walk_deg_s_rt_s: float = 0.0005
    """Gyro bias random walk."""
    acc_noise_density_ug_rt_hz: float = 200.0
    acc_bias_m_s2: float = 0.02
    misalignment_max_deg: float = 15.0
    """Mounting misalignment: uniform angle up to this, about a random axis."""
    clock_offset_max_s: float = 0.05
    """The IMU clock is offset from the camera's by up to this (uniform, either sign)."""
    surface_offset_m: float = 0.05
    """The sensor sits this far from the link axis (on the lateral side)."""


@dataclass(frozen=True)
class KeypointConfig:
    """Simulated 2-D detector output (OpenPose BODY_25), in the depth image's pixels."""

    pixel_noise_near_px: float = 2.0
    """Pixel noise sigma for a person near the camera (the floor of the noise)."""
    pixel_noise_far_px: float = 5.0
    """Pixel noise sigma when the person is at far_distance_m or beyond."""
    far_distance_m: float = 12.0
    joint_offset_m: float = 0.02
    """Systematic markerless bias of hip and knee centres (RMS per participant, fixed in the body)."""
    miss_probability: float = 0.02
    """Chance per joint and frame that the detector misses it."""
    swap_probability: float = 0.005
    """Chance per frame that a left/right leg swap episode starts."""
    swap_frames_max: int = 4
    """A swap episode lasts 1..swap_frames_max frames."""


@dataclass(frozen=True)
class GaitConfig:
    """Participant and gait parameter ranges the simulator draws from (seeded per participant)."""

    stature_m: tuple[float, float] = (1.50, 1.90)
    speed_m_s: tuple[float, float] = (0.5, 1.5)
    cadence_steps_min: tuple[float, float] = (80.0, 120.0)
    step_width_m: tuple[float, float] = (0.08, 0.12)
    asymmetry: tuple[float, float] = (0.0, 0.1)
    """Relative difference between right and left step length."""
    stance_fraction: float = 0.6
    truth_rate_hz: float = 200.0
    seat_height_m: float = 0.45
    transition_s: tuple[float, float] = (1.5, 3.0)
    """Duration of a sit-to-stand or stand-to-sit transition."""


@dataclass(frozen=True)
class SimulatorConfig:
    camera: DepthCameraConfig = field(default_factory=DepthCameraConfig)
    imu: ImuConfig = field(default_factory=ImuConfig)
    keypoints: KeypointConfig = field(default_factory=KeypointConfig)
    gait: GaitConfig = field(default_factory=GaitConfig)


@dataclass(frozen=True)
class DepthStageConfig:
    """Perception: the Open3D depth stages and joint depth sampling (perception/depth.py)."""


@dataclass(frozen=True)
class KeypointStageConfig:
    """Perception: keypoint ingest, person tracking and left/right swap repair (perception/keypoints.py)."""


@dataclass(frozen=True)
class ImuStageConfig:
    """Perception: IMU cleaning, resampling, gyro bias and camera-IMU clock offset (perception/imu.py)."""


@dataclass(frozen=True)
class PerceptionConfig:
    depth: DepthStageConfig = field(default_factory=DepthStageConfig)
    keypoints: KeypointStageConfig = field(default_factory=KeypointStageConfig)
    imu: ImuStageConfig = field(default_factory=ImuStageConfig)


@dataclass(frozen=True)
class LearningConfig:
    """Learned priors: datasets, Koopman EDMD, contact classifier (learning/)."""


@dataclass(frozen=True)
class Config:
    """The whole tree; every run saves the resolved tree next to its outputs."""

    simulator: SimulatorConfig = field(default_factory=SimulatorConfig)
    perception: PerceptionConfig = field(default_factory=PerceptionConfig)
    learning: LearningConfig = field(default_factory=LearningConfig)


def _type_name(tp) -> str:
    return getattr(tp, "__name__", str(tp))


def _coerce(value, tp, where: str, source: str):
    """Check `value` against type `tp` (a dataclass, tuple, Union, scalar) and build the typed value."""
    origin = typing.get_origin(tp)
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, dict):
            raise ConfigError(source, f"{where}: expected a mapping, found {type(value).__name__}")
        return _build(tp, value, where, source)
    if origin in (typing.Union, types.UnionType):
        options = typing.get_args(tp)
        if value is None and type(None) in options:
            return None
        for option in options:
            if option is type(None):
                continue
            try:
                return _coerce(value, option, where, source)
            except ConfigError:
                continue
        raise ConfigError(source, f"{where}: {value!r} is not a {tp}")
    if origin is tuple:
        args = typing.get_args(tp)
        if not isinstance(value, (list, tuple)):
            raise ConfigError(source, f"{where}: expected a list, found {value!r}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_coerce(v, args[0], f"{where}[{i}]", source) for i, v in enumerate(value))
        if len(value) != len(args):
            raise ConfigError(source, f"{where}: expected {len(args)} values, found {len(value)}")
        return tuple(_coerce(v, a, f"{where}[{i}]", source) for i, (v, a) in enumerate(zip(value, args)))
    if origin is typing.Literal:
        if value not in typing.get_args(tp):
            raise ConfigError(source, f"{where}: {value!r} is not one of {typing.get_args(tp)}")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(source, f"{where}: expected a number, found {value!r}")
        return float(value)
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(source, f"{where}: expected an integer, found {value!r}")
        return value
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(source, f"{where}: expected true or false, found {value!r}")
        return value
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(source, f"{where}: expected text, found {value!r}")
        return value
    raise ConfigError(source, f"{where}: unsupported config type {_type_name(tp)}")


def _build(cls, data: dict, where: str, source: str):
    hints = typing.get_type_hints(cls)
    names = [f.name for f in dataclasses.fields(cls)]
    unknown = sorted(set(data) - set(names))
    if unknown:
        prefix = f"{where}." if where else ""
        raise ConfigError(source, f"unknown key {prefix}{unknown[0]}; valid keys here: {', '.join(names)}")
    kwargs = {}
    for name, value in data.items():
        kwargs[name] = _coerce(value, hints[name], f"{where}.{name}" if where else name, source)
    return cls(**kwargs)


def _parse_override(text: str, source: str) -> tuple[list[str], object]:
    if "=" not in text:
        raise ConfigError(source, f"override {text!r} is not of the form key.sub=value")
    key, raw = text.split("=", 1)
    return key.strip().split("."), yaml.safe_load(raw)


def load_config(path: str | Path | None = None, overrides: typing.Sequence[str] = ()) -> Config:
    """The config tree from YAML (default: configs/default.yaml) plus `key.sub=value` overrides."""
    source = Path(path) if path is not None else DEFAULT_CONFIG
    if path is None and not source.exists():
        data: dict = {}
    else:
        try:
            data = yaml.safe_load(source.read_text()) or {}
        except FileNotFoundError:
            raise ConfigError(source, "config file not found") from None
        except yaml.YAMLError as exc:
            raise ConfigError(source, f"not valid YAML ({str(exc).splitlines()[0]})") from None
    if not isinstance(data, dict):
        raise ConfigError(source, "the top level must be a mapping")
    for text in overrides:
        keys, value = _parse_override(text, "--set")
        node = data
        for key in keys[:-1]:
            node = node.setdefault(key, {})
            if not isinstance(node, dict):
                raise ConfigError("--set", f"{text}: {key} is not a section")
        node[keys[-1]] = value
    return _build(Config, data, "", str(source))


def config_to_dict(config) -> dict:
    """Plain nested dict (lists for tuples), for saving as YAML or hashing."""
    def plain(value):
        if isinstance(value, (tuple, list)):
            return [plain(v) for v in value]
        if isinstance(value, dict):
            return {k: plain(v) for k, v in value.items()}
        return value

    return plain(dataclasses.asdict(config))


def config_hash(config) -> str:
    """Short, stable hash of a config (sub)tree."""
    text = json.dumps(config_to_dict(config), sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def save_config(config, path: str | Path) -> None:
    Path(path).write_text(yaml.safe_dump(config_to_dict(config), sort_keys=False))
