"""IMU cleaning on simulated IMUs: units, uniform clock and gaps, gyro bias, camera-IMU clock offset."""

from __future__ import annotations

import dataclasses
import logging
from functools import cache

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from perception.imu import (
    check_imu_units,
    check_mapping,
    clean_imu,
    compose,
    estimate_gyro_bias,
    link_angular_speed,
    link_speed_noise,
    mapping_text,
    resample,
)
from pipeline.core.config import ImuStageConfig, SimulatorConfig
from pipeline.core.errors import InputError
from pipeline.core.records import SENSOR_LINK, ImuStream, JointTrack
from pipeline.simulator import DENSE_RATE_HZ
from pipeline.simulator import motion as mo
from pipeline.simulator.body import BodyMotion
from pipeline.simulator.clinical import simulate_motion
from pipeline.simulator.imu import simulate_imus
from pipeline.simulator.motion import draw_participant
from pipeline.core.skeleton import forward_kinematics

SIM = SimulatorConfig()
STAGE = ImuStageConfig()
CAMERA_STEP = int(round(DENSE_RATE_HZ / SIM.camera.rate_hz))
NO_CLOCK_OFFSET = dataclasses.replace(SIM.imu, clock_offset_max_s=0.0)


@cache
def clinical(test: str, participant: int) -> BodyMotion:
    return simulate_motion(test, draw_participant(participant, SIM.gait), SIM.camera,
                           np.random.default_rng(participant)).body


def standing_still(duration_s: float, participant: int = 1) -> BodyMotion:
    """A participant standing (with postural sway) for the whole recording."""
    p = draw_participant(participant, SIM.gait)
    t = np.arange(int(round(duration_s * DENSE_RATE_HZ))) / DENSE_RATE_HZ
    half = 0.5 * p.hip_width_m
    ankles = np.array([[1.0, -half, p.ankle_height_m], [1.0, half, p.ankle_height_m]])
    return mo.assemble_body(p, mo.still(p, t, ankles, 0.0, "standing", np.random.default_rng(participant)))


def swinging(duration_s: float, amplitude_rad: float, frequency_hz: float = 0.5) -> BodyMotion:
    """Standing on the spot, both legs swinging fore and aft (thighs and shanks together)."""
    base = standing_still(1.0)
    t = np.arange(int(round(duration_s * DENSE_RATE_HZ))) / DENSE_RATE_HZ
    root = np.repeat(base.joints_world_m[:1, 0], len(t), axis=0)
    R = np.repeat(base.R_world_link[:1], len(t), axis=0)
    angle = amplitude_rad * np.sin(2 * np.pi * frequency_hz * t)
    swing = Rotation.from_rotvec(np.outer(angle, [0.0, 1.0, 0.0])).as_matrix()
    for link, sign in ((1, 1.0), (2, 1.0), (4, -1.0), (5, -1.0)):
        R[:, link] = (swing if sign > 0 else np.swapaxes(swing, 1, 2)) @ R[:, link]
    joints = forward_kinematics(root, R, base.link_lengths_m)
    return BodyMotion(t, joints, R, joints[:, [3, 6]].copy(), np.zeros(len(t), np.int8),
                      np.ones((len(t), 2), bool), base.link_lengths_m)


def imus(body: BodyMotion, offset_s: float = 0.0, seed: int = 0, **imu_config):
    """Simulated streams with the camera-IMU clock offset set to offset_s, and the truth."""
    config = dataclasses.replace(NO_CLOCK_OFFSET, **imu_config)
    streams, truth = simulate_imus(body, config, np.random.default_rng(seed))
    shifted = tuple(ImuStream(s.sensor, s.t_s - offset_s, s.gyro_rad_s, s.acc_m_s2) for s in streams)
    return shifted, truth


