"""The EKF initial guess: both backends agree, it tracks simulated truth, gates outliers, skips gaps."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from fusion.ekf import FULL, NONE, PIXELS, build_filter, constant_velocity, measurement_model, run_ekf, scale_depth
from fusion.inputs import FusionInputs
from pipeline.core.config import EkfConfig
from pipeline.core.errors import InputError

CONFIG = EkfConfig()


@pytest.fixture(scope="module")
def walk(sim):
    """60 keyframes of walking 2-4 m from the camera."""
    inputs, truth = sim.simulate()
    return sim.window(inputs, truth, 100, 160)


def test_backends_agree(walk):
    inputs, _ = walk
    vectorised = run_ekf(inputs, CONFIG)
    reference = run_ekf(inputs, replace(CONFIG, backend="filterpy"))
    np.testing.assert_allclose(vectorised.joints_m, reference.joints_m, atol=1e-9)
    np.testing.assert_allclose(vectorised.joint_sigma_m, reference.joint_sigma_m, atol=1e-9)
    np.testing.assert_array_equal(vectorised.update, reference.update)
    assert vectorised.backend == "vectorised" and reference.backend == "filterpy"


def test_tracks_truth_and_smoothing_helps(walk):
    inputs, truth = walk
    smoothed = run_ekf(inputs, CONFIG)
    filtered = run_ekf(inputs, replace(CONFIG, smooth=False))
    err_s = np.linalg.norm(smoothed.joints_m - truth.joints_m, axis=-1)
    err_f = np.linalg.norm(filtered.joints_m - truth.joints_m, axis=-1)
    assert np.median(err_s) < 0.04 and np.median(err_s) < np.median(err_f)
    assert smoothed.joints_m.shape == (60, 7, 3) and smoothed.R_world_link.shape == (60, 6, 3, 3)
    np.testing.assert_allclose(smoothed.lengths_m, truth.lengths_m, atol=0.06)
    np.testing.assert_allclose(smoothed.root_m, smoothed.joints_m[:, 0])
    assert np.all(smoothed.joint_sigma_m > 0)


def test_gating_rejects_outliers_and_missing_keyframes_are_predicted(walk):
    inputs, truth = walk
    uv, depth = inputs.uv_px.copy(), inputs.depth_m.copy()
    depth[30, 2] += 1.5  # a depth outlier: the pixels are still used
    uv[40, 5] += 150.0  # a pixel outlier: nothing is used
    uv[20:25, 1] = np.nan  # a gap: predict only
    depth[20:25, 1] = np.nan
    result = run_ekf(replace(inputs, uv_px=uv, depth_m=depth), CONFIG)
    assert result.update[30, 2] == PIXELS and result.update[40, 5] == NONE
    assert np.all(result.update[20:25, 1] == NONE)
    clean = run_ekf(inputs, CONFIG)
    assert np.linalg.norm(result.joints_m[30, 2] - clean.joints_m[30, 2]) < 0.05
    assert np.linalg.norm(result.joints_m[40, 5] - clean.joints_m[40, 5]) < 0.05
    assert np.linalg.norm(result.joints_m[22, 1] - truth.joints_m[22, 1]) < 0.1
    assert result.n_rejected >= 1 and result.n_depth_rejected >= 2


def test_restarts_after_consecutive_rejections(walk):
    inputs, _ = walk
    depth = inputs.depth_m.copy()
    depth[10:, 4] += 1.0  # the hip's depth jumps for good: after a few rejections the filter follows it
    result = run_ekf(replace(inputs, depth_m=depth), replace(CONFIG, reinit_after_rejects=3, smooth=False))
    z = result.joints_m[-1, 4] - inputs.camera_pose.t_world_camera_m
    z_cam = (z @ inputs.camera_pose.R_world_camera)[2]
    assert abs(z_cam - depth[-1, 4]) < 0.3
    assert np.all(result.update[-10:, 4] == FULL)


def test_build_filter_makes_a_complete_filter(walk):
    inputs, _ = walk
    h, H = measurement_model(inputs.intrinsics, inputs.camera_pose)
    q = 5.0
    x0 = np.array([3.0, 0.2, 1.0, 0.5, 0.0, 0.0])
    ekf = build_filter(lambda x, dt: constant_velocity(dt, q)[0] @ x, lambda dt: constant_velocity(dt, q)[0],
                       lambda dt: constant_velocity(dt, q)[1], h, H, x0, np.eye(6), {FULL: 16.3, PIXELS: 13.8})
    ekf.step(0.1)
    np.testing.assert_allclose(ekf.x.ravel()[:3], [3.05, 0.2, 1.0])
    z = np.append(h(ekf.x), np.nan)[:3]
    assert ekf.gated_update(z, np.array([2.0, 2.0, 0.01])) == FULL
    z_far = h(ekf.x) + np.array([500.0, 0.0, 0.0])
    assert ekf.gated_update(z_far, np.array([2.0, 2.0, 0.01])) == NONE


def test_scale_depth_and_a_never_seen_joint(walk):
    inputs, truth = walk
    z = scale_depth(inputs)
    z_true = np.median(inputs.camera_pose.to_camera(truth.joints_m)[..., 2], axis=1)
    assert np.all(np.abs(z / z_true - 1.0) < 0.25)
    uv = inputs.uv_px.copy()
    uv[:, 6] = np.nan
    with pytest.raises(InputError, match="l_foot"):
        run_ekf(replace(inputs, uv_px=uv), CONFIG)


def test_inputs_are_validated(walk):
    inputs, _ = walk
    with pytest.raises(InputError, match="uv_px must have shape"):
        replace(inputs, uv_px=inputs.uv_px[:, :6])
    with pytest.raises(InputError, match="strictly increasing"):
        replace(inputs, t_s=inputs.t_s[::-1].copy())
    sigma = inputs.depth_sigma_m.copy()
    sigma[np.isfinite(inputs.depth_m)] = 0.0
    with pytest.raises(InputError, match="depth_sigma_m must be positive"):
        replace(inputs, depth_sigma_m=sigma)
    with pytest.raises(InputError, match=r"depth_pair_mixed must be \(\d+, 3\) booleans"):
        replace(inputs, depth_pair_mixed=np.zeros((len(inputs.t_s), 3)))  # floats
    assert isinstance(inputs, FusionInputs) and not inputs.uv_px.flags.writeable


@pytest.fixture(scope="module")
def occluded(sim):
    """150 keyframes of walking with no keypoint and no depth over 2 s in the middle (out of view)."""
    inputs, truth = sim.simulate()
    inputs, truth = sim.window(inputs, truth, 60, 210)
    uv, depth = inputs.uv_px.copy(), inputs.depth_m.copy()
    uv[50:110], depth[50:110] = np.nan, np.nan
    return replace(inputs, uv_px=uv, depth_m=depth), truth


def test_a_long_gap_is_bridged_and_the_joint_restarts_after_it(occluded):
    inputs, truth = occluded
    result = run_ekf(inputs, CONFIG)
    assert np.all(result.update[50:110] == NONE) and np.all(result.update[110] == FULL)
    gap = np.linalg.norm(result.joints_m[50:110] - truth.joints_m[50:110], axis=-1)
    assert np.max(gap) < 0.6  # the straight line between the two sides: the legs' swing is lost, not the body
    after = np.linalg.norm(result.joints_m[110:] - truth.joints_m[110:], axis=-1)
    assert np.median(after) < 0.05
    lengths = np.linalg.norm(result.joints_m[40:120, 2] - result.joints_m[40:120, 1], axis=-1)  # a thigh still
    assert np.ptp(lengths) < 0.3
    # without the bridge each joint coasts at its last velocity for 2 s: metres off
    coasting = run_ekf(inputs, replace(CONFIG, max_gap_s=10.0))
    assert np.max(np.linalg.norm(coasting.joints_m[50:110] - truth.joints_m[50:110], axis=-1)) > 2 * np.max(gap)
    reference = run_ekf(inputs, replace(CONFIG, backend="filterpy"))
    np.testing.assert_allclose(result.joints_m, reference.joints_m, atol=1e-9)
    np.testing.assert_array_equal(result.update, reference.update)


def test_lengths_come_from_the_keyframes_that_measured_both_ends():
    from fusion.ekf import FULL, NONE, seen_lengths
    from pipeline.core.skeleton import LINKS, N_JOINTS, N_LINKS

    K = 20
    joints = np.zeros((K, N_JOINTS, 3))
    for i, (parent, child) in enumerate(LINKS):  # every link 0.4 m when seen, 0.25 m on the bridged stretch
        joints[:, child] = joints[:, parent] + np.array([0.0, 0.0, -0.4])
    joints[8:14, 3] = joints[8:14, 2] + np.array([0.0, 0.0, -0.25])
    update = np.full((K, N_JOINTS), FULL, np.int8)
    update[8:14, 3] = NONE
    update[:, 6] = NONE  # the left foot never seen: that link keeps the fallback
    lengths = seen_lengths(joints, update, np.full(N_LINKS, 0.33))
    np.testing.assert_allclose(lengths[:5], 0.4)
    assert lengths[5] == 0.33
