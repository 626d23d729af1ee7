"""Our EDMD against pykoopman's on the same observables, data and ridge.

pykoopman is a test-only extra that `make test` installs (the Makefile's CROSSCHECK). Every release pins
numpy <= 1.26, scipy <= 1.11.2 and torch 2.1 in its metadata, so it is installed without its declared
dependencies, beside current ones:

    pip install --no-deps pykoopman==1.2.1
    pip install scikit-learn==1.9.1 pydmd==2025.8.1 derivative==0.6.3 optht==0.2.0 prettytable==3.19.0 \
        lightning==2.6.6

It imports `pkg_resources`, which setuptools >= 81 no longer ships; `_import_pykoopman` lends it a
two-name stand-in for the import only. Without pykoopman these tests skip with that reason.
"""

import importlib.metadata
import importlib.util
import sys
import types

import numpy as np
import pytest

from learning.koopman import FREQUENCIES, N_JOINTS, N_OBSERVABLES, fit_edmd, observables

if importlib.util.find_spec("pykoopman") is None:
    pytest.skip("pykoopman is not installed (test-only extra: pip install --no-deps pykoopman==1.2.1, see the "
                "module docstring)", allow_module_level=True)


def _import_pykoopman():
    """import pykoopman, with a stand-in for the two pkg_resources names it reads its version through."""
    if importlib.util.find_spec("pkg_resources") is not None:
        import pykoopman

        return pykoopman
    shim = types.ModuleType("pkg_resources")

    class DistributionNotFound(Exception):
        pass

    def get_distribution(name):
        try:
            return types.SimpleNamespace(version=importlib.metadata.version(name))
        except importlib.metadata.PackageNotFoundError:
            raise DistributionNotFound(name) from None

    shim.DistributionNotFound, shim.get_distribution = DistributionNotFound, get_distribution
    sys.modules["pkg_resources"] = shim
    try:
        import pykoopman
    finally:
        del sys.modules["pkg_resources"]
    return pykoopman


pk = _import_pykoopman()


def _fourier(c):
    """One pykoopman observable of all 7 variables: cos(pi c^T x)."""
    def f(x0, x1, x2, x3, x4, x5, x6):
        return np.cos(np.pi * (c[0] * x0 + c[1] * x1 + c[2] * x2 + c[3] * x3 + c[4] * x4 + c[5] * x5 + c[6] * x6))
    return f


@pytest.fixture(scope="module")
def rows(pairs, prior):
    """Normalised 7-vector pairs (x, y and z coordinates) of the training walk, 3000 of them."""
    x = prior.normalisation.forward(pairs.x_m, np.zeros(3))
    y = prior.normalisation.forward(pairs.y_m, np.zeros(3))
    xs, ys = (np.swapaxes(v, 1, 2).reshape(-1, N_JOINTS) for v in (x, y))
    keep = np.random.default_rng(0).choice(len(xs), 3000, replace=False)
    return xs[keep], ys[keep]


def _pykoopman(regressor, xs, ys):
    observables_ = pk.observables.CustomObservables([_fourier(c) for c in FREQUENCIES], interaction_only=True)
    model = pk.Koopman(observables=observables_, regressor=regressor)
    model.fit(xs, y=ys)
    return model


def test_same_observables(rows):
    xs, _ = rows
    lib = pk.observables.CustomObservables([_fourier(c) for c in FREQUENCIES]).fit(xs)
    np.testing.assert_allclose(lib.transform(xs), observables(xs), atol=1e-12)
    assert lib.n_output_features_ == N_OBSERVABLES


def test_edmd_predictions_match_pykoopman():
    """Plain EDMD (no ridge) on well-conditioned data: random skeleton coordinates in [0, 1]^7."""
    rng = np.random.default_rng(1)
    xs = rng.uniform(0.0, 1.0, (2000, N_JOINTS))
    ys = np.clip(xs + 0.05 * np.sin(3.0 * xs[:, ::-1]) + 0.01 * rng.normal(size=xs.shape), 0.0, 1.0)
    model = _pykoopman(pk.regression.EDMD(svd_rank=N_OBSERVABLES), xs, ys)
    K = fit_edmd(xs, ys, ridge=0.0)
    np.testing.assert_allclose(model.predict(xs), observables(xs) @ K[:N_JOINTS].T, atol=1e-8)


def test_ridge_predictions_match_pykoopman_on_gait(rows):
    """On gait data (ill-conditioned observables) with the ridge: pykoopman's PyDMD regressor with Tikhonov
    weight lam |Psi_X|_F is our ridge with lam = ridge n / |Psi_X|_F."""
    from pydmd import DMD

    xs, ys = rows
    ridge = 1e-6
    lam = ridge * len(xs) / np.linalg.norm(observables(xs))
    regressor = pk.regression.PyDMDRegressor(DMD(svd_rank=-1), tikhonov_regularization=lam)
    model = _pykoopman(regressor, xs, ys)
    K = fit_edmd(xs, ys, ridge=ridge)
    np.testing.assert_allclose(model.predict(xs).real, observables(xs) @ K[:N_JOINTS].T, atol=1e-7)


def test_ridge_matches_sklearn(rows):
    sklearn = pytest.importorskip("sklearn.linear_model", reason="scikit-learn is not installed")
    xs, ys = rows
    ridge = 1e-4
    reference = sklearn.Ridge(alpha=ridge * len(xs), fit_intercept=False).fit(observables(xs), observables(ys))
    np.testing.assert_allclose(fit_edmd(xs, ys, ridge), reference.coef_, atol=1e-8)
