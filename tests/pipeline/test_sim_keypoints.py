"""Simulated OpenPose keypoints: exact projection, noise budget, misses, leg swaps, body-fixed offsets."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from pipeline.core.config import KeypointConfig
from pipeline.core.errors import ConfigError
from pipeline.core.records import CameraIntrinsics
from pipeline.simulator.body import look_at_pose
from pipeline.simulator.keypoints import body_frames, simulate_keypoints
from pipeline.core.skeleton import BODY25, BODY25_MIDHIP, MIRROR, forward_kinematics, frames_from_axes
from pipeline.core.skeleton import link_lengths_from_stature

INTRINSICS = CameraIntrinsics(848, 480, 424.0, 424.0, 424.0, 240.0)
POSE = look_at_pose(np.array([0.0, 0.0, 1.0]), yaw_rad=0.0, pitch_deg=5.0)  # looks along world +x
EXACT = KeypointConfig(
    pixel_noise_near_px=0.0, pixel_noise_far_px=0.0, joint_offset_m=0.0, miss_probability=0.0, swap_probability=0.0
)
LENGTHS = link_lengths_from_stature(1.75)


def people_walking(n_frames: int, distance_m: float, speed_m_per_frame: float = 0.0, turn_rad: float = 0.0,
                   lateral_m: float = 0.0) -> np.ndarray:
    """Joints (F, 7, 3) of a standing person at `distance_m` along the camera axis, facing away from the
    camera, moving away by `speed_m_per_frame` and turning about vertical by `turn_rad` in all."""
    hip = 0.05 * 1.75
    down = np.array([0.0, 0.0, -1.0])
    z = np.array([[0, -hip, -0.504], down, down, [0, hip, -0.504], down, down], dtype=float)
    stand = frames_from_axes(z, np.array([0.0, 1.0, 0.0]))
    f = np.arange(n_frames)
    yaw = Rotation.from_rotvec(np.outer(turn_rad * f / max(n_frames - 1, 1), [0, 0, 1])).as_matrix()
    swing = Rotation.from_rotvec(np.stack([0 * f, 0.3 * np.sin(0.2 * f), 0 * f], 1)).as_matrix()
    R = yaw[:, None] @ stand[None].repeat(n_frames, 0)
    R[:, [1, 2]] = yaw[:, None] @ swing[:, None] @ stand[None, [1, 2]]  # the right leg swings
    root = np.stack([distance_m + speed_m_per_frame * f, lateral_m + 0 * f, 1.3 + 0 * f], 1)
    return forward_kinematics(root, R, LENGTHS)


def unpack(sim) -> tuple[np.ndarray, np.ndarray]:
    """(F, 7, 2) pixels (NaN without a person) and (F, 7) confidences from the BODY_25 people."""
    uv, confidence = np.full((sim.n_frames, 7, 2), np.nan), np.zeros((sim.n_frames, 7))
    for f, people in enumerate(sim.people):
        if len(people):
            uv[f], confidence[f] = people[0, list(BODY25), :2], people[0, list(BODY25), 2]
    return uv, confidence


def exact_pixels(joints: np.ndarray) -> np.ndarray:
    return INTRINSICS.project(POSE.to_camera(joints))


def test_noise_free_config_reproduces_exact_projections():
    joints = people_walking(60, 3.0, 0.05, turn_rad=np.pi)
    sim = simulate_keypoints(joints, INTRINSICS, POSE, EXACT, np.random.default_rng(0))
    uv, confidence = unpack(sim)
    assert all(p.shape == (1, 25, 3) for p in sim.people)
    assert np.abs(uv - exact_pixels(joints)).max() < 1e-9
    assert not sim.missed.any() and not sim.swapped.any() and len(sim.swap_episodes) == 0
    assert np.all((confidence >= 0.6) & (confidence <= 0.95))
    body = np.stack([p[0] for p in sim.people])
    assert np.allclose(body[:, BODY25_MIDHIP, :2], 0.5 * (uv[:, 1] + uv[:, 4]))
    assert np.allclose(body[:, BODY25_MIDHIP, 2], 0.5 * (confidence[:, 1] + confidence[:, 4]))
    others = np.setdiff1d(np.arange(25), list(BODY25) + [BODY25_MIDHIP])
    assert np.all(body[:, others] == 0)


@pytest.mark.parametrize(
    "distance_m, far_distance_m, expected_px",
    [(3.0, 1000.0, 2.0), (14.0, 12.0, 5.0)],
    ids=["near", "far"],
)
def test_pixel_noise_std_matches_the_config(distance_m, far_distance_m, expected_px):
    config = dataclasses.replace(EXACT, pixel_noise_near_px=2.0, pixel_noise_far_px=5.0,
                                 far_distance_m=far_distance_m)
    joints = people_walking(500, distance_m)
    sim = simulate_keypoints(joints, INTRINSICS, POSE, config, np.random.default_rng(1))
    uv, _ = unpack(sim)
    assert not sim.missed.any()
    residual = (uv - exact_pixels(joints)).reshape(-1, 2)
    assert np.allclose(residual.std(axis=0) / expected_px, 1, atol=0.1)
    assert np.allclose(sim.pixel_sigma_px, expected_px, rtol=0.01)


def test_pixel_noise_grows_linearly_with_depth_and_confidence_falls():
    config = dataclasses.replace(EXACT, pixel_noise_near_px=2.0, pixel_noise_far_px=5.0, far_distance_m=12.0)
    joints = people_walking(200, 2.5, speed_m_per_frame=0.05)  # 2.5 m -> 12.5 m
    sim = simulate_keypoints(joints, INTRINSICS, POSE, config, np.random.default_rng(2))
    depth = POSE.to_camera(joints)[..., 2].mean(axis=1)
    assert np.allclose(sim.pixel_sigma_px, 2.0 + 3.0 * np.clip(depth / 12.0, 0, 1))
    uv, confidence = unpack(sim)
    error = np.linalg.norm(uv - exact_pixels(joints), axis=-1)
    assert np.all((confidence >= 0.6) & (confidence <= 0.95))
    assert confidence[:20].mean() > confidence[-20:].mean() + 0.1  # farther -> less confident
    same_distance = confidence[:50] - confidence[:50].mean(axis=1, keepdims=True)
    assert np.corrcoef(same_distance.ravel(), error[:50].ravel())[0, 1] < -0.5  # larger error -> less confident


def test_missed_joints_rate_and_encoding():
    config = dataclasses.replace(EXACT, miss_probability=0.1)
    joints = people_walking(2000, 4.0)
    sim = simulate_keypoints(joints, INTRINSICS, POSE, config, np.random.default_rng(3))
    assert abs(sim.missed.mean() - 0.1) < 0.01
    body = np.stack([p[0] for p in sim.people])
    slots = body[:, list(BODY25)]
    assert np.all(slots[sim.missed] == 0)
    assert np.all(slots[~sim.missed][:, 2] > 0)
    hips_missed = sim.missed[:, 1] | sim.missed[:, 4]
    assert np.all(body[hips_missed, BODY25_MIDHIP] == 0) and np.all(body[~hips_missed, BODY25_MIDHIP, 2] > 0)


def test_joints_out_of_view_are_missed_and_an_unseen_person_is_absent():
    behind = people_walking(5, -3.0)
    sim = simulate_keypoints(behind, INTRINSICS, POSE, EXACT, np.random.default_rng(4))
    assert all(p.shape == (0, 25, 3) for p in sim.people) and sim.missed.all()

    edge = people_walking(40, 3.0, lateral_m=-3.0, turn_rad=np.pi / 2)  # at the right edge of the image
    sim = simulate_keypoints(edge, INTRINSICS, POSE, EXACT, np.random.default_rng(4))
    u, v = np.moveaxis(exact_pixels(edge), -1, 0)
    outside = (u < 0) | (u >= 848) | (v < 0) | (v >= 480)
    assert outside.any() and (~outside).any()
    assert np.array_equal(sim.missed, outside)


def test_swap_episodes_exchange_the_legs():
    config = dataclasses.replace(EXACT, swap_probability=0.05, swap_frames_max=4)
    joints = people_walking(1000, 3.0, turn_rad=0.5)
    sim = simulate_keypoints(joints, INTRINSICS, POSE, config, np.random.default_rng(5))
    episodes = sim.swap_episodes
    lengths = episodes[:, 1] - episodes[:, 0]
    assert len(episodes) > 20 and lengths.min() >= 1 and lengths.max() <= 4 and set(lengths) == {1, 2, 3, 4}
    assert np.all(episodes[1:, 0] >= episodes[:-1, 1])  # no overlap
    mask = np.zeros(1000, bool)
    for first, stop in episodes:
        mask[first:stop] = True
    assert np.array_equal(mask, sim.swapped)
    uv, _ = unpack(sim)
    truth = exact_pixels(joints)
    assert np.allclose(uv[sim.swapped], truth[sim.swapped][:, list(MIRROR)])
    assert np.allclose(uv[~sim.swapped], truth[~sim.swapped])
    assert not np.allclose(uv[sim.swapped][:, 1], truth[sim.swapped][:, 1])  # really exchanged


def test_swapped_misses_follow_the_output_slots():
    config = dataclasses.replace(EXACT, swap_probability=0.1, miss_probability=0.2)
    sim = simulate_keypoints(people_walking(300, 3.0), INTRINSICS, POSE, config, np.random.default_rng(6))
    _, confidence = unpack(sim)
    assert sim.swapped.any()
    assert np.array_equal(sim.missed, confidence == 0)


def test_hip_and_knee_offsets_are_fixed_in_the_body_frame():
    config = dataclasses.replace(EXACT, joint_offset_m=0.04)
    joints = people_walking(50, 3.0, 0.03, turn_rad=np.pi)
    sim = simulate_keypoints(joints, INTRINSICS, POSE, config, np.random.default_rng(7))
    offset = sim.joint_offset_body_m
    assert np.all(offset[[0, 3, 6]] == 0) and np.all(np.linalg.norm(offset[[1, 2, 4, 5]], axis=1) > 0)
    B = body_frames(joints)
    assert np.allclose(B[:, :, 2], [0, 0, 1]) and np.allclose(np.linalg.det(B), 1)
    assert np.allclose(B[0, :, 0], [1, 0, 0], atol=1e-9)  # facing away from the camera, along +x
    uv, _ = unpack(sim)
    moving = joints + np.einsum("fab,jb->fja", B, offset)
    assert np.abs(uv - exact_pixels(moving)).max() < 1e-9
    fixed_in_world = joints + offset @ B[0].T
    assert np.abs(uv - exact_pixels(fixed_in_world)).max() > 1.0  # the offset turned with the person

    norms = np.concatenate([
        simulate_keypoints(joints[:1], INTRINSICS, POSE, config, np.random.default_rng(s)).joint_offset_body_m
        for s in range(500)
    ])
    norms = np.linalg.norm(norms, axis=1)
    assert abs(np.sqrt(np.mean(norms[norms > 0] ** 2)) / 0.04 - 1) < 0.05


def test_deterministic_for_a_seed_and_frozen():
    joints = people_walking(100, 5.0, 0.02)
    a = simulate_keypoints(joints, INTRINSICS, POSE, KeypointConfig(), np.random.default_rng(8))
    b = simulate_keypoints(joints, INTRINSICS, POSE, KeypointConfig(), np.random.default_rng(8))
    c = simulate_keypoints(joints, INTRINSICS, POSE, KeypointConfig(), np.random.default_rng(9))
    assert all(np.array_equal(x, y) for x, y in zip(a.people, b.people))
    assert np.array_equal(a.missed, b.missed) and np.array_equal(a.swapped, b.swapped)
    assert not all(np.array_equal(x, y) for x, y in zip(a.people, c.people))
    assert not a.people[0].flags.writeable and not a.missed.flags.writeable


def test_bad_inputs_are_refused():
    joints = people_walking(3, 3.0)
    with pytest.raises(ValueError, match=r"\(F, 7, 3\)"):
        simulate_keypoints(joints[:, :6], INTRINSICS, POSE, EXACT, np.random.default_rng(0))
    with pytest.raises(ConfigError, match="swap_frames_max"):
        simulate_keypoints(joints, INTRINSICS, POSE, dataclasses.replace(EXACT, swap_frames_max=0),
                           np.random.default_rng(0))
    with pytest.raises(ConfigError, match="miss_probability"):
        simulate_keypoints(joints, INTRINSICS, POSE, dataclasses.replace(EXACT, miss_probability=1.5),
                           np.random.default_rng(0))
