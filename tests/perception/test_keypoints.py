"""Keypoint ingest on simulated OpenPose output: person tracking, pixel sigma, leg swap repair, gaps."""

from __future__ import annotations

import dataclasses
import itertools
from functools import cache

import numpy as np
import pytest

from perception.keypoints import (LEGS, _viterbi, local_quadratic, pixel_sigma, second_difference_weights,
                                  swap_posterior, track_keypoints, track_single)
from pipeline.core.config import KeypointStageConfig, SimulatorConfig
from pipeline.core.errors import InputError
from pipeline.core.records import Keypoints2D
from pipeline.simulator import DENSE_RATE_HZ
from pipeline.simulator.body import look_at_pose
from pipeline.simulator.clinical import simulate_motion
from pipeline.simulator.depth_camera import depth_intrinsics
from pipeline.simulator.keypoints import simulate_keypoints
from pipeline.simulator.motion import draw_participant
from pipeline.core.skeleton import BODY25, COCO18, MIRROR

SIM = SimulatorConfig()
STAGE = KeypointStageConfig()
SIDE_CAMERA = look_at_pose(np.array([7.5, -4.5, 1.0]), yaw_rad=np.pi / 2, pitch_deg=0.0)
"""Beside the 10MWT walkway, looking across it: the legs cross in the image at every step."""


@cache
def frames_of(test: str, participant: int) -> tuple:
    """Camera-rate joints (F, 7, 3), times (F,) and the camera pose of a simulated test."""
    motion = simulate_motion(test, draw_participant(participant, SIM.gait), SIM.camera,
                             np.random.default_rng(participant))
    frames = motion.body.every(int(round(DENSE_RATE_HZ / SIM.camera.rate_hz)))
    return frames.joints_world_m, frames.t_s, motion.camera_pose


def detections(test: str, participant: int, seed: int = 0, side: bool = False, **keypoint_config):
    """Simulated detector output with the given keypoint config fields, and the frame times."""
    joints, t_s, pose = frames_of(test, participant)
    config = dataclasses.replace(SIM.keypoints, **keypoint_config)
    sim = simulate_keypoints(joints, depth_intrinsics(SIM.camera), SIDE_CAMERA if side else pose, config,
                             np.random.default_rng(seed))
    return sim, t_s


def as_coco(people: np.ndarray) -> np.ndarray:
    """BODY_25 people (P, 25, 3) -> COCO-18 (P, 18, 3) holding the same 7 joints (the rest zero)."""
    coco = np.zeros((len(people), 18, 3))
    coco[:, list(COCO18)] = people[:, list(BODY25)]
    return coco


def test_pixel_sigma_is_monotone_clipped_and_nan_where_missed():
    confidence = np.array([0.0, 0.01, 0.2, 0.5, 0.9, 1.0])
    sigma = pixel_sigma(confidence, STAGE)
    assert np.isnan(sigma[0])
    assert np.all(np.diff(sigma[1:]) <= 0)
    assert sigma[1] == STAGE.sigma_max_px and sigma[-1] == STAGE.sigma_min_px
    assert sigma[3] == pytest.approx(STAGE.sigma_min_px / 0.5)


def test_clean_detections_pass_through_unchanged():
    sim, t_s = detections("tug", 1, swap_probability=0.0)
    track = track_keypoints(t_s, sim.people, STAGE)
    reported = np.stack([p[0, list(BODY25)] if len(p) else np.full((7, 3), [np.nan, np.nan, 0.0])
                         for p in sim.people])
    reported[reported[..., 2] == 0, :2] = np.nan
    np.testing.assert_array_equal(track.uv_px, reported[..., :2])
    np.testing.assert_array_equal(track.confidence, reported[..., 2])
    assert not track.repaired.any()
    np.testing.assert_array_equal(np.isnan(track.sigma_px), track.confidence == 0)


def test_swap_repair_fixes_injected_swaps_with_few_false_repairs():
    clean, t_s = detections("tug", 2, swap_probability=0.0)
    sim, _ = detections("tug", 2, swap_probability=0.02)  # same seed: the same noise, plus swaps
    track = track_keypoints(t_s, sim.people, STAGE)
    swapped = sim.swapped & (~sim.missed[:, LEGS]).any(axis=1)
    assert swapped.sum() >= 20
    assert (track.repaired & swapped).sum() >= 0.95 * swapped.sum()
    # The TUG is filmed from the side, where the legs genuinely cross in the image (0 of 552 frames are
    # repaired wrongly; 9 before the context weighed neighbours by the posterior of their labels).
    assert (track.repaired & ~swapped).sum() <= 0.01 * (~swapped).sum()
    reference = track_keypoints(t_s, clean.people, STAGE)
    fixed = track.repaired & swapped
    np.testing.assert_array_equal(track.uv_px[fixed], reference.uv_px[fixed])