def vision(body: BodyMotion, noise_m: float = 0.0, seed: int = 1) -> JointTrack:
    """Joints at the camera rate, with isotropic Gaussian noise."""
    frames = body.every(CAMERA_STEP)
    noise = np.random.default_rng(seed).normal(0.0, noise_m, frames.joints_world_m.shape)
    return JointTrack(frames.t_s, frames.joints_world_m + noise, frames.activity)


def test_link_angular_speed_of_a_steadily_turning_link():
    t = np.arange(90) / 30.0
    rate = 1.3  # rad/s about world x
    joints = np.zeros((len(t), 7, 3))
    joints[:, 2] = [0.0, 0.0, 0.5]
    joints[:, 3] = joints[:, 2] + 0.4 * np.stack([0 * t, np.sin(rate * t), -np.cos(rate * t)], axis=-1)
    speed = link_angular_speed(t, joints, 2, 0.05)
    np.testing.assert_allclose(speed, rate, rtol=1e-2)  # local linear fits: unbiased up to the ends
    joints[40:50, 3] = np.nan
    gap = link_angular_speed(t, joints, 2, 0.05)
    assert np.isnan(gap[45]) and np.allclose(gap[:38], rate, rtol=1e-2)


def test_walking_gyro_matches_vision_link_speed():
    body = clinical("10mwt", 2)
    streams, _ = imus(body, gyro_noise_density_deg_s_rt_hz=0.0, gyro_bias_deg_h=0.0)
    uniform = resample(streams, STAGE)
    track = vision(body)
    k = uniform.sensors.index("r_shank")
    speed = link_angular_speed(track.t_s, track.joints_world_m, 2, STAGE.smoothing_s)
    gyro = np.interp(track.t_s, uniform.t_s + 0.5 / uniform.rate_hz, np.linalg.norm(uniform.gyro_rad_s[k], axis=1))
    walking = (track.activity == 0) & np.isfinite(speed)
    assert np.corrcoef(speed[walking], gyro[walking])[0, 1] > 0.9


# --------------------------------------------------------------------------------------------------
# units


def test_deg_s_gyro_is_refused():
    streams, _ = imus(clinical("10mwt", 1))
    bad = (streams[0], dataclasses.replace(streams[1], gyro_rad_s=np.rad2deg(streams[1].gyro_rad_s)))
    with pytest.raises(InputError, match="r_shank: gyro magnitude p99 .* looks like deg/s"):
        check_imu_units(bad)


def test_deg_s_gyro_of_slow_motion_is_refused_against_vision():
    body = swinging(12.0, amplitude_rad=0.12)
    streams, _ = imus(body)
    slow = tuple(dataclasses.replace(s, gyro_rad_s=np.rad2deg(s.gyro_rad_s)) for s in streams)
    check_imu_units(slow)  # too slow for the p99 test
    with pytest.raises(InputError, match="looks like deg/s"):
        clean_imu(slow, STAGE, vision(body))
    assert clean_imu(streams, STAGE, vision(body)).offset_estimated  # rad/s: fine


def test_acc_in_g_and_malformed_streams_are_refused():
    streams, _ = imus(clinical("tug", 1))
    in_g = dataclasses.replace(streams[2], acc_m_s2=streams[2].acc_m_s2 / 9.81)
    with pytest.raises(InputError, match="l_thigh: acc magnitude median 1.00 looks like g units"):
        check_imu_units((in_g,))
    backwards = ImuStream("r_thigh", streams[0].t_s[::-1].copy(), streams[0].gyro_rad_s, streams[0].acc_m_s2)
    with pytest.raises(InputError, match="not finite and strictly increasing"):
        check_imu_units((backwards,))
    with pytest.raises(InputError, match="expected \\(N,\\), \\(N, 3\\), \\(N, 3\\)"):
        check_imu_units((ImuStream("r_thigh", streams[0].t_s, streams[0].gyro_rad_s[:, :2], streams[0].acc_m_s2),))
    with pytest.raises(InputError, match="not distinct"):
        check_imu_units((streams[0], streams[0]))


# --------------------------------------------------------------------------------------------------
# uniform clock and gaps


