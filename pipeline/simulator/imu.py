"""Simulated leg IMUs: gyro and accelerometer in each sensor's own frame, on the IMU's own clock.

Each sensor samples the dense motion record by index (every `dense_rate / rate_hz`-th sample). The
sensor frame is R_world_sensor = R_world_link R_link_sensor, with a random mounting misalignment
R_link_sensor. The sensor sits at the middle of its link, `surface_offset_m` out along the link's
lateral axis on the outside of the leg: the link x axis points from the right hip to the left, so
right-leg sensors sit at -x and left-leg sensors at +x (p_link_sensor = [-+offset, 0, l / 2]).

Signals (sample i at camera time t_i, dt = 1 / rate_hz):

- gyro_i = Log(R_i^T R_{i+1}) / dt + bias_i + noise_i, the constant body rate that carries the sensor
  frame from t_i to t_{i+1} exactly (R_{i+1} = R_i Exp(gyro_i dt) without noise); the last sample
  repeats the one before it. bias_i = turn-on bias + a random walk.
- acc_i = R_i^T (p_ddot(t_i) + [0, 0, 9.81]) + bias + noise, the specific force (+9.81 up at rest);
  p_ddot by central differences on the dense clock.
- t_imu = t_camera - clock_offset_s, so t_camera = t_imu + clock_offset_s (RecordingMeta).

Random numbers are drawn in a fixed order and amount whatever the config's magnitudes, so two runs
with the same seed and different noise levels share their misalignments and clock offset (common
random numbers: a noise-free run is the exact reference of a noisy one).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Sequence

import numpy as np
import yaml
from scipy.spatial.transform import Rotation

from pipeline.core import records
from pipeline.core.config import ImuConfig
from pipeline.core.errors import ConfigError
from pipeline.core.records import GRAVITY_M_S2, ImuPlacement, ImuStream, _Frozen
from pipeline.simulator.body import BodyMotion
from pipeline.core.skeleton import LINK_NAMES, LINKS

log = logging.getLogger(__name__)

MICRO_G_M_S2 = GRAVITY_M_S2 * 1e-6
"""One micro-g in m/s^2."""


@dataclass(frozen=True)
class ImuTruth(_Frozen):
    """What the IMU simulator drew: the numbers an IMU calibration should recover. Rows follow `sensors`."""

    clock_offset_s: float
    """t_camera = t_imu + clock_offset_s (shared by all sensors)."""
    sensors: tuple[str, ...]
    links: tuple[int, ...]
    """Link index (skeleton.LINKS) of each sensor."""
    R_link_sensor: np.ndarray
    """(S, 3, 3) mounting rotation, sensor frame to link frame."""
    p_link_sensor_m: np.ndarray
    """(S, 3) sensor position in its link's frame (origin at the parent joint)."""
    gyro_bias_rad_s: np.ndarray
    """(S, 3) gyro bias at the first sample, sensor frame."""
    gyro_bias_mean_rad_s: np.ndarray
    """(S, 3) gyro bias averaged over the recording (the bias walks)."""
    acc_bias_m_s2: np.ndarray
    """(S, 3) constant accelerometer bias, sensor frame."""

    def index(self, sensor: str) -> int:
        """Row of `sensor` in the arrays."""
        return self.sensors.index(sensor)

    @property
    def misalignment_rad(self) -> np.ndarray:
        """(S,) rotation angle of each R_link_sensor."""
        return np.linalg.norm(Rotation.from_matrix(self.R_link_sensor).as_rotvec(), axis=-1)

    def placements(self, with_rotation: bool = True) -> tuple[ImuPlacement, ...]:
        """recording.yaml placements; without the rotation when fusion should calibrate it."""
        return tuple(
            ImuPlacement(s, link, self.R_link_sensor[k].copy() if with_rotation else None)
            for k, (s, link) in enumerate(zip(self.sensors, self.links))
        )

    def to_yaml_text(self) -> str:
        """truth/imu.yaml: the drawn clock offset, placements and biases (radians, metres, seconds)."""
        data = {
            "convention": "t_camera = t_imu + clock_offset_s; R_link_sensor maps sensor to link frame",
            "clock_offset_s": float(self.clock_offset_s),
            "sensors": {
                s: {
                    "link": int(self.links[k]),
                    "R_link_sensor": self.R_link_sensor[k].tolist(),
                    "misalignment_deg": float(np.rad2deg(self.misalignment_rad[k])),
                    "p_link_sensor_m": self.p_link_sensor_m[k].tolist(),
                    "gyro_bias_rad_s": self.gyro_bias_rad_s[k].tolist(),
                    "gyro_bias_mean_rad_s": self.gyro_bias_mean_rad_s[k].tolist(),
                    "acc_bias_m_s2": self.acc_bias_m_s2[k].tolist(),
                }
                for k, s in enumerate(self.sensors)
            },
        }
        return yaml.safe_dump(data, sort_keys=False)

    @classmethod
    def from_yaml_text(cls, text: str) -> "ImuTruth":
        """Inverse of `to_yaml_text`."""
        data = yaml.safe_load(text)
        rows = data["sensors"]
        sensors = tuple(rows)

        def stack(key: str) -> np.ndarray:
            return np.array([rows[s][key] for s in sensors], dtype=float)

        return cls(
            clock_offset_s=float(data["clock_offset_s"]),
            sensors=sensors,
            links=tuple(int(rows[s]["link"]) for s in sensors),
            R_link_sensor=stack("R_link_sensor"),
            p_link_sensor_m=stack("p_link_sensor_m"),
            gyro_bias_rad_s=stack("gyro_bias_rad_s"),
            gyro_bias_mean_rad_s=stack("gyro_bias_mean_rad_s"),
            acc_bias_m_s2=stack("acc_bias_m_s2"),
        )


