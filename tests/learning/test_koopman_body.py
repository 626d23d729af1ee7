"""The body form of the Koopman prior (order 2): body frame, constant velocity as a special case, the
Jacobian against numerical differences, the fit against constant velocity, save and load."""

from dataclasses import replace

import numpy as np
import pytest

from learning.artifacts import ArtifactError, load_artifact, save_artifact
from learning.datasets import KeyframeSequence, koopman_triples, rotate_about_vertical
from learning.koopman import (BodyFrame, BodyKoopmanPrior, KoopmanPrior, evaluate_koopman, fit_body_koopman,
                              load_koopman)
from pipeline.core.config import KoopmanTrainingConfig
from pipeline.core.records import ACTIVITIES

BODY = replace(KoopmanTrainingConfig(), form="body")


@pytest.fixture(scope="module")
def triples(train_sequences):
    return koopman_triples(train_sequences)


@pytest.fixture(scope="module")
def body(triples):
    return fit_body_koopman(triples, BODY, "test")


def _inputs(sequences, n=5, seed=0):
    """n order-2 inputs (n, 2, 7, 3) and their activities from the held-out sequences."""
    rows = koopman_triples(sequences)
    pick = np.random.default_rng(seed).choice(len(rows), n, replace=False)
    return rows.x_m[pick], rows.activity[pick].astype(int)


def _sq_errors(prior, triples, code):
    """Summed squared world error of the prior and of constant velocity on one activity's triples."""
    sub = triples.of(code)
    predicted = prior.predict_many(sub.x_m, sub.activity)
    moving = 2 * sub.x_m[:, 0] - sub.x_m[:, 1]
    return float(((predicted - sub.y_m) ** 2).sum()), float(((moving - sub.y_m) ** 2).sum())


def test_triples_hold_consecutive_frames_of_one_activity(train_sequences, triples):
    seq = train_sequences[0]
    first = koopman_triples([seq])
    k = np.flatnonzero(seq.valid[:-2] & (seq.activity[:-2] == seq.activity[1:-1])
                       & (seq.activity[1:-1] == seq.activity[2:]) & (seq.activity[1:-1] >= 0))[0] + 1
    np.testing.assert_array_equal(first.x_m[0, 0], seq.joints_world_m[k])
    np.testing.assert_array_equal(first.x_m[0, 1], seq.joints_world_m[k - 1])
    np.testing.assert_array_equal(first.y_m[0], seq.joints_world_m[k + 1])
    assert sum(triples.counts().values()) == len(triples) and all(v > 50 for v in triples.counts().values())
    assert len(koopman_triples([])) == 0


def test_body_frame_round_trip_and_invariance(held_out_sequences):
    x, _ = _inputs(held_out_sequences, 8)
    frame = BodyFrame.of(x[:, 0])
    z = frame.to_body(x[:, 0])
    np.testing.assert_allclose(frame.to_world(z), x[:, 0], atol=1e-12)
    np.testing.assert_allclose(z[:, 1] + z[:, 4], 0.0, atol=1e-12)  # origin between the hips
    np.testing.assert_allclose(z[:, 1, 1:], z[:, 4, 1:], atol=1e-12)  # hips along the body x axis
    assert np.all(z[:, 1, 0] > 0)
    assert np.all((frame.scale_m > 0.6) & (frame.scale_m < 1.2))
    moved = 1.3 * rotate_about_vertical(x[:, 0], 2.1) + np.array([4.0, -1.0, 0.2])
    np.testing.assert_allclose(BodyFrame.of(moved).to_body(moved), z, atol=1e-12)


def test_zero_weights_are_constant_velocity(body, held_out_sequences):
    x, act = _inputs(held_out_sequences)
    cv = replace(body, W=np.zeros_like(body.W))
    np.testing.assert_allclose(cv.predict_many(x, act), 2 * x[:, 0] - x[:, 1], atol=1e-12)
    J = cv.jacobian(x[0], int(act[0]))
    np.testing.assert_allclose(J, np.hstack([2 * np.eye(21), -np.eye(21)]), atol=1e-12)
    assert body.order == 2 and KoopmanPrior.order == 1


def test_prediction_is_equivariant_so_no_rotation_copies_are_needed(body, held_out_sequences):
    x, act = _inputs(held_out_sequences)
    moved = rotate_about_vertical(x, 0.8) + np.array([2.0, 3.0, 0.0])
    np.testing.assert_allclose(body.predict_many(moved, act),
                               rotate_about_vertical(body.predict_many(x, act), 0.8) + np.array([2.0, 3.0, 0.0]),
                               atol=1e-10)


def test_jacobian_matches_numerical_differences(body, held_out_sequences):
    x, act = _inputs(held_out_sequences, 3, seed=1)
    for xi, code in zip(x, act):
        J = body.jacobian(xi, int(code))
        assert J.shape == (21, 42)
        numeric, h = np.zeros((21, 42)), 1e-6
        for i in range(42):
            step = np.zeros(42)
            step[i] = h
            up, down = (xi + s.reshape(2, 7, 3) for s in (step, -step))
            numeric[:, i] = (body.predict(up, int(code)) - body.predict(down, int(code))).reshape(21) / (2 * h)
        np.testing.assert_allclose(J, numeric, atol=2e-6 * max(1.0, np.abs(J).max()))
        assert np.abs(J[:, 21:] + np.eye(21)).max() > 1e-3  # learned: not constant velocity


