"""Replay of a motion CSV: the low-pass before differentiating, fidelity to the given motion, the default camera."""

import logging

import numpy as np
import pytest

from pipeline.core.config import load_config
from pipeline.core.recording import load_recording, read_motion_csv, write_motion_csv
from pipeline.core.records import ACTIVITIES, GRAVITY_M_S2, JointTrack, imu_units_problem
from pipeline.simulator import DENSE_RATE_HZ
from pipeline.simulator.clinical import simulate_motion
from pipeline.simulator.depth_camera import depth_intrinsics
from pipeline.simulator.imu import simulate_imus
from pipeline.simulator.motion import draw_participant
from pipeline.simulator.recorder import simulate_recording
from pipeline.core.signal import lowpass
from pipeline.simulator.replay import WALKWAY_CLEARANCE_M, _in_view, replay_motion

TINY = ["simulator.camera.width_px=106", "simulator.camera.height_px=60",
        "simulator.camera.fx_px=53", "simulator.camera.fy_px=53"]
NOISE_M = 0.03


@pytest.fixture(scope="module")
def config():
    return load_config(None, TINY).simulator


@pytest.fixture(scope="module")
def walk_truth(tmp_path_factory, config):
    """truth/joints.csv of a simulated 10 m walk test."""
    out = tmp_path_factory.mktemp("sim") / "10mwt"
    simulate_recording(out, "10mwt", 2, 0, config)
    return out / "truth" / "joints.csv"


def _noisy(track: JointTrack, sigma_m: float, seed: int = 0) -> JointTrack:
    noise = np.random.default_rng(seed).normal(0.0, sigma_m, track.joints_world_m.shape)
    return JointTrack(track.t_s, track.joints_world_m + noise, track.activity)


def _standing_acc(track: JointTrack, config, lowpass_hz: float):
    """Replayed IMUs of `track`: (median |acc| while standing per sensor, the units check's verdicts)."""
    replay = load_config(None, [*TINY, f"simulator.replay.lowpass_hz={lowpass_hz}"]).simulator.replay
    sim, _ = replay_motion(track, config.camera, "motion.csv", replay=replay)
    streams, _ = simulate_imus(sim.body, config.imu, np.random.default_rng(0))
    step = int(round(DENSE_RATE_HZ / config.imu.rate_hz))
    standing = sim.body.activity[::step] == ACTIVITIES.index("standing")
    medians = [float(np.median(np.linalg.norm(s.acc_m_s2[standing], axis=-1))) for s in streams]
    return medians, [imu_units_problem(s.sensor, s.gyro_rad_s, s.acc_m_s2) for s in streams]


def test_lowpass_keeps_slow_motion_and_its_ends_and_removes_fast_noise():
    rate = 600.0
    t = np.arange(0, 4.0, 1 / rate)
    slow = 0.3 * np.sin(2 * np.pi * 1.0 * t) + 1.3 * t  # a 1 Hz sway on a walk at 1.3 m/s
    fast = 0.01 * np.sin(2 * np.pi * 40.0 * t)
    x = np.stack([slow + fast, slow], -1)
    out = lowpass(x, rate, 6.0)
    assert out.shape == x.shape
    assert np.max(np.abs(out[:, 1] - slow)) < 0.003
    inner = slice(300, -300)  # 40 Hz down by more than 100x; the ends' line fits see a little of it
    assert np.max(np.abs(out[inner, 0] - out[inner, 1])) < 1e-4 and np.max(np.abs(out[:, 0] - slow)) < 0.003
    line = np.stack([2.0 + 1.3 * t, -0.5 * t], -1)  # the padding keeps a straight line exactly, ends included
    np.testing.assert_allclose(lowpass(line, rate, 6.0), line, rtol=0, atol=1e-7)
    np.testing.assert_array_equal(lowpass(x, rate, 0.0), x)  # 0 turns it off


def test_noisy_markerless_motion_replays_with_gravity_when_standing(tmp_path, config, walk_truth):
    """3 cm white noise on every joint: refused without the low-pass, accepted with the default 6 Hz."""
    noisy = _noisy(read_motion_csv(walk_truth), NOISE_M)
    raw, problems = _standing_acc(noisy, config, 0.0)
    assert min(raw) > 100 and all("far from gravity" in p for p in problems)
    filtered, problems = _standing_acc(noisy, config, 6.0)
    assert problems == [None] * 4
    # The noise left below 6 Hz (about 7 mm per axis) still adds several m/s^2 of acceleration noise,
    # which lifts the median magnitude above gravity; clean motion gives gravity itself.
    assert all(GRAVITY_M_S2 - 0.5 < m < 1.35 * GRAVITY_M_S2 for m in filtered), filtered
    clean, _ = _standing_acc(read_motion_csv(walk_truth), config, 6.0)
    assert all(abs(m - GRAVITY_M_S2) < 0.1 for m in clean), clean
    csv = tmp_path / "noisy.csv"
    write_motion_csv(csv, noisy)
    simulate_recording(tmp_path / "replay", "free", 1, 0, config, motion_csv=csv)  # not refused
    assert len(load_recording(tmp_path / "replay").imu) == 4