def test_gaps_and_nan_runs_are_kept_as_gaps_and_short_holes_interpolated():
    streams, _ = imus(clinical("tug", 2))
    r_thigh, r_shank, *rest = streams
    dropped = (r_thigh.t_s > 5.0) & (r_thigh.t_s < 5.5)
    r_thigh = ImuStream("r_thigh", r_thigh.t_s[~dropped], r_thigh.gyro_rad_s[~dropped], r_thigh.acc_m_s2[~dropped])
    gyro = r_shank.gyro_rad_s.copy()
    gyro[1200:1224] = np.nan  # 0.2 s of NaN samples
    gyro[2000] = np.nan  # one NaN sample: interpolated
    r_shank = dataclasses.replace(r_shank, gyro_rad_s=gyro)
    uniform = resample((r_thigh, r_shank, *rest), STAGE)
    assert [g.sensor for g in uniform.gaps] == ["r_thigh", "r_shank"]
    thigh_gap, shank_gap = uniform.gaps
    assert thigh_gap.t_start_s <= 5.0 < 5.5 <= thigh_gap.t_stop_s and thigh_gap.duration_s < 0.52
    assert shank_gap.t_start_s == pytest.approx(r_shank.t_s[1199])
    assert shank_gap.t_stop_s == pytest.approx(r_shank.t_s[1224])
    inside = (uniform.t_s > thigh_gap.t_start_s + 1e-6) & (uniform.t_s < thigh_gap.t_stop_s - 1e-6)
    assert not uniform.valid[0, inside].any() and uniform.valid[0, ~inside].all()
    near = np.argmin(np.abs(uniform.t_s - r_shank.t_s[2000]))
    assert uniform.valid[1, near - 2:near + 3].all()
    np.testing.assert_allclose(uniform.t_s[1:] - uniform.t_s[:-1], 1.0 / STAGE.rate_hz, atol=1e-9)

    offset = 0.03
    shifted = tuple(ImuStream(s.sensor, s.t_s - offset, s.gyro_rad_s, s.acc_m_s2) for s in (r_thigh, r_shank))
    clean = clean_imu(shifted, STAGE, prior_offset_s=offset)
    assert clean.gaps[0].t_start_s == pytest.approx(thigh_gap.t_start_s)  # back on camera time


def test_resampling_a_uniform_stream_on_its_own_clock_changes_nothing():
    streams, _ = imus(clinical("5xsts", 1))
    uniform = resample(streams, STAGE)
    assert uniform.gaps == ()
    np.testing.assert_allclose(uniform.t_s, streams[0].t_s, atol=1e-9)
    np.testing.assert_allclose(uniform.gyro_rad_s[0], streams[0].gyro_rad_s, atol=1e-9)
    np.testing.assert_allclose(uniform.acc_m_s2[3], streams[3].acc_m_s2, atol=1e-9)


# --------------------------------------------------------------------------------------------------
# gyro bias


@pytest.mark.parametrize("test, participant", [("5xsts", 1), ("tug", 2), ("10mwt", 3)])
def test_gyro_bias_from_still_periods_within_noise_of_truth(test, participant):
    streams, truth = imus(clinical(test, participant), gyro_bias_deg_h=3600.0)  # ~1 deg/s, a cheap MEMS gyro
    bias = estimate_gyro_bias(resample(streams, STAGE), STAGE)
    assert bias.from_still.all() and np.all(bias.still_s >= 2.0)
    gyro_sigma = (np.deg2rad(SIM.imu.gyro_noise_density_deg_s_rt_hz) * SIM.imu.soft_tissue_factor
                  * np.sqrt(SIM.imu.rate_hz))
    standard_error = gyro_sigma / np.sqrt(bias.still_s * SIM.imu.rate_hz)  # (S,) per axis
    error = bias.bias_rad_s - truth.gyro_bias_mean_rad_s
    assert np.all(np.abs(error) < 4.0 * standard_error[:, None] + 2e-4)
    assert np.all(np.abs(error) < 0.2 * np.abs(truth.gyro_bias_mean_rad_s).max())