def _sample_step(t_s: np.ndarray, rate_hz: float) -> tuple[int, float]:
    """Dense samples per IMU sample, and the dense period; refuses a rate that does not divide the clock."""
    if len(t_s) < 6:
        raise ValueError(f"simulate_imus: need at least 6 motion samples, found {len(t_s)}")
    dt = np.diff(t_s)
    h = float((t_s[-1] - t_s[0]) / (len(t_s) - 1))
    if h <= 0 or np.max(np.abs(dt - h)) > 1e-6 * h:
        raise ValueError("simulate_imus: the motion clock is not uniform and increasing")
    if rate_hz <= 0:
        raise ConfigError(None, f"simulator.imu.rate_hz: expected a positive rate, found {rate_hz}")
    ratio = 1.0 / (h * rate_hz)
    step = int(round(ratio))
    if step < 1 or abs(ratio - step) > 1e-6 * ratio:
        raise ConfigError(
            None, f"simulator.imu.rate_hz: {rate_hz:g} Hz does not divide the {1.0 / h:g} Hz motion clock"
        )
    return step, h


def _second_derivative(p: np.ndarray, h: float) -> np.ndarray:
    """d^2 p / dt^2 of (T, 3) samples with period h: central differences inside, and at each end the
    one-sided six-point stencil (fourth order), so the end samples are no worse than the others."""
    a = np.empty_like(p)
    a[1:-1] = (p[2:] - 2.0 * p[1:-1] + p[:-2]) / h**2
    ends = np.array([45.0, -154.0, 214.0, -156.0, 61.0, -10.0]) / (12.0 * h**2)
    a[0] = ends @ p[:6]
    a[-1] = ends @ p[::-1][:6]
    return a


def _random_rotation(rng: np.random.Generator, max_angle_rad: float) -> np.ndarray:
    """Rotation (3, 3) about a uniformly random axis by an angle uniform in [0, max_angle_rad]."""
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    angle = rng.uniform(0.0, max_angle_rad)
    return Rotation.from_rotvec(angle * axis).as_matrix()


def _body_rates(R_world_sensor: np.ndarray, dt_s: float) -> np.ndarray:
    """Sensor-frame rates (N, 3) with R_{i+1} = R_i Exp(w_i dt) for rotations (N, 3, 3); w_{N-1} = w_{N-2}."""
    relative = np.swapaxes(R_world_sensor[:-1], -1, -2) @ R_world_sensor[1:]
    w = Rotation.from_matrix(relative).as_rotvec() / dt_s
    return np.concatenate([w, w[-1:]], axis=0)