def test_replayed_truth_stays_within_2cm_rms_of_the_given_motion(config, walk_truth):
    given = read_motion_csv(walk_truth)
    sim, _ = replay_motion(given, config.camera, walk_truth)
    step = int(round(DENSE_RATE_HZ / config.gait.truth_rate_hz))
    replayed = sim.body.joints_world_m[::step]
    n = min(len(replayed), len(given.t_s))
    np.testing.assert_allclose(sim.body.t_s[::step][:n], given.t_s[:n], atol=1e-6)
    rms = np.sqrt(np.mean(np.sum((replayed[:n] - given.joints_world_m[:n]) ** 2, -1), axis=0))
    assert rms.shape == (7,) and np.all(rms < 0.02), rms
    noisy = _noisy(given, NOISE_M)  # the low-pass brings noisy motion closer to the truth than its input
    sim, _ = replay_motion(noisy, config.camera, walk_truth)
    rms_noisy = np.sqrt(np.mean(np.sum((sim.body.joints_world_m[::step][:n] - given.joints_world_m[:n]) ** 2, -1), 0))
    assert np.all(rms_noisy < 0.5 * np.sqrt(3) * NOISE_M), rms_noisy


def _motion(test: str, config, participant: int = 2) -> JointTrack:
    """The simulator's own motion of a clinical test as a 200 Hz motion CSV track."""
    sim = simulate_motion(test, draw_participant(participant, config.gait), config.camera,
                          np.random.default_rng(participant))
    b = sim.body
    return JointTrack(b.t_s[::3], b.joints_world_m[::3], b.activity[::3])


def _away_and_back(track: JointTrack) -> JointTrack:
    """The walk, then the same walk in reverse: out and back to the start."""
    t = np.concatenate([track.t_s, track.t_s[-1] + track.t_s[1:] - track.t_s[0]])
    joints = np.concatenate([track.joints_world_m, track.joints_world_m[::-1][1:]])
    return JointTrack(t, joints, np.concatenate([track.activity, track.activity[::-1][1:]]))


def _check_view(track: JointTrack, camera):
    sim, _ = replay_motion(track, camera, "motion.csv")
    pose, joints = sim.camera_pose, sim.body.joints_world_m
    seen = _in_view(pose, depth_intrinsics(camera), camera, joints.reshape(-1, 3))
    pelvis = 0.5 * (joints[:, 1, :2] + joints[:, 4, :2])
    clearance = float(np.min(np.linalg.norm(pelvis - pose.t_world_camera_m[:2], axis=-1)))
    depth = pose.to_camera(joints.reshape(-1, 3))[:, 2]
    return seen, clearance, depth, pose


@pytest.mark.parametrize("test, twice", [("gait4m", False), ("10mwt", False), ("tug", False),
                                         ("gait4m", True), ("10mwt", True), ("5xsts", False)])
def test_default_camera_sees_the_whole_path_from_outside_the_walkway(config, caplog, test, twice):
    track = _motion(test, config)
    track = _away_and_back(track) if twice else track
    with caplog.at_level(logging.WARNING):
        seen, clearance, depth, pose = _check_view(track, config.camera)
    assert not caplog.records
    assert seen.all() and clearance >= WALKWAY_CLEARANCE_M
    assert 0.5 < depth.min() and depth.max() <= config.camera.fill_falloff_start_m
    if test == "gait4m":  # short enough for the clinical set-up: behind the start, looking along the walk
        assert pose.t_world_camera_m[0] < track.joints_world_m[0, 0, 0] - 1.0
        assert pose.R_world_camera[:, 2] @ np.array([1.0, 0, 0]) > 0.99
    if test == "5xsts":  # in front of the seated person
        pelvis0 = track.joints_world_m[0, [1, 4]].mean(axis=0)
        assert np.linalg.norm((pose.t_world_camera_m - pelvis0)[:2]) == pytest.approx(3.0, abs=0.3)


def test_default_camera_says_why_when_the_path_does_not_fit(config, caplog):
    camera = load_config(None, [*TINY, "simulator.camera.fill_falloff_start_m=4"]).simulator.camera
    with caplog.at_level(logging.WARNING):
        seen, clearance, _, _ = _check_view(_motion("10mwt", config), camera)
    warnings = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert len(warnings) == 1 and "\n" not in warnings[0]
    assert "no camera placement keeps the whole path" in warnings[0] and "within 4.0 m of depth" in warnings[0]
    assert 0.2 < seen.mean() < 1.0 and clearance >= WALKWAY_CLEARANCE_M


def test_out_of_view_rig_loses_the_tug_walker_for_about_5_s(config):
    """configs/rig_tug_out_of_view.yaml: participant 2 walks past the camera, turns out of view, comes back."""
    from pathlib import Path

    from pipeline.simulator.recorder import read_rig

    pose = read_rig(Path(__file__).resolve().parents[2] / "configs" / "rig_tug_out_of_view.yaml")
    sim = simulate_motion("tug", draw_participant(2, config.gait), config.camera, np.random.default_rng(2))
    joints, t = sim.body.joints_world_m[::20], sim.body.t_s[::20]
    intrinsics = depth_intrinsics(config.camera)
    p = pose.to_camera(joints)
    uv = intrinsics.project(np.where(p[..., 2:] > 0.3, p, 1.0))
    seen = ((p[..., 2] > 0.3) & (uv[..., 0] >= 0) & (uv[..., 0] < intrinsics.width_px)
            & (uv[..., 1] >= 0) & (uv[..., 1] < intrinsics.height_px))
    dt = float(t[1] - t[0])
    partly, fully = dt * np.sum(~seen.all(axis=1)), dt * np.sum(~seen.any(axis=1))
    assert 4.0 < partly < 7.0 and 3.0 < fully < 6.0, (partly, fully)
    hidden = t[~seen.all(axis=1)]
    assert np.ptp(hidden) < partly + 1.0  # one stretch, in the walk's middle
    assert seen[:10].all() and seen[-10:].all()  # seated at the start and the end in full view
    pelvis = 0.5 * (joints[:, 1, :2] + joints[:, 4, :2])
    assert np.min(np.linalg.norm(pelvis - pose.t_world_camera_m[:2], axis=-1)) > WALKWAY_CLEARANCE_M