def test_swap_repair_with_dropped_frames():
    """20% of a side-view TUG's frames dropped: the smoothness and the context count frame periods, not
    frames. Taking the frames left as consecutive (the times lost) repairs fewer swaps and marks
    genuine leg crossings as swaps."""
    sim, t_s = detections("tug", 2, swap_probability=0.02)
    keep = np.union1d(np.random.default_rng(5).choice(len(t_s), int(0.8 * len(t_s)), replace=False), [0, len(t_s) - 1])
    people = [sim.people[i] for i in keep]
    swapped = (sim.swapped & (~sim.missed[:, LEGS]).any(axis=1))[keep]
    track = track_keypoints(t_s[keep], people, STAGE)
    assert swapped.sum() >= 20
    assert (track.repaired & swapped).sum() >= 0.95 * swapped.sum()
    assert (track.repaired & ~swapped).sum() <= 0.005 * (~swapped).sum()  # 0 of 442
    as_if_consecutive = track_keypoints(np.arange(len(keep)) / 30.0, people, STAGE)  # 30 of 32, 7 false
    assert (as_if_consecutive.repaired & ~swapped).sum() > (track.repaired & ~swapped).sum()
    assert (as_if_consecutive.repaired & swapped).sum() < (track.repaired & swapped).sum()


def test_second_differences_and_the_local_fit_count_frame_periods():
    """Frames at periods 0, 1, 3, 4, 5, 8, ...: a quadratic in time has the same weighted second
    difference (its second derivative) at every triple, and the leave-out local quadratic predicts it
    exactly; on the frame index (the dropped frames ignored) it does not."""
    steps = np.array([1, 2, 1, 1, 3, 1, 1, 2, 1, 1, 1, 2, 1, 1, 1, 1, 3, 1, 1, 1])
    position = np.concatenate([[0], np.cumsum(steps)]).astype(float)
    y = 0.3 * position**2 - 2.0 * position + 1.0
    a, c = second_difference_weights(steps)
    np.testing.assert_allclose(a * y[:-2] - (a + c) * y[1:-1] + c * y[2:], 0.6, rtol=1e-12)
    np.testing.assert_array_equal(second_difference_weights(np.ones(5, int)), np.ones((2, 4)))
    weight = np.ones((len(y), 1))
    predicted, variance = local_quadratic(y[:, None, None], weight, 6, 1, steps)
    inner = slice(3, -3)  # enough frames on both sides
    np.testing.assert_allclose(predicted[inner, 0, 0], y[inner], rtol=1e-9, atol=1e-9)
    assert np.all(variance[inner] > 0) and np.all(np.isfinite(variance[inner]))
    by_index, _ = local_quadratic(y[:, None, None], weight, 6, 1)
    assert np.nanmax(np.abs(by_index[inner, 0, 0] - y[inner])) > 0.1
    regular = np.ones(len(y) - 1, int)  # all frames there: the same numbers as without steps
    np.testing.assert_array_equal(local_quadratic(y[:, None, None], weight, 6, 1, regular)[0], by_index)


@pytest.mark.parametrize("test", ["10mwt", "5xsts"])
def test_isolated_swaps_and_episodes_of_up_to_four_frames(test):
    sim, t_s = detections(test, 3, seed=5, swap_probability=0.03, swap_frames_max=4)
    track = track_keypoints(t_s, sim.people, STAGE)
    lengths = sim.swap_episodes[:, 1] - sim.swap_episodes[:, 0]
    assert set(lengths.tolist()) >= {1, 4}
    joints, _, pose = frames_of(test, 3)
    distance = pose.to_camera(joints)[:, 0, 2]
    near, far = distance < 5.0, distance >= 11.0
    swapped = sim.swapped & (~sim.missed[:, LEGS]).any(axis=1)
    assert (track.repaired & swapped & near).sum() >= 0.95 * (swapped & near).sum()
    assert (track.repaired & ~swapped).sum() <= 0.01 * (~swapped).sum()
    # Past 11 m the legs lie about the pixel noise apart: some repairs there are wrong, but fewer frames
    # are left wrong than were.
    if test == "10mwt":
        assert (swapped & far).sum() >= 10
        assert ((track.repaired ^ swapped) & far).sum() < (swapped & far).sum()


@pytest.mark.parametrize("participant", [1, 2, 3])
def test_noise_beyond_the_sigma_is_not_taken_for_swaps(participant):
    """Far away the detector's confidence claims less pixel noise than there is (sigma 3 px / ~0.7 against
    the simulated 5 px, here 8 px): without swaps, every repair is false. Scaling the smoothness by the
    track's local noise inflation (and the flip cost with it) keeps them rare."""
    sim, t_s = detections("10mwt", participant, swap_probability=0.0, pixel_noise_far_px=8.0)
    scaled = track_keypoints(t_s, sim.people, STAGE).repaired.sum()
    unscaled = track_keypoints(t_s, sim.people, dataclasses.replace(STAGE, swap_noise_median=np.inf)).repaired.sum()
    assert scaled <= 0.025 * len(t_s)
    assert scaled <= 0.25 * unscaled