def test_no_still_period_leaves_the_bias_unknown_and_flagged():
    streams, _ = imus(swinging(8.0, amplitude_rad=0.4, frequency_hz=0.8), gyro_bias_deg_h=3600.0)
    bias = estimate_gyro_bias(resample(streams, STAGE), STAGE)
    assert not bias.from_still.any()
    np.testing.assert_array_equal(bias.bias_rad_s, 0.0)


# --------------------------------------------------------------------------------------------------
# clock offset


@pytest.mark.parametrize("offset_s", [-0.040, 0.0, 0.035])
@pytest.mark.parametrize("noise_m", [0.0, 0.02])
@pytest.mark.parametrize("test", ["10mwt", "tug"])
def test_clock_offset_recovered_from_vision(test, noise_m, offset_s):
    body = clinical(test, 2)
    streams, _ = imus(body, offset_s)
    clean = clean_imu(streams, STAGE, vision(body, noise_m))
    assert clean.offset_estimated and clean.offset_quality > STAGE.min_quality
    assert clean.clock_offset_s == pytest.approx(offset_s, abs=0.005)
    np.testing.assert_allclose(clean.t_s, resample(streams, STAGE).t_s + clean.clock_offset_s)


def test_simulated_clock_offset_matches_truth_imu_yaml_convention():
    body = clinical("free", 3)
    streams, truth = simulate_imus(body, SIM.imu, np.random.default_rng(7))  # draws its own offset
    assert abs(truth.clock_offset_s) > 0.005
    clean = clean_imu(streams, STAGE, vision(body, 0.02))
    assert clean.clock_offset_s == pytest.approx(truth.clock_offset_s, abs=0.005)


@pytest.mark.parametrize("participant, offset_s", [(1, -0.04), (2, 0.035), (3, 0.0)])
def test_clock_offset_of_a_walk_away_from_the_camera_with_vision_sigmas(participant, offset_s):
    """A 10MWT walking away: vision's noise grows with the square of the distance, as depth's does. Unweighted,
    the far frames drown the correlation and the prior is kept; weighted by vision's sigmas, the first metres
    time it."""
    motion = simulate_motion("10mwt", draw_participant(participant, SIM.gait), SIM.camera,
                             np.random.default_rng(participant))
    frames = motion.body.every(CAMERA_STEP)
    z = motion.camera_pose.to_camera(frames.joints_world_m)[..., 2]
    sigma = 0.01 + 0.0015 * z**2  # per axis: 1.2 cm at 1.2 m, 5 cm at 5 m, 16 cm at 10 m
    noisy = frames.joints_world_m + np.random.default_rng(1).normal(size=z.shape + (3,)) * sigma[..., None]
    track = JointTrack(frames.t_s, noisy, frames.activity)
    streams, _ = imus(motion.body, offset_s)
    plain = clean_imu(streams, STAGE, track)
    assert not plain.offset_estimated and plain.clock_offset_s == 0.0
    weighted = clean_imu(streams, STAGE, track, vision_sigma_m=sigma)
    assert weighted.offset_estimated and weighted.offset_quality > STAGE.min_quality
    assert weighted.clock_offset_s == pytest.approx(offset_s, abs=0.005)
    with pytest.raises(InputError, match="vision joint sigmas \\(10, 7\\)"):
        clean_imu(streams, STAGE, track, vision_sigma_m=sigma[:10])


