"""The KoopmanPrior: normalisation, prediction, Jacobian, rotation sanity, save and load."""

from dataclasses import replace

import numpy as np
import pytest

from learning.artifacts import ArtifactError
from learning.datasets import KeyframeSequence, koopman_pairs, rotate_about_vertical
from learning.koopman import KoopmanPrior, Normalisation, evaluate_koopman, fit_koopman, in_sample_bound
from pipeline.core.records import ACTIVITIES


def _skeletons(sequences, n=6, seed=0):
    joints = np.concatenate([s.joints_world_m for s in sequences])
    return joints[np.random.default_rng(seed).choice(len(joints), n, replace=False)]


def test_normalisation_round_trip_and_range(prior, pairs):
    norm = prior.normalisation
    assert norm.c_min < 0 < norm.c_max
    x = pairs.x_m[:50] + np.array([3.0, -2.0, 0.1])  # back in the world somewhere
    xbar = norm.forward(x)
    np.testing.assert_allclose(norm.inverse(xbar, x[:, 3]), x, atol=1e-12)
    np.testing.assert_allclose(xbar[:, 3], -norm.c_min / norm.scale)  # the foot sits at N(0)
    assert xbar.min() >= 0 and xbar.max() <= 1  # training data lands in [0, 1] (paper eq. n-map)
    other_foot = x[:, 6]
    np.testing.assert_allclose(norm.inverse(norm.forward(x, other_foot), other_foot), x, atol=1e-12)
    with pytest.raises(ValueError):
        Normalisation.of_centred([np.zeros(4)])


def test_prediction_is_close_to_the_next_frame(prior, held_out_sequences):
    seq = held_out_sequences[0]
    k = np.flatnonzero(seq.activity[:-1] == ACTIVITIES.index("walking"))[::10]
    k = k[seq.activity[k + 1] == seq.activity[k]]
    pred = prior.predict(seq.joints_world_m[k], "walking")
    error = np.linalg.norm(pred - seq.joints_world_m[k + 1], axis=-1).mean()
    still = np.linalg.norm(seq.joints_world_m[k] - seq.joints_world_m[k + 1], axis=-1).mean()
    assert error < 0.6 * still and error < 0.02


def test_batched_prediction_equals_one_at_a_time(prior, held_out_sequences):
    x = _skeletons(held_out_sequences)
    batch = prior.predict(x, 0)
    assert batch.shape == x.shape
    for xi, bi in zip(x, batch):
        np.testing.assert_allclose(prior.predict(xi, "walking"), bi, atol=1e-12)
    steps = prior.rollout(x, "standing_up", 3)
    assert steps.shape == (3, *x.shape)
    np.testing.assert_allclose(steps[1], prior.predict(prior.predict(x, 3), 3), atol=1e-12)


def test_mixed_activity_batches_equal_one_at_a_time(prior, held_out_sequences):
    """predict_many / jacobian_many (what the batch solver calls) give each skeleton its own activity."""
    x = _skeletons(held_out_sequences, 10)
    codes = np.array([0, 3, 1, 0, 4, 2, 3, 1, 0, 4])
    xhat, J = prior.predict_many(x, codes), prior.jacobian_many(x, codes)
    assert xhat.shape == (10, 7, 3) and J.shape == (10, 21, 21)
    for xi, a, pi, Ji in zip(x, codes, xhat, J):
        np.testing.assert_allclose(pi, prior.predict(xi, int(a)), atol=1e-12)
        np.testing.assert_allclose(Ji, prior.jacobian(xi, int(a)), atol=1e-12)
    assert not np.allclose(J[0], J[1])  # the activities differ, so must the Jacobians


def test_prediction_follows_a_translation(prior, held_out_sequences):
    """Centring on the right foot makes the prior translation-equivariant."""
    x = _skeletons(held_out_sequences, 3)
    shift = np.array([4.0, -7.0, 0.5])
    np.testing.assert_allclose(prior.predict(x + shift, 1), prior.predict(x, 1) + shift, atol=1e-10)


@pytest.mark.parametrize("activity", range(len(ACTIVITIES)))
def test_jacobian_matches_central_differences(prior, held_out_sequences, activity):
    eps = 1e-6
    for x in _skeletons(held_out_sequences, 3, seed=activity):
        J = prior.jacobian(x, activity)
        assert J.shape == (21, 21)
        numeric = np.empty((21, 21))
        for c in range(21):
            d = np.zeros(21)
            d[c] = eps
            plus, minus = (prior.predict((x.reshape(21) + s * d).reshape(7, 3), activity) for s in (1, -1))
            numeric[:, c] = (plus - minus).reshape(21) / (2 * eps)
        np.testing.assert_allclose(J, numeric, atol=1e-6)
        # the centring makes the right-foot columns carry every joint along (dN/dX is not the identity)
        np.testing.assert_allclose(J.reshape(7, 3, 7, 3).sum(axis=2), np.broadcast_to(np.eye(3), (7, 3, 3)),
                                   atol=1e-9)