@pytest.mark.parametrize("test, participant", [("tug", 12), ("tug", 14), ("tug", 18)])
def test_swap_episodes_close_together_are_all_repaired(test, participant):
    """Seated or standing 3 m away, with the benchmark's draws (bench_swap_repair.py): episodes a few frames
    apart. Their context holds the other episodes, which misled the labels when taken as certain."""
    motion = simulate_motion(test, draw_participant(participant, SIM.gait), SIM.camera,
                             np.random.default_rng([participant, 1]))
    frames = motion.body.every(int(round(DENSE_RATE_HZ / SIM.camera.rate_hz)))
    config = dataclasses.replace(SIM.keypoints, swap_probability=0.02)
    sim = simulate_keypoints(frames.joints_world_m, depth_intrinsics(SIM.camera), motion.camera_pose, config,
                             np.random.default_rng([participant, 2]))
    track = track_keypoints(frames.t_s, sim.people, STAGE)
    swapped = sim.swapped & (~sim.missed[:, LEGS]).any(axis=1)
    starts = sim.swap_episodes[:, 0]
    assert np.any(np.diff(starts) <= 6)  # episodes close together
    assert (track.repaired & swapped).sum() >= 0.95 * swapped.sum()
    assert (track.repaired & ~swapped).sum() <= 0.01 * (~swapped).sum()


@pytest.mark.parametrize("participant, first, length", [(1, 656, 1), (1, 656, 3), (2, 123, 1), (3, 129, 1),
                                                        (3, 129, 3)])
def test_a_swap_with_one_leg_in_view_is_repaired(participant, first, length):
    """Leaving or entering the side view, only the left leg is in the image; a swap moves it to the right
    leg's labels. The smoothness and context terms see no pair of legs there; the visibility term does.
    (Participant 2 enters showing one or two joints of the leg: a 3-frame swap at 123 costs about what it
    explains and is left as reported.)"""
    sim, t_s = detections("10mwt", participant, side=True, swap_probability=0.0)
    confidence = np.stack([p[0, list(BODY25), 2] if len(p) else np.zeros(7) for p in sim.people])
    window = slice(first - 3, first + length + 3)
    assert np.all(confidence[window, 1:4] == 0) and np.all((confidence[window, 4:] > 0).any(axis=1))
    frames = list(sim.people)
    for f in range(first, first + length):
        frames[f] = frames[f].copy()
        frames[f][:, list(BODY25)] = frames[f][:, [BODY25[k] for k in MIRROR]]
    assert np.flatnonzero(track_keypoints(t_s, frames, STAGE).repaired).tolist() == list(range(first, first + length))
    blind = dataclasses.replace(STAGE, swap_visibility_cost=0.0)
    assert not track_keypoints(t_s, frames, blind).repaired[first:first + length].any()


def test_swap_posterior_and_labels_match_brute_force():
    rng = np.random.default_rng(4)
    n, switch = 7, 2.0
    triple, unary = rng.uniform(0.0, 3.0, (n - 2, 2, 2, 2)), rng.uniform(0.0, 3.0, (n, 2))
    labellings = np.array(list(itertools.product([0, 1], repeat=n)))
    f = np.arange(n - 2)
    cost = np.array([triple[f, l[:-2], l[1:-1], l[2:]].sum() + unary[np.arange(n), l].sum()
                     + switch * np.abs(np.diff(np.concatenate([[0], l, [0]]))).sum() for l in labellings])
    weight = np.exp(-(cost - cost.min()))
    np.testing.assert_allclose(swap_posterior(triple, unary, switch), weight @ labellings / weight.sum())
    np.testing.assert_array_equal(_viterbi(triple, unary, switch), labellings[np.argmin(cost)].astype(bool))


def test_genuine_leg_crossings_in_a_side_view_are_not_repaired():
    sim, t_s = detections("10mwt", 1, side=True, swap_probability=0.0)
    uv = np.stack([p[0, list(BODY25), :2] if len(p) else np.full((7, 2), np.nan) for p in sim.people])
    crossing = np.diff(np.sign(uv[:, 3, 0] - uv[:, 6, 0])) != 0  # the feet trade sides in the image
    assert crossing.sum() >= 10
    track = track_keypoints(t_s, sim.people, STAGE)
    assert track.repaired.sum() <= 0.005 * len(t_s)