def test_link_speed_noise_follows_the_joint_sigmas():
    t = np.arange(120) / 30.0
    joints = np.zeros((len(t), 7, 3))
    joints[:, 3] = [0.0, 0.0, -0.4]  # a 0.4 m shank (link 2: knee 2 -> foot 3)
    sigma = np.full((len(t), 7), 0.01)
    sigma[60:] = 0.04
    noise = link_speed_noise(t, joints, sigma, 2, STAGE.smoothing_s)
    assert np.all(np.isfinite(noise)) and noise[90] == pytest.approx(4.0 * noise[30])
    rng = np.random.default_rng(0)  # the prediction matches the spread of link_angular_speed's noise
    speeds = [link_angular_speed(t, joints + rng.normal(size=joints.shape) * sigma[..., None], 2, STAGE.smoothing_s)
              for _ in range(200)]
    # the speed is the norm of a 2-D noise vector: RMS sqrt(2) sigma per component
    assert np.sqrt(np.mean(np.square(speeds), axis=0))[30] == pytest.approx(np.sqrt(2.0) * noise[30], rel=0.15)
    sigma[40, 2] = np.nan  # a seen joint without a sigma: the frames it smooths into weigh nothing
    gap = link_speed_noise(t, joints, sigma, 2, STAGE.smoothing_s)
    assert np.isinf(gap[39]) and np.isinf(gap[35]) and np.isfinite(gap[20])  # (the slope at 40 skips 40)


def test_standing_still_gives_a_flagged_offset_not_a_confident_wrong_one():
    body = standing_still(15.0)
    streams, _ = imus(body, 0.03)
    clean = clean_imu(streams, STAGE, vision(body, 0.02), prior_offset_s=0.0)
    assert not clean.offset_estimated and clean.clock_offset_s == 0.0
    assert clean.offset_quality < STAGE.min_quality
    assert clean.bias_from_still.all()


def test_offset_needs_overlap_with_vision():
    body = clinical("10mwt", 1)
    streams, _ = imus(body, 0.02)
    short = vision(body)
    keep = short.t_s < 2.0  # the first two seconds: standing, then the first step
    start = JointTrack(short.t_s[keep], short.joints_world_m[keep], short.activity[keep])
    clean = clean_imu(streams, STAGE, start)
    assert not clean.offset_estimated and clean.clock_offset_s == 0.0


def test_without_vision_the_prior_offset_is_applied_and_flagged():
    streams, _ = imus(clinical("5xsts", 2), 0.01)
    clean = clean_imu(streams, STAGE, prior_offset_s=0.01)
    assert not clean.offset_estimated and clean.offset_quality == 0.0
    np.testing.assert_allclose(clean.t_s[0], streams[0].t_s[0] + 0.01)
    stream = clean.stream("l_shank")
    np.testing.assert_allclose(stream.gyro_rad_s, streams[3].gyro_rad_s, atol=1e-9)
    np.testing.assert_allclose(clean.gyro_unbiased_rad_s[3], stream.gyro_rad_s - clean.gyro_bias_rad_s[3])


def test_missing_vision_joints_are_tolerated():
    body = clinical("tug", 1)
    streams, _ = imus(body, -0.02)
    track = vision(body, 0.02)
    joints = track.joints_world_m.copy()
    joints[100:160] = np.nan  # a 2 s vision gap
    joints[np.random.default_rng(3).random(len(joints)) < 0.05, 2] = np.nan  # scattered missed knees
    clean = clean_imu(streams, STAGE, JointTrack(track.t_s, joints, track.activity))
    assert clean.offset_estimated
    assert clean.clock_offset_s == pytest.approx(-0.02, abs=0.005)



# --------------------------------------------------------------------------------------------------
# plausible mistakes: swapped labels, another clock, other time units


def relabelled(streams, mapping):
    """The streams with their labels swapped as `mapping` (label -> the name it is given) says."""
    rename = dict(mapping)
    return tuple(ImuStream(rename.get(s.sensor, s.sensor), s.t_s, s.gyro_rad_s, s.acc_m_s2) for s in streams)


SWAPS = {
    "shanks": (("r_shank", "l_shank"), ("l_shank", "r_shank")),
    "thighs": (("r_thigh", "l_thigh"), ("l_thigh", "r_thigh")),
    "legs": (("r_thigh", "l_thigh"), ("l_thigh", "r_thigh"), ("r_shank", "l_shank"), ("l_shank", "r_shank")),
    "right thigh and shank": (("r_thigh", "r_shank"), ("r_shank", "r_thigh")),
}