def test_unknown_or_unfitted_activity_is_refused(prior):
    x = np.zeros((7, 3))
    with pytest.raises(ValueError, match="unknown activity"):
        prior.predict(x, "running")
    with pytest.raises(ValueError, match="outside"):
        prior.predict(x, 7)
    partial = KoopmanPrior(prior.K, np.array([True, False, True, True, True]), prior.normalisation, "t")
    with pytest.raises(ValueError, match="no Koopman matrix for 'standing'"):
        partial.jacobian(x, "standing")


def _rotated(sequences, angle_deg):
    return [KeyframeSequence(s.t_s, rotate_about_vertical(s.joints_world_m, np.deg2rad(angle_deg)), s.activity,
                             s.participant, s.source) for s in sequences]


def _walking_error(prior, sequences):
    rows = evaluate_koopman(prior, sequences, horizons=(1,)).rows
    return next(r.koopman_cm for r in rows if r.activity == "walking")


def test_rotation_augmentation_makes_the_error_heading_independent(pairs, held_out_sequences, small_koopman_config):
    """Sanity of the augmentation: with 24 x 15 deg the one-step error hardly depends on the heading
    (also at angles between the training ones); trained on one heading only, it grows many-fold."""
    angles = (0.0, 37.0, 90.0, 200.0, 300.0)
    augmented = fit_koopman(pairs, replace(small_koopman_config, rotations=24, rotation_step_deg=15.0), "t")
    plain = fit_koopman(pairs, replace(small_koopman_config, rotations=1), "t")
    errors = np.array([_walking_error(augmented, _rotated(held_out_sequences, a)) for a in angles])
    assert errors.max() / errors.min() < 1.5
    plain_errors = np.array([_walking_error(plain, _rotated(held_out_sequences, a)) for a in angles])
    assert plain_errors.max() > 3 * errors.max()


def test_save_load_round_trip(prior, tmp_path, held_out_sequences):
    path = prior.save(tmp_path / "k.npz")
    loaded = KoopmanPrior.load(path)
    np.testing.assert_array_equal(loaded.K, prior.K)
    assert loaded.normalisation == prior.normalisation and loaded.config_hash == "test"
    assert loaded.version == prior.version and loaded.skeleton_hash == prior.skeleton_hash
    x = _skeletons(held_out_sequences, 2)
    np.testing.assert_array_equal(loaded.predict(x, 2), prior.predict(x, 2))
    with np.load(path, allow_pickle=False) as data:  # plain arrays, readable without learning/
        assert data["K"].shape == (5, 135, 135) and data["frequencies"].shape == (128, 7)
        assert float(data["c_max"]) == prior.c_max
    with pytest.raises(ArtifactError, match="no such|not found"):
        KoopmanPrior.load(tmp_path / "none.npz")


def test_the_in_sample_bound_is_below_any_prior_of_the_form(prior, held_out_sequences, small_koopman_config):
    """Fitted on the held-out sequences themselves, the bound predicts them better than the prior trained
    on other people, for every activity; and no less well than a second fit of its own form with a
    ridge a million times larger. Without labelled pairs there is none."""
    bound = {r.activity: r for r in in_sample_bound(held_out_sequences, small_koopman_config)}
    trained = {r.activity: r for r in evaluate_koopman(prior, held_out_sequences, (1,)).rows}
    assert set(bound) == set(ACTIVITIES) == set(trained)
    for activity, row in bound.items():
        assert row.horizon == 1 and row.windows == trained[activity].windows
        assert row.koopman_cm < trained[activity].koopman_cm
        assert row.constant_velocity_cm == trained[activity].constant_velocity_cm
    ridged = replace(small_koopman_config, rotations=1, ridge=1e-6)
    other = evaluate_koopman(fit_koopman(koopman_pairs(held_out_sequences), ridged, "t"), held_out_sequences, (1,))
    for row in other.rows:
        assert bound[row.activity].koopman_cm <= row.koopman_cm + 1e-3
    unlabelled = [replace(s, activity=np.full(len(s), -1, np.int8)) for s in held_out_sequences]
    assert in_sample_bound(unlabelled, small_koopman_config) == ()