def test_batched_calls_equal_single_calls(body, held_out_sequences):
    x, act = _inputs(held_out_sequences, 6, seed=2)
    act[:3] = ACTIVITIES.index("walking")
    many, jac = body.predict_many(x, act), body.jacobian_many(x, act)
    assert many.shape == (6, 7, 3) and jac.shape == (6, 21, 42)
    for i in range(6):
        np.testing.assert_allclose(many[i], body.predict(x[i], int(act[i])), atol=1e-12)
        np.testing.assert_allclose(jac[i], body.jacobian(x[i], int(act[i])), atol=1e-12)
    np.testing.assert_allclose(body.rollout(x[:2], "walking", 2)[0], body.predict(x[:2], "walking"))


def test_fit_never_does_worse_than_constant_velocity_on_its_training_data(body, triples):
    for code in range(len(ACTIVITIES)):
        fitted, moving = _sq_errors(body, triples, code)
        assert fitted <= moving, ACTIVITIES[code]
    walking = _sq_errors(body, triples, ACTIVITIES.index("walking"))
    assert walking[0] < 0.5 * walking[1]


def test_fit_recovers_damped_motion():
    """x_{k+1} - x_k = 0.8 (x_k - x_{k-1}) for a rigid skeleton gliding at any heading: linear in the
    body-frame velocity, so the fit finds it where constant velocity overshoots."""
    rng = np.random.default_rng(3)
    shape = np.array([[0, 0, 1.4], [0.1, 0, 1.0], [0.1, 0.05, 0.55], [0.1, 0, 0.1],
                      [-0.1, 0, 1.0], [-0.1, -0.05, 0.55], [-0.1, 0.02, 0.1]])
    sequences = []
    for i in range(40):
        step = np.zeros((60, 3))
        step[0] = rng.normal(0, 0.03, 3) * [1, 1, 0.2]
        for k in range(1, 60):
            step[k] = 0.8 * step[k - 1]
        track = rotate_about_vertical(shape, rng.uniform(0, 2 * np.pi))[None] + np.cumsum(step, 0)[:, None]
        sequences.append(KeyframeSequence(np.arange(60) / 30, track, np.zeros(60, np.int8), f"P{i}", "synthetic"))
    prior = fit_body_koopman(koopman_triples(sequences), replace(BODY, body_ridge=1e-10), "t")
    fitted, moving = _sq_errors(prior, koopman_triples(sequences[:5]), 0)
    assert fitted < 1e-6 * moving


def test_held_out_errors_below_constant_velocity(held_out_sequences):
    """Eight training participants: the residual over constant velocity needs varied training data."""
    from pipeline.core.config import GaitConfig
    from pipeline.training_data import simulated_sequences

    train = simulated_sequences(range(1, 9), ["10mwt", "5xsts"], 1, 0, GaitConfig())
    body = fit_body_koopman(koopman_triples(train), BODY, "test")
    rows = {(r.activity, r.horizon): r for r in evaluate_koopman(body, held_out_sequences, (1, 5)).rows}
    for activity in ("walking", "standing_up", "sitting_down"):
        for horizon in (1, 5):
            r = rows[activity, horizon]
            assert r.koopman_cm < r.constant_velocity_cm, (activity, horizon)
    assert evaluate_koopman(body, held_out_sequences, (1,)).form == "body"


def test_save_load_round_trip_and_form_dispatch(body, tmp_path):
    path = body.save(tmp_path / "body.npz")
    assert body.save(tmp_path / "again.npz").read_bytes() == path.read_bytes()
    loaded = load_koopman(path)
    assert isinstance(loaded, BodyKoopmanPrior) and loaded.config_hash == "test"
    for name in ("W", "fitted", "u_mean", "u_std", "omega", "phase"):
        np.testing.assert_array_equal(getattr(loaded, name), getattr(body, name))
    assert BodyKoopmanPrior.load(path).form == "body"
    with pytest.raises(ArtifactError, match="holds a body-form Koopman model; expected the paper form"):
        KoopmanPrior.load(path)
    artifact = load_artifact(path, "koopman", 1)
    header = {k: v for k, v in artifact.header.items() if k not in ("kind", "version", "skeleton_hash", "config_hash")}
    odd = save_artifact(tmp_path / "odd.npz", "koopman", 1, "x", artifact.arrays, **{**header, "form": "spline"})
    with pytest.raises(ArtifactError, match="Koopman form 'spline'; this koopgait reads paper, body"):
        load_koopman(odd)
    short = save_artifact(tmp_path / "short.npz", "koopman", 1, "x", {**artifact.arrays, "u_std": np.ones(3)},
                          **header)
    with pytest.raises(ArtifactError, match=r"u_std has shape \(3,\); expected \(42,\)"):
        load_koopman(short)