@pytest.mark.parametrize("swap", SWAPS)
def test_swapped_labels_are_named_and_fixed(swap, caplog):
    body = clinical("10mwt", 2)
    streams, _ = imus(body, -0.03)
    swapped = relabelled(streams, SWAPS[swap])
    track = vision(body, 0.02)
    caplog.set_level(logging.WARNING, logger="perception.imu")
    warned = clean_imu(swapped, STAGE, track)
    lines = [r.getMessage() for r in caplog.records if "look swapped" in r.getMessage()]
    assert len(lines) == 1 and mapping_text(SWAPS[swap]) in lines[0] and "--fix-imu-mapping" in lines[0]
    assert warned.mapping == ()
    np.testing.assert_allclose(warned.stream(swapped[1].sensor).gyro_rad_s, swapped[1].gyro_rad_s, atol=1e-9)
    fixed = clean_imu(swapped, dataclasses.replace(STAGE, fix_mapping=True), track)
    assert fixed.mapping == SWAPS[swap]
    right = clean_imu(streams, STAGE, track)
    for sensor in ("r_thigh", "r_shank", "l_thigh", "l_shank"):
        np.testing.assert_array_equal(fixed.stream(sensor).gyro_rad_s, right.stream(sensor).gyro_rad_s)
        np.testing.assert_array_equal(fixed.gyro_bias_rad_s[fixed.sensors.index(sensor)],
                                      right.gyro_bias_rad_s[right.sensors.index(sensor)])
    assert fixed.offset_estimated and fixed.clock_offset_s == pytest.approx(right.clock_offset_s, abs=1e-12)
    assert fixed.clock_offset_s == pytest.approx(-0.03, abs=0.005)


@pytest.mark.parametrize("test, participant", [("10mwt", 1), ("tug", 2), ("5xsts", 1), ("free", 3)])
def test_correct_labels_are_not_flagged(test, participant, caplog):
    body = clinical(test, participant)
    streams, _ = imus(body, 0.02)
    caplog.set_level(logging.WARNING, logger="perception.imu")
    clean = clean_imu(streams, dataclasses.replace(STAGE, fix_mapping=True), vision(body, 0.02))
    assert not any("look swapped" in r.getMessage() for r in caplog.records)
    assert clean.mapping == ()


def test_standing_still_is_not_flagged():
    body = standing_still(15.0)
    streams, _ = imus(body)
    imu = resample(relabelled(streams, SWAPS["shanks"]), STAGE)
    check = check_mapping(imu, estimate_gyro_bias(imu, STAGE), vision(body, 0.02), SENSOR_LINK, STAGE)
    assert not check.suggested


def test_a_configured_mapping_relabels_before_everything(caplog):
    body = clinical("tug", 1)
    streams, _ = imus(body, 0.01)
    caplog.set_level(logging.WARNING, logger="perception.imu")
    clean = clean_imu(relabelled(streams, SWAPS["legs"]), dataclasses.replace(STAGE, mapping=SWAPS["legs"]),
                      vision(body, 0.02))
    assert clean.mapping == SWAPS["legs"] and clean.offset_estimated
    assert not any("look swapped" in r.getMessage() for r in caplog.records)
    right = clean_imu(streams, STAGE, vision(body, 0.02))
    for sensor in ("r_thigh", "r_shank", "l_thigh", "l_shank"):
        np.testing.assert_array_equal(clean.stream(sensor).acc_m_s2, right.stream(sensor).acc_m_s2)
    with pytest.raises(InputError, match="relabels l_shank, which the recording does not have"):
        clean_imu(streams[:2], dataclasses.replace(STAGE, mapping=SWAPS["shanks"]), vision(body))


