"""Keyframe sequences, Koopman pairs, the rotation augmentation and the split by participant."""

import numpy as np
import pytest

from learning.datasets import (KeyframeSequence, keyframes_from_track, koopman_pairs, rotate_about_vertical,
                               rotation_angles, split_by_participant, track_at)
from pipeline.core.config import GaitConfig
from pipeline.core.records import ACTIVITIES, JointTrack
from pipeline.training_data import simulated_sequences

WALK, STAND = ACTIVITIES.index("walking"), ACTIVITIES.index("standing")


def _linear_track(rate_hz=200.0, seconds=1.0):
    t = np.arange(int(seconds * rate_hz) + 1) / rate_hz
    base = np.arange(21, dtype=float).reshape(7, 3) / 10
    joints = base[None] + t[:, None, None] * np.array([1.0, -0.5, 0.2])
    activity = np.where(t < 0.5, WALK, STAND).astype(np.int8)
    return JointTrack(t, joints, activity), base


def test_resampling_is_exact_for_linear_motion_and_labels_follow_the_nearest_sample():
    track, base = _linear_track()
    seq = keyframes_from_track(track, 30.0, "P1", "x")
    assert len(seq) == 31
    np.testing.assert_allclose(np.diff(seq.t_s), 1 / 30)
    expected = base[None] + seq.t_s[:, None, None] * np.array([1.0, -0.5, 0.2])
    np.testing.assert_allclose(seq.joints_world_m, expected, atol=1e-12)
    assert np.all(seq.activity[seq.t_s < 0.49] == WALK) and np.all(seq.activity[seq.t_s > 0.51] == STAND)


def test_resampling_keeps_gaps_missing():
    track, _ = _linear_track()
    joints = np.array(track.joints_world_m)
    joints[40:60, 2] = np.nan  # the knee missing for 0.1 s
    t = np.array(track.t_s)
    keep = (t < 0.6) | (t > 0.8)  # and a 0.2 s hole in the record
    seq = keyframes_from_track(JointTrack(t[keep], joints[keep], track.activity[keep]), 30.0)
    missing = ~seq.valid
    assert missing[(seq.t_s > 0.21) & (seq.t_s < 0.29)].all()
    assert missing[(seq.t_s > 0.61) & (seq.t_s < 0.79)].all()
    assert seq.valid[seq.t_s < 0.19].all() and seq.valid[seq.t_s > 0.81].all()


def test_a_track_at_any_times():
    """At an estimate's own clock: exact on linear motion, nearest labels, NaN outside the track."""
    track, base = _linear_track()
    t = np.array([-0.1, 0.0, 0.1234, 0.4, 0.6, 1.0, 1.2])
    seq = track_at(track, t, 0.07, "P1", "est")
    assert seq.participant == "P1" and seq.source == "est"
    inside = (t >= 0) & (t <= 1)
    np.testing.assert_array_equal(seq.valid, inside)
    expected = base[None] + t[inside, None, None] * np.array([1.0, -0.5, 0.2])
    np.testing.assert_allclose(seq.joints_world_m[inside], expected, atol=1e-12)
    assert seq.activity[1:4].tolist() == [WALK] * 3 and seq.activity[4:6].tolist() == [STAND] * 2


def test_simulated_sequences_are_seeded_and_labelled():
    a = simulated_sequences([3], ["free"], 1, 0, GaitConfig())
    b = simulated_sequences([3], ["free"], 1, 0, GaitConfig())
    c = simulated_sequences([3], ["free"], 1, 1, GaitConfig())
    np.testing.assert_array_equal(a[0].joints_world_m, b[0].joints_world_m)
    assert a[0].joints_world_m.shape != c[0].joints_world_m.shape or not np.allclose(a[0].joints_world_m,
                                                                                     c[0].joints_world_m)
    seq = a[0]
    np.testing.assert_allclose(np.diff(seq.t_s), 1 / 30, atol=1e-9)
    assert set(np.unique(seq.activity)) == set(range(len(ACTIVITIES)))
    assert seq.valid.all() and seq.participant == "P003" and seq.source == "sim:free:P003:0"


def test_pairs_drop_label_changes_and_missing_frames_and_centre_on_x_k():
    t = np.arange(6) / 30
    joints = np.random.default_rng(0).normal(size=(6, 7, 3))
    joints[4, 5] = np.nan
    activity = np.array([WALK, WALK, WALK, STAND, STAND, STAND], np.int8)
    pairs = koopman_pairs([KeyframeSequence(t, joints, activity, "P", "s")])
    # pairs (0,1), (1,2) walking; (2,3) changes label; (3,4), (4,5) touch the missing frame
    assert len(pairs) == 2 and pairs.counts()["walking"] == 2
    np.testing.assert_allclose(pairs.x_m[:, 3], 0.0)
    np.testing.assert_allclose(pairs.x_m, joints[:2] - joints[:2, 3:4])
    np.testing.assert_allclose(pairs.y_m - pairs.x_m, joints[1:3] - joints[:2])  # the motion is kept


def test_unknown_labels_give_no_pairs():
    seq = KeyframeSequence(np.arange(4) / 30, np.zeros((4, 7, 3)), np.full(4, -1, np.int8), "P", "s")
    assert len(koopman_pairs([seq])) == 0


def test_rotation_about_the_vertical_commutes_with_centring(pairs):
    angles = rotation_angles(24, 15.0)
    assert len(angles) == 24 and np.isclose(np.rad2deg(angles[-1]), 345.0)
    x, y = pairs.rotated(angles[5])
    np.testing.assert_allclose(x[..., 2], pairs.x_m[..., 2])
    np.testing.assert_allclose(np.linalg.norm(x[..., :2], axis=-1), np.linalg.norm(pairs.x_m[..., :2], axis=-1))
    np.testing.assert_allclose(x[:, 3], 0.0, atol=1e-15)  # still centred on the right foot
    # rotating world skeletons and then centring equals centring and then rotating
    world = pairs.x_m + np.array([2.0, -1.0, 0.3])
    rotated_world = rotate_about_vertical(world, angles[5])
    np.testing.assert_allclose(rotated_world - rotated_world[:, 3:4], x, atol=1e-12)
    np.testing.assert_allclose(rotate_about_vertical(x, -angles[5]), pairs.x_m, atol=1e-12)
    np.testing.assert_allclose(y - x, rotate_about_vertical(pairs.y_m - pairs.x_m, angles[5]), atol=1e-12)


def test_split_by_participant_holds_out_whole_participants(train_sequences, held_out_sequences):
    everything = train_sequences + held_out_sequences
    train, held = split_by_participant(everything, 0.34, seed=3)
    assert {s.participant for s in train}.isdisjoint({s.participant for s in held})
    assert len(train) + len(held) == len(everything) and len({s.participant for s in held}) == 1
    again = split_by_participant(everything, 0.34, seed=3)
    assert [[s.source for s in part] for part in again] == [[s.source for s in part] for part in (train, held)]
    with pytest.raises(ValueError):
        split_by_participant(everything, 1.0, seed=0)
