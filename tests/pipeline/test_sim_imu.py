"""Simulated IMUs against analytic motion: exact gyro integration, specific force, noise budgets, clock."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from pipeline.core import records
from pipeline.core.config import ImuConfig
from pipeline.core.errors import ConfigError
from pipeline.simulator import DENSE_RATE_HZ
from pipeline.simulator.body import BodyMotion
from pipeline.simulator.imu import GRAVITY_M_S2, ImuTruth, simulate_imus
from pipeline.core.skeleton import LINKS, forward_kinematics, frames_from_axes, link_lengths_from_stature

LENGTHS = link_lengths_from_stature(1.75)
QUIET = ImuConfig(
    gyro_noise_density_deg_s_rt_hz=0.0, gyro_bias_deg_h=0.0, gyro_bias_walk_deg_s_rt_s=0.0,
    acc_noise_density_ug_rt_hz=0.0, acc_bias_m_s2=0.0,
)
"""Noise- and bias-free, but with misalignment, surface offset and clock offset."""


def standing_rotations() -> np.ndarray:
    """(6, 3, 3) link frames of an upright stance: pelvis links down and out, legs straight down."""
    hip = 0.5 * 0.1 * 1.75
    down = np.array([0.0, 0.0, -1.0])
    z = np.array([[0, -hip, -0.288 * 1.75], down, down, [0, hip, -0.288 * 1.75], down, down], dtype=float)
    return frames_from_axes(z, np.array([0.0, 1.0, 0.0]))


def make_motion(duration_s: float, rotvec_fn=None, root_fn=None) -> BodyMotion:
    """Dense 600 Hz motion: link frames Exp(rotvec_fn(t)[link]) R_stand (world-side), root root_fn(t)."""
    t = np.arange(int(round(duration_s * DENSE_RATE_HZ)) + 1) / DENSE_RATE_HZ
    R = np.broadcast_to(standing_rotations(), (len(t), 6, 3, 3)).copy()
    if rotvec_fn is not None:
        R = Rotation.from_rotvec(rotvec_fn(t).reshape(-1, 3)).as_matrix().reshape(len(t), 6, 3, 3) @ R
    root = np.tile([0.0, 0.0, 1.3], (len(t), 1)) if root_fn is None else root_fn(t)
    joints = forward_kinematics(root, R, LENGTHS)
    return BodyMotion(
        t_s=t, joints_world_m=joints, R_world_link=R, toes_world_m=joints[:, [3, 6]].copy(),
        activity=np.zeros(len(t), np.int8), contact=np.ones((len(t), 2), bool), link_lengths_m=LENGTHS,
    )


def swinging(t: np.ndarray) -> np.ndarray:
    """(T, 6, 3) rotation vectors with varying axes (not a fixed-axis rotation)."""
    k = np.arange(6)[None, :, None]
    freq = np.array([0.7, 1.1, 1.6])[None, None, :]
    return 0.6 * np.sin(2 * np.pi * freq * (1 + 0.1 * k) * t[:, None, None] + k + np.arange(3))


def integrate(R0: np.ndarray, gyro: np.ndarray, dt: float) -> np.ndarray:
    """R_{i+1} = R_i Exp(w_i dt): (3, 3), (N, 3) -> (N + 1, 3, 3)."""
    steps = Rotation.from_rotvec(gyro * dt).as_matrix()
    out = [R0]
    for step in steps:
        out.append(out[-1] @ step)
    return np.array(out)


def true_sensor_rotations(motion: BodyMotion, truth: ImuTruth, k: int, step: int = 5) -> np.ndarray:
    return motion.R_world_link[::step, truth.links[k]] @ truth.R_link_sensor[k]


def test_noise_free_gyro_integrates_to_the_true_rotation():
    motion = make_motion(2.0, swinging)
    streams, truth = simulate_imus(motion, QUIET, np.random.default_rng(1))
    assert [s.sensor for s in streams] == list(records.IMU_SENSORS)
    for k, stream in enumerate(streams):
        R_true = true_sensor_rotations(motion, truth, k)
        R_int = integrate(R_true[0], stream.gyro_rad_s[:-1], 1 / 120)
        assert np.abs(R_int - R_true).max() < 1e-9


def test_gyro_matches_analytic_fixed_axis_rate():
    axis = np.array([0.0, 1.0, 0.0])
    amp, omega = 0.5, 2 * np.pi * 0.9

    def theta(t):
        return amp * np.sin(omega * t)

    motion = make_motion(1.0, lambda t: np.broadcast_to(theta(t)[:, None, None] * axis, (len(t), 6, 3)))
    config = dataclasses.replace(QUIET, misalignment_max_deg=0.0)
    streams, truth = simulate_imus(motion, config, np.random.default_rng(2))
    assert np.allclose(truth.R_link_sensor, np.eye(3))
    t = motion.t_s[::5]
    mean_rate = np.diff(theta(t)) / np.diff(t)  # the exact mean rate over each interval
    for k, stream in enumerate(streams):
        R_stand = standing_rotations()[truth.links[k]]
        expected = mean_rate[:, None] * (R_stand.T @ axis)
        assert np.allclose(stream.gyro_rad_s[:-1], expected, atol=1e-10)
        midpoint_rate = amp * omega * np.cos(omega * (t[:-1] + 1 / 240))
        assert np.allclose(stream.gyro_rad_s[:-1], midpoint_rate[:, None] * (R_stand.T @ axis), atol=2e-3)


def test_noisy_gyro_orientation_error_follows_the_angle_random_walk():
    config = dataclasses.replace(QUIET, gyro_noise_density_deg_s_rt_hz=0.01, soft_tissue_factor=5.0)
    motion = make_motion(30.0, swinging)
    streams, truth = simulate_imus(motion, config, np.random.default_rng(3))
    sigma_1s = np.deg2rad(0.01 * 5.0) * np.sqrt(1.0)  # density * sqrt(T)
    errors = []
    for k, stream in enumerate(streams):
        R_true = true_sensor_rotations(motion, truth, k)
        for start in range(0, 29 * 120 + 1, 120):
            R_int = integrate(R_true[start], stream.gyro_rad_s[start : start + 120], 1 / 120)[-1]
            errors.append(Rotation.from_matrix(R_true[start + 120].T @ R_int).as_rotvec())
    errors = np.array(errors)  # (120, 3)
    assert abs(errors.std() / sigma_1s - 1) < 0.1
    assert np.abs(errors).max() < 4 * sigma_1s
    assert np.linalg.norm(errors, axis=1).max() < 3 * np.sqrt(3) * sigma_1s


def test_noise_std_matches_the_densities():
    config = ImuConfig(gyro_bias_deg_h=0.0, gyro_bias_walk_deg_s_rt_s=0.0, acc_bias_m_s2=0.0)
    motion = make_motion(20.0, swinging)
    noisy, _ = simulate_imus(motion, config, np.random.default_rng(4))
    clean, _ = simulate_imus(motion, QUIET, np.random.default_rng(4))  # same draws, zero magnitudes
    gyro_sigma = np.deg2rad(config.gyro_noise_density_deg_s_rt_hz) * config.soft_tissue_factor * np.sqrt(120)
    acc_sigma = config.acc_noise_density_ug_rt_hz * 9.81e-6 * config.soft_tissue_factor * np.sqrt(120)
    for a, b in zip(noisy, clean):
        assert np.allclose((a.gyro_rad_s - b.gyro_rad_s).std(axis=0) / gyro_sigma, 1, atol=0.1)
        assert np.allclose((a.acc_m_s2 - b.acc_m_s2).std(axis=0) / acc_sigma, 1, atol=0.1)
        assert np.abs((a.gyro_rad_s - b.gyro_rad_s).mean(axis=0)).max() < 4 * gyro_sigma / np.sqrt(2400)


def test_biases_are_constant_or_walk_as_configured():
    motion = make_motion(20.0, swinging)
    clean, _ = simulate_imus(motion, QUIET, np.random.default_rng(5))
    constant = dataclasses.replace(QUIET, gyro_bias_deg_h=10.0, acc_bias_m_s2=0.02)
    streams, truth = simulate_imus(motion, constant, np.random.default_rng(5))
    for k, (a, b) in enumerate(zip(streams, clean)):
        assert np.allclose(a.gyro_rad_s - b.gyro_rad_s, truth.gyro_bias_rad_s[k], atol=1e-12)
        assert np.allclose(a.acc_m_s2 - b.acc_m_s2, truth.acc_bias_m_s2[k], atol=1e-12)
    assert np.allclose(truth.gyro_bias_mean_rad_s, truth.gyro_bias_rad_s)
    assert np.abs(truth.gyro_bias_rad_s).max() < 4 * np.deg2rad(10.0) / 3600
    assert np.abs(truth.acc_bias_m_s2).max() < 4 * 0.02

    walking = dataclasses.replace(QUIET, gyro_bias_deg_h=10.0, gyro_bias_walk_deg_s_rt_s=0.01)
    streams, truth = simulate_imus(motion, walking, np.random.default_rng(5))
    step_sigma = np.deg2rad(0.01) * np.sqrt(1 / 120)
    for k, (a, b) in enumerate(zip(streams, clean)):
        bias = a.gyro_rad_s - b.gyro_rad_s
        assert np.allclose(bias[0], truth.gyro_bias_rad_s[k], atol=1e-12)
        assert np.allclose(bias.mean(axis=0), truth.gyro_bias_mean_rad_s[k], atol=1e-12)
        increments = np.diff(bias[:-1], axis=0)  # the last sample repeats the previous rate
        assert np.allclose(increments.std(axis=0) / step_sigma, 1, atol=0.1)


def test_accelerometer_reads_gravity_up_at_rest():
    motion = make_motion(1.0)
    streams, truth = simulate_imus(motion, QUIET, np.random.default_rng(6))
    for k, stream in enumerate(streams):
        R_ws = true_sensor_rotations(motion, truth, k)
        assert np.allclose(np.einsum("nij,nj->ni", R_ws, stream.acc_m_s2), [0, 0, GRAVITY_M_S2], atol=1e-9)
        up_in_sensor = R_ws[:, 2, :]  # world z in sensor coordinates
        assert np.allclose(np.sum(stream.acc_m_s2 * up_in_sensor, axis=1), GRAVITY_M_S2, atol=1e-9)
        assert np.allclose(np.linalg.norm(stream.acc_m_s2, axis=1), GRAVITY_M_S2, atol=1e-9)
    aligned_config = dataclasses.replace(QUIET, misalignment_max_deg=0.0)
    aligned, _ = simulate_imus(motion, aligned_config, np.random.default_rng(6))
    for stream in aligned:  # legs hang straight down: link (and sensor) z points down
        assert np.allclose(stream.acc_m_s2, [0, 0, -GRAVITY_M_S2], atol=1e-9)


def test_accelerometer_matches_an_analytic_translation():
    amp, omega, speed, acc_z = 0.3, 2 * np.pi * 0.8, 1.2, 0.04

    def root(t):
        return np.stack([amp * np.sin(omega * t), speed * t, 1.3 + 0.5 * acc_z * t**2], axis=1)

    motion = make_motion(2.0, root_fn=root)
    streams, truth = simulate_imus(motion, QUIET, np.random.default_rng(7))
    t = motion.t_s[::5]
    p_ddot = np.stack([-amp * omega**2 * np.sin(omega * t), 0 * t, acc_z + 0 * t], axis=1)
    for k, stream in enumerate(streams):
        R_ws = true_sensor_rotations(motion, truth, k)
        expected = np.einsum("nji,nj->ni", R_ws, p_ddot + [0, 0, GRAVITY_M_S2])
        assert np.abs(stream.acc_m_s2 - expected).max() < 2e-4


def test_accelerometer_sees_the_lever_arm_of_a_rotating_leg():
    """The whole body turns about world y through the fixed root by theta(t); a sensor at p_link_sensor
    then has p_ddot = (theta'' [a]x + theta'^2 [a]x^2) (p - root)."""
    amp, omega, axis = 0.4, 2 * np.pi * 1.0, np.array([0.0, 1.0, 0.0])

    def rotvecs(t):
        return np.broadcast_to(amp * np.sin(omega * t)[:, None, None] * axis, (len(t), 6, 3))

    motion = make_motion(2.0, rotvecs)
    streams, truth = simulate_imus(motion, QUIET, np.random.default_rng(8))
    t = motion.t_s[::5]
    th_d, th_dd = amp * omega * np.cos(omega * t), -amp * omega**2 * np.sin(omega * t)
    A = np.array([[0, 0, 1], [0, 0, 0], [-1, 0, 0]], dtype=float)  # [axis]x
    for k, stream in enumerate(streams):
        link = truth.links[k]
        R_wl = motion.R_world_link[::5, link]
        # All links share the rotation about the fixed root, so the body turns rigidly about it.
        p = motion.joints_world_m[::5, LINKS[link][0]] + np.einsum("nij,j->ni", R_wl, truth.p_link_sensor_m[k])
        lever = p - motion.joints_world_m[::5, 0]
        p_ddot = np.einsum("n,ij,nj->ni", th_dd, A, lever) + np.einsum("n,ij,nj->ni", th_d**2, A @ A, lever)
        R_ws = R_wl @ truth.R_link_sensor[k]
        expected = np.einsum("nji,nj->ni", R_ws, p_ddot + [0, 0, GRAVITY_M_S2])
        assert np.abs(stream.acc_m_s2 - expected).max() < 5e-4


def test_sensor_sits_mid_link_on_the_outside_of_the_leg():
    config = dataclasses.replace(QUIET, surface_offset_m=0.05)
    _, truth = simulate_imus(make_motion(0.1), config, np.random.default_rng(9))
    for k, sensor in enumerate(truth.sensors):
        side = -1 if sensor.startswith("r_") else 1  # link x points from the right hip to the left
        assert np.allclose(truth.p_link_sensor_m[k], [side * 0.05, 0, LENGTHS[truth.links[k]] / 2])


def test_misalignment_is_bounded_and_spread():
    config = dataclasses.replace(QUIET, misalignment_max_deg=15.0)
    motion = make_motion(0.1)
    angles = np.concatenate(
        [simulate_imus(motion, config, np.random.default_rng(seed))[1].misalignment_rad for seed in range(50)]
    )
    assert np.rad2deg(angles).max() <= 15.0 + 1e-9
    assert np.rad2deg(angles).max() > 13.0 and np.rad2deg(angles).min() < 2.0
    assert abs(np.rad2deg(angles).mean() - 7.5) < 1.0


def test_clock_offset_sign_and_bounds():
    motion = make_motion(1.0, swinging)
    config = dataclasses.replace(QUIET, clock_offset_max_s=0.05)
    offsets = []
    for seed in range(20):
        streams, truth = simulate_imus(motion, config, np.random.default_rng(seed))
        for stream in streams:
            # t_camera = t_imu + offset (RecordingMeta.imu_clock_offset_s)
            assert np.allclose(stream.t_s + truth.clock_offset_s, motion.t_s[::5], atol=1e-12)
            assert np.allclose(np.diff(stream.t_s), 1 / 120)
        offsets.append(truth.clock_offset_s)
    assert max(np.abs(offsets)) <= 0.05 and min(offsets) < 0 < max(offsets)


def test_rate_must_divide_the_dense_clock():
    motion = make_motion(0.5)
    with pytest.raises(ConfigError, match="does not divide"):
        simulate_imus(motion, dataclasses.replace(QUIET, rate_hz=110.0), np.random.default_rng(0))
    streams, _ = simulate_imus(motion, dataclasses.replace(QUIET, rate_hz=200.0), np.random.default_rng(0))
    assert np.allclose(np.diff(streams[0].t_s), 1 / 200) and len(streams[0].t_s) == 101


def test_deterministic_for_a_seed_and_frozen():
    motion = make_motion(2.0, swinging)
    a, ta = simulate_imus(motion, ImuConfig(), np.random.default_rng(11))
    b, tb = simulate_imus(motion, ImuConfig(), np.random.default_rng(11))
    c, _ = simulate_imus(motion, ImuConfig(), np.random.default_rng(12))
    for x, y, z in zip(a, b, c):
        assert np.array_equal(x.gyro_rad_s, y.gyro_rad_s) and np.array_equal(x.acc_m_s2, y.acc_m_s2)
        assert not np.array_equal(x.gyro_rad_s, z.gyro_rad_s)
        assert not x.gyro_rad_s.flags.writeable
    assert ta.to_yaml_text() == tb.to_yaml_text()


def test_subset_of_sensors_and_truth_yaml_round_trip():
    motion = make_motion(0.5, swinging)
    streams, truth = simulate_imus(motion, ImuConfig(), np.random.default_rng(13), ("l_shank", "r_thigh"))
    assert [s.sensor for s in streams] == ["l_shank", "r_thigh"] and truth.links == (5, 1)
    back = ImuTruth.from_yaml_text(truth.to_yaml_text())
    assert back.sensors == truth.sensors and back.links == truth.links
    assert back.clock_offset_s == truth.clock_offset_s
    for name in ("R_link_sensor", "p_link_sensor_m", "gyro_bias_rad_s", "gyro_bias_mean_rad_s", "acc_bias_m_s2"):
        assert np.array_equal(getattr(back, name), getattr(truth, name))
    placements = truth.placements()
    assert placements[0].sensor == "l_shank"
    assert np.array_equal(placements[0].R_link_sensor, truth.R_link_sensor[0])
    assert truth.placements(with_rotation=False)[1].R_link_sensor is None
    with pytest.raises(ConfigError, match="unknown IMU sensor"):
        simulate_imus(make_motion(0.5), ImuConfig(), np.random.default_rng(0), ("pelvis",))
