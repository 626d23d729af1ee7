"""Kinematics Jacobians and the per-block Huber residual against numerical derivatives."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from fusion.kinematics import (
    LENGTH_COLS, ROOT_COLS, TANGENT_DIM, block_threshold, camera_measurement, chi2_cdf, chi2_ppf, huber_residual,
    keyframe_joints, rotation_cols, so3_exp, so3_log, state_jacobian,
)
from pipeline.core.records import CameraIntrinsics, CameraPose
from pipeline.core.skeleton import fk_jacobians, forward_kinematics


def random_state(rng, T=4):
    root = rng.normal(size=(T, 3))
    R = Rotation.random(T * 6, random_state=rng).as_matrix().reshape(T, 6, 3, 3)
    return root, R, rng.uniform(0.1, 0.5, 6)


def test_state_jacobian_matches_the_skeleton_jacobians():
    root, R, lengths = random_state(np.random.default_rng(0))
    J = state_jacobian(R, lengths)
    assert J.shape == (4, 21, TANGENT_DIM)
    d_rot, d_len = fk_jacobians(R, lengths)
    np.testing.assert_allclose(J[:, :, ROOT_COLS], np.broadcast_to(np.tile(np.eye(3), (7, 1)), (4, 21, 3)))
    for link in range(6):
        np.testing.assert_allclose(J[:, :, rotation_cols(link)], d_rot[:, :, :, link, :].reshape(4, 21, 3))
    np.testing.assert_allclose(J[:, :, LENGTH_COLS], d_len.reshape(4, 21, 6))
    np.testing.assert_allclose(state_jacobian(R[0], lengths), J[0])
    np.testing.assert_allclose(keyframe_joints(root[0], R[0], lengths), forward_kinematics(root, R, lengths)[0])


def test_camera_measurement_jacobian():
    intr = CameraIntrinsics(848, 480, 424.0, 420.0, 424.0, 240.0)
    R = Rotation.from_euler("xyz", [-95, 3, -88], degrees=True).as_matrix()
    pose = CameraPose(R, np.array([0.1, -0.2, 1.0]))
    p = pose.to_world(np.array([[0.3, -0.2, 3.0], [-1.0, 0.5, 8.0]]))
    h, H = camera_measurement(p, intr, pose)
    np.testing.assert_allclose(h[:, :2], intr.project(pose.to_camera(p)))
    np.testing.assert_allclose(h[:, 2], [3.0, 8.0])
    eps = 1e-6
    for a in range(3):
        step = np.zeros(3)
        step[a] = eps
        numeric = (camera_measurement(p + step, intr, pose)[0] - camera_measurement(p - step, intr, pose)[0])
        numeric /= 2 * eps
        np.testing.assert_allclose(H[:, :, a], numeric, rtol=1e-6, atol=1e-6)


@settings(max_examples=40, deadline=None)
@given(st.lists(st.floats(-10, 10), min_size=3, max_size=3), st.floats(0.5, 3.0))
def test_huber_residual_is_the_square_root_of_the_huber_loss(values, k):
    e = np.array(values)
    r, J = huber_residual(e[None], k)
    s = np.linalg.norm(e)
    kd = block_threshold(k, 3)
    rho = 0.5 * s * s if s <= kd else kd * s - 0.5 * kd * kd
    assert 0.5 * r[0] @ r[0] == pytest.approx(rho, rel=1e-9, abs=1e-12)
    eps = 1e-6
    if abs(s - kd) > 1e-4 and s > 1e-3:
        def r_of(v):
            return huber_residual(v[None], k)[0][0]

        numeric = np.stack([(r_of(e + eps * d) - r_of(e - eps * d)) / (2 * eps) for d in np.eye(3)], axis=1)
        np.testing.assert_allclose(J[0], numeric, atol=1e-6)


def test_huber_off_is_the_identity():
    e = np.array([[3.0, -4.0]])
    r, J = huber_residual(e, 0.0)
    np.testing.assert_array_equal(r, e)
    np.testing.assert_array_equal(J[0], np.eye(2))


def test_so3_exp_log_round_trip():
    w = np.random.default_rng(1).normal(size=(5, 2, 3))
    w = w / np.linalg.norm(w, axis=-1, keepdims=True) * 0.9
    np.testing.assert_allclose(so3_log(so3_exp(w)), w, atol=1e-12)


def test_chi_square_functions_equal_scipy_stats():
    from scipy.stats import chi2

    for dof in (1, 2, 3, 6):
        for x in (0.01, 1.809, 7.8, 40.0):
            assert chi2_cdf(x, dof) == pytest.approx(chi2.cdf(x, dof), rel=1e-12, abs=1e-300)
        for q in (0.001, 0.5, 0.999):
            assert chi2_ppf(q, dof) == pytest.approx(chi2.ppf(q, dof), rel=1e-10)


def test_block_thresholds_keep_the_scalar_tail_probability():
    from scipy.stats import chi2

    assert block_threshold(1.345, 1) == 1.345 and block_threshold(0.0, 3) == 0.0
    tail = chi2.sf(1.345**2, 1)
    for d in (2, 3):
        assert chi2.sf(block_threshold(1.345, d) ** 2, d) == pytest.approx(tail)
    assert 1.8 < block_threshold(1.345, 2) < 1.9 and 2.2 < block_threshold(1.345, 3) < 2.25
