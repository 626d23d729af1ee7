"""EDMD: the observables, exact recovery of a known system, the augmentation sums, the ridge."""

from dataclasses import replace

import numpy as np

from learning.datasets import KoopmanPairs, rotation_angles
from learning.koopman import (FREQUENCIES, N_JOINTS, N_OBSERVABLES, fit_edmd, fit_koopman, observables,
                              observables_jacobian, projection_directions)


def test_observables_are_identity_then_fourier():
    x = np.random.default_rng(0).uniform(-0.5, 1.5, (50, N_JOINTS))
    psi = observables(x)
    assert psi.shape == (50, N_OBSERVABLES) == (50, 135)
    np.testing.assert_array_equal(psi[:, :N_JOINTS], x)
    np.testing.assert_allclose(psi[:, N_JOINTS:], np.cos(np.pi * x @ FREQUENCIES.T), atol=1e-13)
    np.testing.assert_allclose(psi[:, N_JOINTS], 1.0)  # c = 0
    assert len({tuple(c) for c in FREQUENCIES}) == 128 and set(FREQUENCIES.ravel()) == {0, 1}
    assert observables(x[0]).shape == (N_OBSERVABLES,)


def test_observables_jacobian_matches_finite_differences():
    x = np.random.default_rng(1).uniform(0, 1, N_JOINTS)
    eps = 1e-6
    numeric = np.stack([(observables(x + eps * e) - observables(x - eps * e)) / (2 * eps)
                        for e in np.eye(N_JOINTS)], -1)
    np.testing.assert_allclose(observables_jacobian(x), numeric, atol=1e-8)


def test_exact_recovery_of_an_affine_system_through_the_identity_observables():
    """y = A x + b: the identity block of K is A, the constant observable (c = 0) carries b, the rest is 0."""
    rng = np.random.default_rng(2)
    A = rng.normal(0, 0.3, (N_JOINTS, N_JOINTS))
    b = rng.normal(0, 0.1, N_JOINTS)
    x = rng.uniform(0, 1, (3000, N_JOINTS))
    K = fit_edmd(x, x @ A.T + b, ridge=0.0)
    np.testing.assert_allclose(K[:N_JOINTS, :N_JOINTS], A, atol=1e-8)
    np.testing.assert_allclose(K[:N_JOINTS, N_JOINTS], b, atol=1e-8)
    np.testing.assert_allclose(K[:N_JOINTS, N_JOINTS + 1:], 0.0, atol=1e-8)
    # the Fourier rows of K map Psi(x) onto Psi(y) as well as least squares can
    assert K.shape == (N_OBSERVABLES, N_OBSERVABLES)


def test_ridge_is_the_closed_form():
    rng = np.random.default_rng(3)
    x, y = rng.uniform(0, 1, (400, N_JOINTS)), rng.uniform(0, 1, (400, N_JOINTS))
    ridge = 1e-3
    px, py = observables(x), observables(y)
    expected = np.linalg.solve(px.T @ px + ridge * len(x) * np.eye(N_OBSERVABLES), px.T @ py).T
    np.testing.assert_allclose(fit_edmd(x, y, ridge), expected, atol=1e-9)


def test_paper_rotations_cover_every_direction_twice():
    phi, count = projection_directions(rotation_angles(24, 15.0))
    assert len(phi) == 24 and np.all(count == 2)
    phi, count = projection_directions(rotation_angles(5, 10.0))  # no full circle: nothing shared
    assert len(phi) == 10 and np.all(count == 1)


def test_fit_equals_the_materialised_augmented_least_squares(pairs, small_koopman_config):
    """The fit's shortcuts (z rows weighted, shared projection directions) give the same K as stacking
    every rotated copy of every pair, for the paper's 24 x 15 deg and for an uneven set of angles."""
    sub = pairs.of(0)
    sub = KoopmanPairs(sub.x_m[::7], sub.y_m[::7], sub.activity[::7])
    for rotations, step in ((24, 15.0), (3, 50.0)):
        config = replace(small_koopman_config, rotations=rotations, rotation_step_deg=step, min_pairs=1)
        prior = fit_koopman(sub, config, "t")
        xs, ys = [], []
        for angle in rotation_angles(rotations, step):
            x, y = sub.rotated(angle)
            xs.append(prior.normalisation.forward(x, np.zeros(3)))
            ys.append(prior.normalisation.forward(y, np.zeros(3)))
        x, y = (np.swapaxes(np.concatenate(v), 1, 2).reshape(-1, N_JOINTS) for v in (xs, ys))
        assert x.min() >= -1e-12 and x.max() <= 1 + 1e-12  # c_min, c_max span the augmented set
        np.testing.assert_allclose(prior.K[0], fit_edmd(x, y, config.ridge), atol=1e-7)
        assert prior.fitted[0] and not prior.fitted[1:].any()