def simulate_imus(
    motion: BodyMotion,
    config: ImuConfig,
    rng: np.random.Generator,
    sensors: Sequence[str] = records.IMU_SENSORS,
) -> tuple[tuple[ImuStream, ...], ImuTruth]:
    """IMU streams (one per sensor, N samples each, on the IMU clock) and the truth that made them.

    `motion` is on a uniform dense clock (the camera's time base) that `config.rate_hz` divides; the
    IMU takes every step-th sample starting with the first. Raises ConfigError when the rate does not
    divide the motion clock.
    """
    unknown = [s for s in sensors if s not in records.SENSOR_LINK]
    if unknown:
        raise ConfigError(None, f"unknown IMU sensor {unknown[0]!r}; valid: {', '.join(records.IMU_SENSORS)}")
    step, h = _sample_step(np.asarray(motion.t_s, dtype=float), config.rate_hz)
    index = np.arange(0, len(motion.t_s), step)
    n = len(index)
    if n < 2:
        raise ValueError(f"simulate_imus: the motion is shorter than two IMU samples ({len(motion.t_s)} dense)")
    dt = step * h
    rate = 1.0 / dt

    gyro_sigma = np.deg2rad(config.gyro_noise_density_deg_s_rt_hz) * config.soft_tissue_factor * np.sqrt(rate)
    acc_sigma = config.acc_noise_density_ug_rt_hz * MICRO_G_M_S2 * config.soft_tissue_factor * np.sqrt(rate)
    bias_sigma = np.deg2rad(config.gyro_bias_deg_h) / 3600.0
    walk_sigma = np.deg2rad(config.gyro_bias_walk_deg_s_rt_s) * np.sqrt(dt)
    gravity = np.array([0.0, 0.0, GRAVITY_M_S2])

    clock_offset = float(rng.uniform(-config.clock_offset_max_s, config.clock_offset_max_s))
    t_imu = np.asarray(motion.t_s, dtype=float)[index] - clock_offset

    streams, R_ls_all, p_ls_all, b0_all, bmean_all, ba_all, links = [], [], [], [], [], [], []
    for sensor in sensors:
        link = records.SENSOR_LINK[sensor]
        parent, child = LINKS[link]
        side = -1.0 if LINK_NAMES[link].startswith("r_") else 1.0
        R_link_sensor = _random_rotation(rng, np.deg2rad(config.misalignment_max_deg))
        gyro_bias0 = rng.normal(0.0, bias_sigma, 3)
        gyro_walk = rng.normal(0.0, walk_sigma, (n - 1, 3))
        gyro_noise = rng.normal(0.0, gyro_sigma, (n, 3))
        acc_bias = rng.normal(0.0, config.acc_bias_m_s2, 3)
        acc_noise = rng.normal(0.0, acc_sigma, (n, 3))

        R_world_link = np.asarray(motion.R_world_link[:, link], dtype=float)  # (T, 3, 3)
        joints = np.asarray(motion.joints_world_m, dtype=float)
        lateral = R_world_link[:, :, 0]  # link x axis, right -> left
        p_world = 0.5 * (joints[:, parent] + joints[:, child]) + side * config.surface_offset_m * lateral
        acc_world = _second_derivative(p_world, h)[index] + gravity  # (N, 3)
        R_world_sensor = R_world_link[index] @ R_link_sensor  # (N, 3, 3)

        gyro_bias = gyro_bias0 + np.concatenate([np.zeros((1, 3)), np.cumsum(gyro_walk, axis=0)])
        gyro = _body_rates(R_world_sensor, dt) + gyro_bias + gyro_noise
        acc = np.einsum("nji,nj->ni", R_world_sensor, acc_world) + acc_bias + acc_noise
        streams.append(ImuStream(sensor=sensor, t_s=t_imu.copy(), gyro_rad_s=gyro, acc_m_s2=acc))

        links.append(link)
        R_ls_all.append(R_link_sensor)
        p_ls_all.append([side * config.surface_offset_m, 0.0, 0.5 * float(motion.link_lengths_m[link])])
        b0_all.append(gyro_bias0)
        bmean_all.append(gyro_bias.mean(axis=0))
        ba_all.append(acc_bias)

    truth = ImuTruth(
        clock_offset_s=clock_offset,
        sensors=tuple(sensors),
        links=tuple(links),
        R_link_sensor=np.array(R_ls_all).reshape(-1, 3, 3),
        p_link_sensor_m=np.array(p_ls_all, dtype=float).reshape(-1, 3),
        gyro_bias_rad_s=np.array(b0_all).reshape(-1, 3),
        gyro_bias_mean_rad_s=np.array(bmean_all).reshape(-1, 3),
        acc_bias_m_s2=np.array(ba_all).reshape(-1, 3),
    )
    log.debug(
        "simulated %d IMUs: %d samples at %g Hz, clock offset %.4f s, gyro sigma %.2e rad/s, "
        "acc sigma %.2e m/s^2", len(streams), n, rate, clock_offset, gyro_sigma, acc_sigma,
    )
    return tuple(streams), truth