def test_tracking_keeps_the_participant_when_a_more_confident_person_appears():
    sim, t_s = detections("10mwt", 2, swap_probability=0.0)
    bystander_joints, _, _ = frames_of("5xsts", 4)  # seated 3 m away, facing the camera
    other, _ = detections("5xsts", 4, swap_probability=0.0)
    n = min(len(sim.people), len(other.people))
    frames = []
    for f in range(n):
        people = sim.people[f]
        if f >= 60 and len(other.people[f]):
            stranger = other.people[f].copy()
            stranger[:, :, 0] += 150.0  # beside the participant in the image
            stranger[:, :, 2] = np.where(stranger[:, :, 2] > 0, 0.99, 0.0)  # more confident
            people = np.concatenate([stranger, people]) if f % 2 else np.concatenate([people, stranger])
        frames.append(people)
    track = track_keypoints(t_s[:n], frames, STAGE)
    alone = track_keypoints(t_s[:n], sim.people[:n], STAGE)
    np.testing.assert_array_equal(track.uv_px, alone.uv_px)
    has_both = np.array([len(p) == 2 for p in frames])
    assert has_both.sum() > 100
    assert set(track.person[has_both & (np.arange(n) % 2 == 1)]) == {1}


def test_coco18_input_gives_the_same_track_as_body25():
    sim, t_s = detections("free", 1, swap_probability=0.02)
    body25 = track_keypoints(t_s, sim.people, STAGE)
    coco = track_keypoints(t_s, [as_coco(p) for p in sim.people], STAGE)
    for name in ("uv_px", "confidence", "sigma_px", "repaired", "person", "gaps"):
        np.testing.assert_array_equal(getattr(coco, name), getattr(body25, name))


def test_missing_stretches_stay_missing_and_long_ones_are_reported():
    sim, t_s = detections("tug", 1, swap_probability=0.02)
    frames = list(sim.people)
    empty = np.zeros((0, 25, 3))
    for f in (*range(100, 160), *range(300, 305)):  # 2 s and 0.17 s without a detection
        frames[f] = empty
    track = track_keypoints(t_s, frames, STAGE)
    for f in (*range(100, 160), *range(300, 305)):
        assert np.all(np.isnan(track.uv_px[f])) and np.all(track.confidence[f] == 0)
        assert np.all(np.isnan(track.sigma_px[f])) and not track.repaired[f] and track.person[f] == -1
    assert [100, 160] in track.gaps.tolist()
    assert not any(first == 300 for first, _ in track.gaps.tolist())
    np.testing.assert_allclose(track.gap_times_s[track.gaps[:, 0] == 100][0], [t_s[100], t_s[159]])


def test_no_detections_at_all_is_one_gap_not_a_crash():
    t_s = np.arange(90) / 30.0
    track = track_keypoints(t_s, [np.zeros((0, 0, 3))] * 90, STAGE)
    assert track.gaps.tolist() == [[0, 90]]
    assert np.all(np.isnan(track.uv_px)) and not track.repaired.any()


def test_track_single_repairs_the_one_person_per_frame_record():
    clean, t_s = detections("5xsts", 2, swap_probability=0.0)
    sim, _ = detections("5xsts", 2, swap_probability=0.02)

    def record(s) -> Keypoints2D:
        joints = np.stack([p[0, list(BODY25)] if len(p) else np.zeros((7, 3)) for p in s.people])
        uv = np.where(joints[..., 2:] > 0, joints[..., :2], np.nan)
        return Keypoints2D(t_s=t_s, uv_px=uv, confidence=joints[..., 2])

    track = track_single(record(sim), STAGE)
    reference = track_single(record(clean), STAGE)
    assert track.repaired.sum() >= 0.95 * sim.swapped.sum()
    np.testing.assert_array_equal(track.uv_px, reference.uv_px)


@pytest.mark.parametrize("frame, problem", [
    (np.zeros((1, 25, 2)), "expected \\(P, K, 3\\)"),
    (np.zeros((1, 20, 3)), "20 keypoints per person"),
    (np.full((1, 25, 3), 1.5), "confidence outside"),
])
def test_bad_frames_are_input_errors_naming_the_frame(frame, problem):
    frames = [np.zeros((0, 25, 3))] * 3 + [frame]
    with pytest.raises(InputError, match=f"frame 3: .*{problem}"):
        track_keypoints(np.arange(4) / 30.0, frames, STAGE)


def test_frame_times_must_match_and_increase():
    frames = [np.zeros((0, 25, 3))] * 3
    with pytest.raises(InputError, match="strictly increasing"):
        track_keypoints(np.array([0.0, 0.1, 0.1]), frames, STAGE)
    with pytest.raises(InputError, match="2 frame times for 3 frames"):
        track_keypoints(np.array([0.0, 0.1]), frames, STAGE)
