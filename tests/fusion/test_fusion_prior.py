"""The prior protocols and the reference priors: shapes, exact recovery, Jacobians."""

from __future__ import annotations

import numpy as np
import pytest

from fusion.prior import (
    ActivityClassifier, CentredLinearPrior, ConstantPositionPrior, FixedActivities, MotionPrior, checked_activities,
    checked_prediction, fit_centred_linear_prior,
)


def test_reference_priors_follow_the_protocols():
    assert isinstance(ConstantPositionPrior(), MotionPrior)
    assert isinstance(CentredLinearPrior(np.zeros((1, 21, 21)), np.zeros((1, 21))), MotionPrior)
    assert isinstance(FixedActivities(np.arange(3.0), np.zeros(3, int)), ActivityClassifier)


def test_centred_linear_prior_jacobian_is_numerically_right():
    rng = np.random.default_rng(0)
    prior = CentredLinearPrior(A=rng.normal(size=(2, 21, 21)), b=rng.normal(size=(2, 21)))
    x = rng.normal(size=(7, 3))
    J = prior.jacobian(x, 1)
    eps = 1e-6
    numeric = np.zeros((21, 21))
    for i in range(21):
        d = np.zeros(21)
        d[i] = eps
        step = d.reshape(7, 3)
        numeric[:, i] = ((prior.predict(x + step, 1) - prior.predict(x - step, 1)) / (2 * eps)).ravel()
    np.testing.assert_allclose(J, numeric, atol=1e-7)
    # translation invariance: moving every joint moves the prediction alike
    np.testing.assert_allclose(prior.predict(x + 1.5, 0), prior.predict(x, 0) + 1.5, atol=1e-12)


def test_fit_recovers_an_exact_linear_system():
    rng = np.random.default_rng(1)
    A = np.eye(21) + 0.05 * rng.normal(size=(21, 21))
    A = 0.9 * A / np.max(np.abs(np.linalg.eigvals(A)))
    b = 0.01 * rng.normal(size=21)
    truth = CentredLinearPrior(A=A[None], b=b[None])
    starts = rng.normal(size=(60, 7, 3))
    sequences = [np.stack([x, truth.predict(x, 0)]) for x in starts]  # pairs (x_k, x_{k+1}), exact
    fitted = fit_centred_linear_prior(sequences, [np.zeros(2, int)] * len(sequences), n_activities=2, ridge=0.0)
    x = rng.normal(size=(7, 3))
    np.testing.assert_allclose(fitted.predict(x, 0), truth.predict(x, 0), atol=1e-8)
    np.testing.assert_allclose(fitted.predict(x, 1), truth.predict(x, 0), atol=1e-8)  # pooled fallback
    with pytest.raises(ValueError, match="fewer than two"):
        fit_centred_linear_prior([np.full((3, 7, 3), np.nan)])


def test_checked_prediction_refuses_bad_shapes():
    class Bad:
        def predict(self, x, activity):
            return x[:6]

        def jacobian(self, x, activity):
            return np.eye(21)

    with pytest.raises(ValueError, match="predict returned shape"):
        checked_prediction(Bad(), np.zeros((7, 3)), 0, False)
    xhat, J = checked_prediction(ConstantPositionPrior(), np.ones((7, 3)), 0, True)
    assert xhat.shape == (7, 3) and J.shape == (21, 21)


def test_fixed_activities_look_up_the_nearest_time():
    classifier = FixedActivities(np.array([0.0, 1.0, 2.0]), np.array([4, 0, 1]))
    codes = classifier.classify(np.zeros((4, 7, 3)), np.array([-1.0, 0.4, 0.6, 9.0]))
    np.testing.assert_array_equal(codes, [4, 4, 0, 1])
    with pytest.raises(ValueError, match="returned shape"):
        checked_activities(FixedActivities(np.zeros(1), np.zeros(1, int)), np.zeros((3, 7, 3)), np.zeros(2))


def test_the_last_code_comes_from_classify_last_where_the_classifier_has_it():
    t = np.array([-1.0, 0.4, 0.6, 9.0])
    plain = FixedActivities(np.array([0.0, 1.0, 2.0]), np.array([4, 0, 1]))
    np.testing.assert_array_equal(checked_activities(plain, np.zeros((4, 7, 3)), t, last=True), [1])

    class Fast(FixedActivities):
        def classify_last(self, joints, t_s):
            return 3

    fast = Fast(plain.t_s, plain.codes)
    np.testing.assert_array_equal(checked_activities(fast, np.zeros((4, 7, 3)), t, last=True), [3])
    np.testing.assert_array_equal(checked_activities(fast, np.zeros((4, 7, 3)), t), [4, 4, 0, 1])