def test_compose_mappings():
    assert compose(SWAPS["shanks"], SWAPS["shanks"]) == ()
    assert compose(SWAPS["shanks"], SWAPS["thighs"]) == SWAPS["shanks"] + SWAPS["thighs"]
    assert dict(compose(SWAPS["right thigh and shank"], SWAPS["shanks"])) == {
        "r_thigh": "l_shank", "r_shank": "r_thigh", "l_shank": "r_shank"}


@pytest.mark.parametrize("factor, unit", [(1e3, "milliseconds"), (1e6, "microseconds"), (1e9, "nanoseconds")])
def test_sample_times_in_other_units_are_converted_with_one_warning(factor, unit, caplog):
    body = clinical("10mwt", 2)
    streams, _ = imus(body, 0.02)
    scaled = tuple(ImuStream(s.sensor, s.t_s * factor, s.gyro_rad_s, s.acc_m_s2) for s in streams)
    caplog.set_level(logging.WARNING)
    clean = clean_imu(scaled, STAGE, vision(body, 0.02))
    assert clean.time_factor == factor and clean.offset_estimated
    assert clean.clock_offset_s == pytest.approx(0.02, abs=0.005)
    assert len(caplog.records) == 1 and unit in caplog.records[0].getMessage()


@pytest.mark.parametrize("clock_s", [100.0, 1.7e9, -35.0])
def test_an_imu_on_another_clock_is_aligned_on_the_motion(clock_s, caplog):
    body = clinical("10mwt", 1)
    streams, _ = imus(body, 0.02)
    other = tuple(ImuStream(s.sensor, s.t_s + clock_s, s.gyro_rad_s, s.acc_m_s2) for s in streams)
    caplog.set_level(logging.WARNING)
    clean = clean_imu(other, STAGE, vision(body, 0.02))
    assert clean.offset_estimated
    assert clean.clock_offset_s == pytest.approx(0.02 - clock_s, abs=1.0 / 30)  # within a camera frame
    assert clean.clock_offset_s == pytest.approx(0.02 - clock_s, abs=0.005)
    assert len(caplog.records) == 1 and "aligned on the motion" in caplog.records[0].getMessage()
    assert ("Unix epoch" in caplog.records[0].getMessage()) == (clock_s > 1e8)


def test_an_imu_on_another_clock_that_the_motion_cannot_align_is_refused():
    body = standing_still(15.0)
    streams, _ = imus(body)
    other = tuple(ImuStream(s.sensor, s.t_s + 1.7e9, s.gyro_rad_s, s.acc_m_s2) for s in streams)
    with pytest.raises(InputError, match=r"Unix epoch\), and the motion does not align them .*imu_clock_offset_s"):
        clean_imu(other, STAGE, vision(body, 0.02))


def test_many_gaps_give_one_warning_per_sensor(caplog):
    streams, _ = imus(clinical("5xsts", 1))
    s = streams[0]
    keep = np.ones(len(s.t_s), bool)
    keep[100:-100:20] = False  # a dropped sample every 20
    keep[500:560] = False
    holed = (ImuStream(s.sensor, s.t_s[keep], s.gyro_rad_s[keep], s.acc_m_s2[keep]), *streams[1:])
    caplog.set_level(logging.WARNING)
    uniform = resample(holed, dataclasses.replace(STAGE, max_gap_s=0.01))
    assert len(uniform.gaps) > 50
    assert len(caplog.records) == 1
    assert f"{len(uniform.gaps)} gaps" in caplog.records[0].getMessage() and "the longest 0.5" in caplog.records[0].getMessage()


def test_a_repetitive_motion_on_another_clock_is_refused_not_aligned_a_period_off():
    body = swinging(20.0, 0.4)  # the legs swing at 0.5 Hz all along: every 2 s looks the same
    streams, _ = imus(body, 0.02)
    other = tuple(ImuStream(s.sensor, s.t_s + 100.0, s.gyro_rad_s, s.acc_m_s2) for s in streams)
    with pytest.raises(InputError, match=r"another clock\), and the motion does not align them \(ambiguous"):
        clean_imu(other, STAGE, vision(body, 0.01))