def test_unfitted_activity_is_refused(body, held_out_sequences):
    partial = replace(body, fitted=np.array([True, True, False, True, True]))
    x, _ = _inputs(held_out_sequences, 1)
    with pytest.raises(ValueError, match="no Koopman weights for 'sitting'"):
        partial.predict(x[0], "sitting")


def test_damping_and_shrink_give_the_damped_step(triples, held_out_sequences):
    """shrink 0 leaves the damped step x_k + a (x_k - x_{k-1}) alone: a = 0 constant position, 1 velocity."""
    x, act = _inputs(held_out_sequences)
    for a in (0.0, 0.6, 1.0):
        prior = fit_body_koopman(triples, BODY, "t", damping=np.full(5, a), shrink=np.zeros(5))
        np.testing.assert_allclose(prior.predict_many(x, act), x[:, 0] + a * (x[:, 0] - x[:, 1]), atol=1e-12)
        np.testing.assert_allclose(prior.jacobian(x[0], int(act[0])),
                                   np.hstack([(1 + a) * np.eye(21), -a * np.eye(21)]), atol=1e-10)
    plain, damped = (fit_body_koopman(triples, BODY, "t", damping=np.full(5, a)) for a in (1.0, 0.5))
    assert not np.allclose(plain.W, damped.W)
    np.testing.assert_array_equal(plain.W, fit_body_koopman(triples, BODY, "t").W)


def test_jacobian_of_a_damped_and_shrunk_fit_matches_numerical_differences(triples, held_out_sequences):
    prior = fit_body_koopman(triples, BODY, "t", damping=np.full(5, 0.7), shrink=np.full(5, 0.5))
    x, act = _inputs(held_out_sequences, 2, seed=4)
    for xi, code in zip(x, act):
        numeric, h = np.zeros((21, 42)), 1e-6
        for i in range(42):
            step = np.zeros(42)
            step[i] = h
            up, down = (xi + s.reshape(2, 7, 3) for s in (step, -step))
            numeric[:, i] = (prior.predict(up, int(code)) - prior.predict(down, int(code))).reshape(21) / (2 * h)
        J = prior.jacobian(xi, int(code))
        np.testing.assert_allclose(J, numeric, atol=2e-6 * max(1.0, np.abs(J).max()))


def _still_and_gliding(subjects: int, seed: int = 5):
    """Per subject: a still skeleton with 2 mm marker noise (standing) and one gliding at a constant
    velocity (walking): constant position, resp. velocity, is the best predictor of each."""
    rng = np.random.default_rng(seed)
    shape = np.array([[0, 0, 1.4], [0.1, 0, 1.0], [0.1, 0.05, 0.55], [0.1, 0, 0.1],
                      [-0.1, 0, 1.0], [-0.1, -0.05, 0.55], [-0.1, 0.02, 0.1]])
    standing, walking = ACTIVITIES.index("standing"), ACTIVITIES.index("walking")
    sequences = []
    for i in range(subjects):
        pose = rotate_about_vertical(shape, rng.uniform(0, 2 * np.pi))
        still = pose[None] + rng.normal(0, 0.002, (60, 7, 3))
        velocity = rng.normal(0, 0.02, 3) * [1, 1, 0]
        glide = pose[None] + np.arange(60)[:, None, None] * velocity
        for name, track, code in (("still", still, standing), ("glide", glide, walking)):
            sequences.append(KeyframeSequence(np.arange(60) / 30, track, np.full(60, code, np.int8), f"S{i:02d}", name))
    return sequences


def test_selection_damps_noisy_stillness_and_keeps_velocity_for_a_glide():
    from learning.koopman import select_body_dynamics

    import typing

    from pipeline.core.config import Activity

    assert typing.get_args(Activity) == ACTIVITIES
    config = replace(BODY, body_damping=(0.0, 0.5, 1.0), body_shrink=(0.0, 1.0), body_select_every=2,
                     body_select_activities=("standing", "walking"))
    sequences = _still_and_gliding(8)
    assert select_body_dynamics(sequences, replace(config, body_select_activities=("walking",))).damping[1] == 1.0
    selection = select_body_dynamics(sequences, config)
    standing, walking = ACTIVITIES.index("standing"), ACTIVITIES.index("walking")
    assert selection.subjects == ("S01", "S03", "S05", "S07")
    assert selection.damping[standing] < 1.0 and selection.damping[walking] == 1.0
    chosen, plain = (selection.errors_cm["standing"][k] for k in ("chosen", "cv_residual"))
    assert chosen[1] < 0.5 * plain[1]  # 15 steps: held-out error far below the residual over velocity
    prior = fit_body_koopman(koopman_triples(sequences), config, "t", damping=selection.damping,
                             shrink=selection.shrink)
    rows = {(r.activity, r.horizon): r for r in evaluate_koopman(prior, _still_and_gliding(3, seed=6), (1, 15)).rows}
    for horizon in (1, 15):
        r = rows["standing", horizon]
        assert r.koopman_cm < r.constant_velocity_cm, horizon
    assert rows["walking", 15].koopman_cm < 1e-3
    assert select_body_dynamics(sequences, replace(config, body_select_every=0)).damping.tolist() == [1.0] * 5