def test_batched_predictions_equal_the_single_ones():
    from fusion.prior import checked_predictions

    rng = np.random.default_rng(3)
    prior = CentredLinearPrior(A=rng.normal(size=(3, 21, 21)), b=rng.normal(size=(3, 21)))
    x = rng.normal(size=(5, 7, 3))
    codes = np.array([0, 2, 1, -1, 7])
    xhat, J = checked_predictions(prior, x, codes, True)

    class Single:  # the same prior without its batched methods
        predict, jacobian = prior.predict, prior.jacobian

    xhat1, J1 = checked_predictions(Single(), x, codes, True)
    np.testing.assert_allclose(xhat, xhat1, atol=1e-12)
    np.testing.assert_allclose(J, J1, atol=1e-12)
    assert checked_predictions(prior, x, codes, False)[1] is None


def test_constant_velocity_prior_is_of_order_two():
    """xhat = 2 x_k - x_{k-1}, Jacobian [2 I, -I] (numerically), batched equal to single; a prior without
    `order` is of order 1."""
    from fusion.prior import ConstantVelocityPrior, checked_predictions, prior_order

    prior = ConstantVelocityPrior()
    assert isinstance(prior, MotionPrior) and prior_order(prior) == 2 and prior_order(ConstantPositionPrior()) == 1
    rng = np.random.default_rng(5)
    x = rng.normal(size=(2, 7, 3))
    xhat, J = checked_prediction(prior, x, 0, True)
    np.testing.assert_allclose(xhat, 2 * x[0] - x[1])
    eps = 1e-6
    numerical = np.empty((21, 42))
    for i in range(42):
        step = np.zeros(42)
        step[i] = eps
        plus = prior.predict(x + step.reshape(2, 7, 3), 0)
        minus = prior.predict(x - step.reshape(2, 7, 3), 0)
        numerical[:, i] = (plus - minus).reshape(-1) / (2 * eps)
    np.testing.assert_allclose(J, numerical, atol=1e-8)
    xs = rng.normal(size=(4, 2, 7, 3))
    many, Jm = checked_predictions(prior, xs, np.zeros(4, int), True)

    class Single:  # the same prior without its batched methods
        order = 2
        predict, jacobian = prior.predict, prior.jacobian

    single, Js = checked_predictions(Single(), xs, np.zeros(4, int), True)
    np.testing.assert_allclose(many, single, atol=1e-12)
    np.testing.assert_allclose(Jm, Js, atol=1e-12)
    assert Jm.shape == (4, 21, 42)


def test_order_two_checks_refuse_bad_shapes_and_orders():
    from fusion.prior import ConstantVelocityPrior, checked_predictions, prior_order

    class Square:  # claims order 2 but returns an order-1 Jacobian
        order = 2

        def predict(self, x, activity):
            return x[0]

        def jacobian(self, x, activity):
            return np.eye(21)

    with pytest.raises(ValueError, match=r"jacobian returned shape \(21, 21\), expected \(21, 42\)"):
        checked_prediction(Square(), np.zeros((2, 7, 3)), 0, True)
    with pytest.raises(ValueError, match=r"order 2 reads x of shape \(2, 7, 3\)"):
        checked_prediction(ConstantVelocityPrior(), np.zeros((7, 3)), 0, False)
    with pytest.raises(ValueError, match=r"order 1 reads x of shape \(3, 7, 3\)"):
        checked_predictions(ConstantPositionPrior(), np.zeros((3, 2, 7, 3)), np.zeros(3, int), False)

    class Many(ConstantVelocityPrior):
        def jacobian_many(self, x, activity):
            return np.zeros((len(x), 21, 21))

    with pytest.raises(ValueError, match=r"expected \(2, 7, 3\), \(2, 21, 42\)"):
        checked_predictions(Many(), np.zeros((2, 2, 7, 3)), np.zeros(2, int), True)

    class Odd:
        order = 3

    with pytest.raises(ValueError, match="order is 3; expected 1 or 2"):
        prior_order(Odd())
    nan = np.zeros((2, 7, 3))
    nan[0, 0, 0] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        checked_prediction(ConstantVelocityPrior(), nan, 0, True)
