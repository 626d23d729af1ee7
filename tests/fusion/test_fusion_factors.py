"""Every factor: zero error at ground truth, analytic Jacobians equal numerical ones, the no-Jacobian path."""

from __future__ import annotations

from dataclasses import replace

import gtsam
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from fusion import factors as fa
from fusion.kinematics import block_threshold
from fusion.prior import CentredLinearPrior, ConstantPositionPrior, ConstantVelocityPrior
from pipeline.core.config import GraphConfig
from pipeline.core.records import frame_steps
from pipeline.core.skeleton import CENTRE_JOINT, forward_kinematics

CONFIG = GraphConfig()


@pytest.fixture(scope="module")
def walk(sim):
    """Three walking keyframes ~3 m from the camera: inputs and truth."""
    inputs, truth = sim.simulate()
    return sim.window(inputs, truth, 200, 203)


def truth_values(truth, ks=(0, 1, 2), progression: float = 1.0) -> gtsam.Values:
    values = gtsam.Values()
    for k in ks:
        fa.insert_keyframe(values, k, truth.joints_m[k, 0], truth.R_world_link[k])
    values.insert(fa.LENGTHS_KEY, np.array(truth.lengths_m, dtype=float))
    values.insert(fa.PROGRESSION_KEY, np.array([progression]))
    return values


def exact_camera(inputs, truth, k):
    """The camera measurement of keyframe k made exactly from truth (nothing missing)."""
    p_c = inputs.camera_pose.to_camera(truth.joints_m[k])
    uv = inputs.intrinsics.project(p_c)
    return replace(inputs, uv_px=np.broadcast_to(uv, inputs.uv_px.shape).copy(),
                   depth_m=np.broadcast_to(p_c[:, 2], inputs.depth_m.shape).copy())


def check_three_ways(jac, factor, values, rng, atol=1e-6):
    assert factor.error(values) == pytest.approx(0.0, abs=1e-12)  # zero at truth
    moved = jac.perturb(values, rng)
    jac.assert_match(factor, moved, atol=atol)
    r = factor.whitenedError(moved)  # the no-Jacobian path
    assert np.all(np.isfinite(r)) and factor.error(moved) > 0
    np.testing.assert_allclose(factor.error(moved), 0.5 * r @ r, rtol=1e-9)


def test_camera_factor(walk, jac):
    inputs, truth = walk
    exact = exact_camera(inputs, truth, 0)
    camera = fa.Camera(inputs.intrinsics, inputs.camera_pose)
    factor = fa.camera_factor(0, fa.camera_measurement_at(exact, 0, CONFIG), camera)
    check_three_ways(jac, factor, truth_values(truth), np.random.default_rng(0))


def test_camera_factor_robust_tail_and_missing_joints(walk, jac):
    """Real measurements (large residuals beyond the Huber threshold) and missing joints: zero rows."""
    inputs, truth = walk
    uv = inputs.uv_px.copy()
    uv[0, 2] = np.nan
    uv[0, 5] += 80.0  # an outlier far in the Huber tail
    depth = inputs.depth_m.copy()
    depth[0, 4] = np.nan
    depth[0, 2] = np.nan
    noisy = replace(inputs, uv_px=uv, depth_m=depth)
    camera = fa.Camera(inputs.intrinsics, inputs.camera_pose)
    factor = fa.camera_factor(0, fa.camera_measurement_at(noisy, 0, CONFIG), camera)
    values = jac.perturb(truth_values(truth), np.random.default_rng(1), 0.02)
    r = factor.whitenedError(values).reshape(7, 3)
    assert np.all(r[2] == 0) and r[4, 2] == 0 and np.all(r[4, :2] != 0)
    jac.assert_match(factor, values, atol=1e-5)
    assert factor.linearize(values).jacobian()[0].shape == (21, 3 + 18 + 6)
    # Huber: the cost of the outlier grows linearly, 0.5 |r|^2 = k s - k^2 / 2 for s > k.
    m = fa.camera_measurement_at(noisy, 0, CONFIG)
    s = np.linalg.norm((inputs.intrinsics.project(inputs.camera_pose.to_camera(
        forward_kinematics(values.atPoint3(fa.root_key(0)), np.array(
            [values.atRot3(fa.rot_key(0, i)).matrix() for i in range(6)]), values.atVector(fa.LENGTHS_KEY))))[5]
        - m.uv_px[0, 5]) * m.w_uv[0, 5])
    k = block_threshold(CONFIG.huber_k, 2)
    assert s > k and 0.5 * r[5, :2] @ r[5, :2] == pytest.approx(k * s - 0.5 * k * k, rel=1e-9)


def test_camera_factor_switches_and_behind_camera(walk):
    inputs, truth = walk
    camera = fa.Camera(inputs.intrinsics, inputs.camera_pose)
    off = fa.camera_measurement_at(inputs, 0, replace(CONFIG, use_image=False, use_depth=False))
    factor = fa.camera_factor(0, off, camera)
    values = truth_values(truth)
    assert np.all(factor.whitenedError(values) == 0)
    assert np.all(factor.linearize(values).jacobian()[0] == 0)
    behind = gtsam.Values(values)
    behind.update(fa.root_key(0), np.array([-5.0, 0.0, 1.0]))  # the camera sits at the origin looking +x
    factor = fa.camera_factor(0, fa.camera_measurement_at(inputs, 0, CONFIG), camera)
    assert np.all(factor.whitenedError(behind) == 0)
    A, _ = factor.linearize(behind).jacobian()
    assert A.shape == (21, 27) and np.all(A == 0)


@pytest.mark.parametrize("mode", ["hips_mean", "mean", "keep"])
def test_a_mixed_pair_gives_one_depth_row_on_its_mean(walk, jac, mode):
    """Knee depths 6 cm too near and 6 cm too far (their mean right), the pair marked mixed: `mean` gives the
    right knee's row the pair's mean (zero at truth) and the left knee's none, with exact Jacobians;
    `hips_mean` drops a mixed knee pair's depth; `keep` uses each depth as measured."""
    inputs, truth = walk
    exact = exact_camera(inputs, truth, 0)
    depth = exact.depth_m.copy()
    depth[0, 2] -= 0.06
    depth[0, 5] += 0.06
    mixed = np.zeros((len(depth), 3), bool)
    mixed[0, 1] = True
    measured = replace(exact, depth_m=depth, depth_pair_mixed=mixed)
    camera = fa.Camera(inputs.intrinsics, inputs.camera_pose)
    m = fa.camera_measurement_at(measured, 0, replace(CONFIG, mixed_pairs=mode))
    factor = fa.camera_factor(0, m, camera)
    values = truth_values(truth)
    r = factor.whitenedError(values).reshape(7, 3)
    zero = np.ones((7, 3), bool)
    zero[[2, 5], 2] = False  # only the knees' depths are off (the rest zero but for rounding)
    assert np.all(np.abs(r[zero]) < 1e-9)
    if mode == "keep":
        w = np.sqrt(CONFIG.depth_weight) / inputs.depth_sigma_m[0, [2, 5]]
        np.testing.assert_allclose(r[[2, 5], 2], [0.06 * w[0], -0.06 * w[1]], rtol=1e-6)  # within Huber's k
    else:
        assert r[2, 2] == pytest.approx(0.0, abs=1e-9) and r[5, 2] == 0
        assert m.pair_mixed[0, 1] == (mode == "mean") and (m.w_depth[0, [2, 5]] == 0).all() == (mode == "hips_mean")
    moved = jac.perturb(values, np.random.default_rng(3), 0.02)
    if mode == "mean":  # the row moves with both knees' depths, half each
        z = inputs.camera_pose.to_camera(forward_kinematics(
            moved.atPoint3(fa.root_key(0)), np.array([moved.atRot3(fa.rot_key(0, i)).matrix() for i in range(6)]),
            moved.atVector(fa.LENGTHS_KEY)))[:, 2]
        w_pair = 2 / (1 / m.w_depth[0, 2] + 1 / m.w_depth[0, 5])
        expected = 0.5 * (z[2] + z[5] - depth[0, 2] - depth[0, 5]) * w_pair
        assert abs(expected) < CONFIG.huber_k
        assert factor.whitenedError(moved).reshape(7, 3)[2, 2] == pytest.approx(expected, rel=1e-9)
    jac.assert_match(factor, moved, atol=1e-6)


@pytest.mark.parametrize("foot", [0, 1])
def test_contact_factor(walk, jac, foot):
    _, truth = walk
    values = truth_values(truth, ks=(0,))
    fa.insert_keyframe(values, 1, truth.joints_m[0, 0] + 0.0, truth.R_world_link[0])  # nothing moved
    factor = fa.contact_factor(0, foot, 0.8, CONFIG)
    check_three_ways(jac, factor, values, np.random.default_rng(2 + foot))
    moved = jac.perturb(values, np.random.default_rng(5), 0.2)  # in the Huber tail
    jac.assert_match(factor, moved)


@pytest.mark.parametrize("foot", [0, 1])
def test_contact_factor_in_a_heel_roll(walk, jac, foot):
    """In a heel roll the ankle moves dt (v[0] h + v[1] e_z), h the stance shank's horizontal heading: zero
    there, not where it stays put; the Jacobians (the shank's rotation turns h; the roll velocity's
    columns) match the numerical ones."""
    _, truth = walk
    dt, v = 1 / 30, np.array([0.25, 0.45])
    joint = (3, 6)[foot]
    heading = truth.R_world_link[0, joint - 1][:, 1] * [1, 1, 0]
    assert np.linalg.norm(heading) > 0.9  # the shank is near vertical: its y axis points forward
    motion = dt * (v[0] * heading / np.linalg.norm(heading) + v[1] * np.array([0.0, 0.0, 1.0]))
    values = truth_values(truth, ks=(0,))
    fa.insert_keyframe(values, 1, truth.joints_m[0, 0] + motion, truth.R_world_link[0])  # the ankle rolled
    values.insert(fa.ROLL_KEY, v)
    factor = fa.contact_factor(0, foot, 0.8, CONFIG, roll_dt_s=dt)
    assert fa.ROLL_KEY in factor.keys() and fa.ROLL_KEY not in fa.contact_factor(0, foot, 0.8, CONFIG).keys()
    check_three_ways(jac, factor, values, np.random.default_rng(12 + foot))
    assert fa.contact_factor(0, foot, 0.8, CONFIG).error(values) > 1.0  # held still, the roll is an error
    jac.assert_match(factor, jac.perturb(values, np.random.default_rng(7), 0.2))  # in the Huber tail


def test_koopman_factor_with_a_centred_linear_prior(walk, jac):
    """A random linear map made exact on the true pair: zero at truth, and a non-trivial chain rule."""
    _, truth = walk
    rng = np.random.default_rng(3)
    A = np.eye(21) + 0.1 * rng.normal(size=(21, 21))
    x0, x1 = truth.joints_m[0], truth.joints_m[1]
    foot = x0[CENTRE_JOINT]
    b = (x1 - foot).reshape(-1) - A @ (x0 - foot).reshape(-1)
    prior = CentredLinearPrior(A=np.stack([A, 2 * A]), b=np.stack([b, b]))
    factor = fa.koopman_factor(0, prior, 0, CONFIG)
    check_three_ways(jac, factor, truth_values(truth, ks=(0, 1)), rng)
    assert fa.koopman_factor(0, prior, 1, CONFIG).error(truth_values(truth, ks=(0, 1))) > 0  # activity matters


def test_koopman_factor_progression_scale(walk, jac):
    """A prior exact on the true pair once its predicted horizontal centroid step is scaled by s = 1.25:
    zero there, not at s = 1; the scale's Jacobian column matches the numerical one; without a
    progression sigma the factor has no scale key and is the paper's (s = 1)."""
    _, truth = walk
    rng = np.random.default_rng(6)
    A = np.eye(21) + 0.1 * rng.normal(size=(21, 21))
    x0, x1 = truth.joints_m[0], truth.joints_m[1]
    foot = x0[CENTRE_JOINT]
    pi = fa.PROGRESSION_MATRIX
    step = np.linalg.solve(np.eye(21) + 0.25 * pi, (x1 - x0).reshape(-1))  # xhat - x0 for s = 1
    assert np.linalg.norm(pi @ (x1 - x0).reshape(-1)) > 0.02  # the pair does progress
    np.testing.assert_allclose(fa.progression_steps(x0[None], x1[None]).reshape(-1), pi @ (x1 - x0).reshape(-1))
    b = (x0 - foot).reshape(-1) + step - A @ (x0 - foot).reshape(-1)
    prior = CentredLinearPrior(A=A[None], b=b[None])
    factor = fa.koopman_factor(0, prior, 0, CONFIG)
    assert fa.PROGRESSION_KEY in factor.keys()
    check_three_ways(jac, factor, truth_values(truth, ks=(0, 1), progression=1.25), rng)
    assert factor.error(truth_values(truth, ks=(0, 1))) > 0.01
    plain = fa.koopman_factor(0, prior, 0, replace(CONFIG, koopman_progression_sigma=0.0))
    assert fa.PROGRESSION_KEY not in plain.keys()
    assert plain.error(truth_values(truth, ks=(0, 1), progression=1.25)) == pytest.approx(
        factor.error(truth_values(truth, ks=(0, 1))), rel=1e-12)


def _pair(truth, a: int, b: int, progression: float = 1.0) -> gtsam.Values:
    """Keyframes 0 and 1 of the values at truth keyframes a and b (the frames between dropped)."""
    values = gtsam.Values()
    for k, t in enumerate((a, b)):
        fa.insert_keyframe(values, k, truth.joints_m[t, 0], truth.R_world_link[t])
    values.insert(fa.LENGTHS_KEY, np.array(truth.lengths_m, dtype=float))
    values.insert(fa.PROGRESSION_KEY, np.array([progression]))
    return values


def test_frame_steps_count_frame_periods():
    t = np.array([0.0, 1, 2, 4, 5, 8, 9, 10.4, 11, 12]) / 30  # periods 1 1 2 1 3 1 1.4 0.6 1, median 1
    np.testing.assert_array_equal(frame_steps(t), [1, 1, 2, 1, 3, 1, 1, 1, 1])
    np.testing.assert_array_equal(frame_steps(1000 + t), [1, 1, 2, 1, 3, 1, 1, 1, 1])
    assert len(frame_steps(t[:1])) == 0


@pytest.mark.parametrize("steps", [2, 3])
def test_koopman_factor_over_dropped_frames(walk, jac, steps):
    """Across `steps` frame periods the map is iterated `steps` times and weighs 1/steps: a prior that moves
    every joint by a constant b per step, b a `steps`-th of the true motion, is exact there (and not in
    one step); with a random linear prior the residual is the iterated prediction's, and the chain rule
    of the Jacobian matches the numerical one (keyframes 0 and 2 of the walk stand for both ends)."""
    _, truth = walk
    x0, xn = truth.joints_m[0], truth.joints_m[2]
    b = ((xn - x0) / steps).reshape(-1)
    drift = CentredLinearPrior(A=np.eye(21)[None], b=b[None])
    values = _pair(truth, 0, 2)
    check_three_ways(jac, fa.koopman_factor(0, drift, 0, CONFIG, steps=steps), values, np.random.default_rng(7))
    assert fa.koopman_factor(0, drift, 0, CONFIG).error(values) > 0.1
    rng = np.random.default_rng(8)
    A = np.eye(21) + 0.05 * rng.normal(size=(21, 21))
    prior = CentredLinearPrior(A=A[None], b=(0.01 * rng.normal(size=21))[None])
    plain = replace(CONFIG, robust_loss="none", koopman_progression_sigma=0.0)
    factor = fa.koopman_factor(0, prior, 0, plain, steps=steps)
    xhat = x0
    for _ in range(steps):
        xhat = prior.predict(xhat, 0)
    weight = np.sqrt(plain.koopman_weight) / plain.koopman_sigma_m / steps
    np.testing.assert_allclose(factor.whitenedError(values), weight * (xhat - xn).reshape(-1), rtol=1e-9)
    jac.assert_match(fa.koopman_factor(0, prior, 0, CONFIG, steps=steps), _pair(truth, 0, 2, 1.2), atol=1e-6)


def test_koopman_rows_across_a_gap_are_zero(walk):
    """A pair more than MAX_KOOPMAN_STEPS periods apart has zero rows (it gets no factor; the batch's
    error sum must not count it); the other pairs are as they are alone."""
    _, truth = walk
    rng = np.random.default_rng(12)
    prior = CentredLinearPrior(A=(np.eye(21) + 0.05 * rng.normal(size=(21, 21)))[None], b=np.zeros((1, 21)))
    x = truth.joints_m
    Jx = rng.normal(size=(3, 21, 27))
    steps = np.array([2, fa.MAX_KOOPMAN_STEPS + 1])
    r, J0, J1, _ = fa.koopman_residuals(prior, np.zeros(2, int), 50.0, 1.345, x[:2], x[1:], Jx[:2], Jx[1:],
                                        steps=steps)
    assert np.all(r[1] == 0) and np.all(J0[1] == 0) and np.all(J1[1] == 0)
    alone = fa.koopman_residuals(prior, np.zeros(1, int), 50.0, 1.345, x[:1], x[1:2], Jx[:1], Jx[1:2],
                                 steps=steps[:1])
    np.testing.assert_allclose(r[0], alone[0][0], rtol=1e-12)
    np.testing.assert_allclose(J0[0], alone[1][0], rtol=1e-12)
    assert np.any(r[0] != 0)


def test_koopman_factor_constant_position(walk, jac):
    _, truth = walk
    values = truth_values(truth, ks=(0,))
    fa.insert_keyframe(values, 1, truth.joints_m[0, 0], truth.R_world_link[0])
    factor = fa.koopman_factor(0, ConstantPositionPrior(), 0, CONFIG)
    check_three_ways(jac, factor, values, np.random.default_rng(4))


def test_koopman_factor_refuses_a_misshapen_prior(walk):
    _, truth = walk

    class Bad:
        def predict(self, x, activity):
            return x

        def jacobian(self, x, activity):
            return np.eye(20)

    factor = fa.koopman_factor(0, Bad(), 0, CONFIG)
    values = truth_values(truth, ks=(0, 1))
    factor.whitenedError(values)  # the error alone does not need the Jacobian
    with pytest.raises(ValueError, match="jacobian returned shape"):
        factor.linearize(values)


def test_imu_factor_and_priors(walk, jac):
    _, truth = walk
    values = truth_values(truth, ks=(0, 1))
    R = truth.R_world_link
    rng = np.random.default_rng(6)
    delta = R[0, 1].T @ R[1, 1]
    check_three_ways(jac, fa.imu_factor(0, 1, delta, 0.01, 0.0), values, rng)
    robust = fa.imu_factor(0, 1, delta, 0.01, 1.345)
    assert robust.error(values) == pytest.approx(0.0, abs=1e-12)
    assert np.isfinite(robust.error(jac.perturb(values, rng)))
    check_three_ways(jac, fa.length_prior(truth.lengths_m, 0.05), values, rng)
    for f in fa.keyframe_prior(0, truth.joints_m[0, 0], R[0], 0.5, 0.5):
        check_three_ways(jac, f, values, rng)
    for f in fa.rotation_anchor(0, R[0], 1.0, tilt_sigma_rad=10.0):
        check_three_ways(jac, f, values, rng)


def test_rotation_anchor_weighs_twist_and_tilt_apart(walk):
    """The anchor's twist about the link axis has sigma_rad, the tilts of the link's direction tilt_sigma_rad."""
    _, truth = walk
    R = truth.R_world_link[0]
    (anchor,) = fa.rotation_anchor(0, R, 0.5, links=[2], tilt_sigma_rad=5.0)
    for axis, sigma in ((2, 0.5), (0, 5.0), (1, 5.0)):
        values = gtsam.Values()
        values.insert(fa.rot_key(0, 2), gtsam.Rot3(R[2] @ Rotation.from_rotvec(0.2 * np.eye(3)[axis]).as_matrix()))
        assert anchor.error(values) == pytest.approx(0.5 * (0.2 / sigma) ** 2, rel=1e-9)


# --- IMU preprocessing --------------------------------------------------------------------------------


def quiet_imus():
    """Noise- and bias-free simulated IMUs (with misalignment and clock offset) on the camera clock."""
    from pipeline.core.config import ImuConfig, SimulatorConfig
    from pipeline.core.records import ImuStream
    from pipeline.simulator.clinical import simulate_motion
    from pipeline.simulator.imu import simulate_imus
    from pipeline.simulator.motion import draw_participant

    cfg = SimulatorConfig()
    quiet = ImuConfig(gyro_noise_density_deg_s_rt_hz=0.0, gyro_bias_deg_h=0.0, gyro_bias_walk_deg_s_rt_s=0.0)
    sim = simulate_motion("10mwt", draw_participant(1, cfg.gait), cfg.camera, np.random.default_rng(0))
    streams, imu_truth = simulate_imus(sim.body, quiet, np.random.default_rng(1))
    streams = tuple(ImuStream(s.sensor, s.t_s + imu_truth.clock_offset_s, s.gyro_rad_s, s.acc_m_s2) for s in streams)
    return sim.body.every(20), streams, imu_truth


def test_integrated_gyro_matches_the_true_link_rotations():
    frames, streams, imu_truth = quiet_imus()
    K = 200
    for s, stream in enumerate(streams):
        link = imu_truth.links[s]
        delta_s, covered = fa.integrate_gyro(stream, frames.t_s[:K], np.zeros(3))
        X = imu_truth.R_link_sensor[s]
        R = frames.R_world_link[:K, link]
        truth = np.swapaxes(R[:-1], -1, -2) @ R[1:]
        error = Rotation.from_matrix(np.swapaxes(truth, -1, -2) @ X @ delta_s @ X.T).magnitude()
        assert covered[1:].all() and not covered[0] or covered.all()
        assert np.max(error[covered]) < 3e-3  # zero-order hold over split IMU intervals


def test_mounting_calibration_recovers_the_misalignment():
    frames, streams, imu_truth = quiet_imus()
    for s, stream in enumerate(streams):
        delta_s, covered = fa.integrate_gyro(stream, frames.t_s, np.zeros(3))
        R = frames.R_world_link[:, imu_truth.links[s]]
        k = np.flatnonzero(covered)
        X, rms, used = fa.calibrate_mounting(delta_s[k], np.swapaxes(R[k], -1, -2) @ R[k + 1], min_angle_rad=0.02)
        angle = Rotation.from_matrix(X.T @ imu_truth.R_link_sensor[s]).magnitude()
        assert used > 100 and np.rad2deg(angle) < 0.2 and rms < 5e-3


def test_mounting_calibration_needs_rotation():
    with pytest.raises(ValueError, match="need 3"):
        fa.calibrate_mounting(np.broadcast_to(np.eye(3), (10, 3, 3)), np.broadcast_to(np.eye(3), (10, 3, 3)))


def test_gyro_bias_from_still_periods():
    from pipeline.core.records import ImuStream

    rng = np.random.default_rng(7)
    t = np.arange(0, 6.0, 1 / 120)
    bias = np.array([0.01, -0.02, 0.005])
    gyro = bias + 0.005 * rng.standard_normal((len(t), 3))
    moving = (t > 2) & (t < 4)
    gyro[moving] += np.sin(6 * t[moving])[:, None] * np.array([2.0, 0.5, 0.1])
    stream = ImuStream("r_thigh", t, gyro, np.zeros_like(gyro))
    estimate = fa.gyro_bias_from_still(stream, 0.5, 0.05)
    np.testing.assert_allclose(estimate, bias, atol=1e-3)
    assert fa.gyro_bias_from_still(ImuStream("r_thigh", t[moving], gyro[moving], gyro[moving]), 0.5, 0.05) is None


def test_mounting_calibration_needs_gravity_for_planar_motion():
    """Rotations about one axis leave X free about it; gravity directions pin it down."""
    rng = np.random.default_rng(8)
    X = Rotation.from_rotvec([0.1, -0.2, 0.15]).as_matrix()
    axis = np.array([1.0, 0.05, 0.0]) / np.linalg.norm([1.0, 0.05, 0.0])  # flexion about the link x axis
    delta_l = Rotation.from_rotvec(rng.uniform(-0.5, 0.5, (200, 1)) * axis).as_matrix()
    delta_s = X.T @ delta_l @ X
    delta_l_noisy = Rotation.from_rotvec(rng.normal(0, 0.02, (200, 3))).as_matrix() @ delta_l
    g_l = Rotation.from_rotvec(rng.normal(0, 0.3, (50, 3))).apply([0.0, 0.0, -1.0])  # standing: link z down
    g_s = g_l @ X  # X^T g_l
    with_gravity, _, _ = fa.calibrate_mounting(delta_s, delta_l_noisy, gravity_sensor=g_s, gravity_link=g_l)
    assert Rotation.from_matrix(with_gravity.T @ X).magnitude() < np.deg2rad(1.0)


def test_keyframe_gravity_reads_the_accelerometer_at_rest():
    from pipeline.core.records import ImuStream

    t = np.arange(0, 2.0, 1 / 120)
    acc = np.tile([0.0, 9.81, 0.0], (len(t), 1))
    acc[t > 1.0] += [4.0, 0.0, 0.0]  # moving
    stream = ImuStream("r_shank", t, np.zeros_like(acc), acc)
    g, quiet = fa.keyframe_gravity(stream, np.arange(0.1, 1.9, 1 / 30), 0.3, 0.3)
    assert quiet[:20].all() and not quiet[-20:].any()
    np.testing.assert_allclose(g[:20], np.tile([0.0, 1.0, 0.0], (20, 1)), atol=1e-12)


def test_keyframe_specific_force_is_the_second_difference_of_the_positions():
    """A sensor that moves and turns: the accelerometer's triangle-weighted mean, turned into the sensor's frame
    at t_k by the gyro, equals the second difference of its positions over +-H plus g in that frame (the
    sensor as its own link); near the stream's ends, where the window leaves it, neither is defined."""
    from fusion.kinematics import so3_log
    from pipeline.core.records import ImuStream

    def position(t):
        return np.stack([1.2 * t + 0.05 * np.sin(11 * t), 0.03 * np.cos(7 * t), 0.9 + 0.02 * np.sin(13 * t)], 1)

    def rotation(t):
        return Rotation.from_rotvec(np.stack([0.6 * np.sin(6 * t), 0.2 * np.cos(4 * t), 0.3 * np.sin(2 * t)], 1)
                                    ).as_matrix()

    t = np.arange(0.0, 3.0, 1e-3)
    acc_world = np.stack([-6.05 * np.sin(11 * t), -1.47 * np.cos(7 * t), -3.38 * np.sin(13 * t) + fa.GRAVITY_M_S2], 1)
    R = rotation(t)
    gyro = so3_log(np.swapaxes(R[:-1], -1, -2) @ R[1:]) / 1e-3  # zero-order hold: the chain gives R exactly
    stream = ImuStream("r_thigh", t, np.vstack([gyro, gyro[-1]]), np.einsum("kji,kj->ki", R, acc_world))
    t_s = np.arange(0.105, 2.85, 1 / 30)
    measured, seen = fa.keyframe_specific_force(stream, t_s, np.zeros(3), 0.2)
    predicted, defined = fa.link_specific_force(t_s, position(t_s), rotation(t_s), 0.2)
    inside_stream = (t_s > 0.2) & (t_s < t[-1] - 0.2)  # no keyframe within 2 ms of these bounds
    inside_keyframes = (t_s > t_s[0] + 0.2 - 1e-3) & (t_s < t_s[-1] - 0.2 + 1e-3)  # +-H: 6 keyframes
    assert np.array_equal(seen, inside_stream) and np.array_equal(defined, inside_keyframes)
    both = seen & defined
    np.testing.assert_allclose(measured[both], predicted[both], atol=0.05)  # the frame of the sample nearest t_k
    assert np.ptp(predicted[both] - rotation(t_s)[both, 2, :] * fa.GRAVITY_M_S2, axis=0).max() > 5.0  # not g alone


def test_mounting_from_the_specific_force_where_nothing_is_quiet(sim):
    """Five seconds of walking with no quiet keyframe: gravity alone leaves the mounting free about the
    flexion axis (tens of degrees off), the specific force at every keyframe pins it."""
    from pipeline.core.skeleton import LINKS

    inputs, truth = sim.window(*sim.simulate(), 75, 225)
    free = replace(CONFIG, calibration_force_window_s=0.0)
    worst_free = 0.0
    for s, imu in enumerate(inputs.imus):
        quiet = fa.keyframe_gravity(imu.stream, inputs.t_s, CONFIG.calibration_quiet_acc_m_s2,
                                    CONFIG.calibration_quiet_gyro_rad_s)[1]
        assert quiet.sum() < CONFIG.calibration_min_quiet_keyframes
        parent, child = LINKS[imu.link]
        midpoint = 0.5 * (truth.joints_m[:, parent] + truth.joints_m[:, child])
        cal = fa.calibrate_imu(imu, inputs.t_s, truth.R_world_link, CONFIG, None, midpoint)
        assert Rotation.from_matrix(cal.R_link_sensor.T @ truth.imu.R_link_sensor[s]).magnitude() < np.deg2rad(1.0)
        gravity_only = fa.calibrate_imu(imu, inputs.t_s, truth.R_world_link, free, None, midpoint)
        worst_free = max(worst_free, Rotation.from_matrix(gravity_only.R_link_sensor.T @ truth.imu.R_link_sensor[s]
                                                          ).magnitude())
    assert worst_free > np.deg2rad(10.0)


def test_an_imu_gap_leaves_its_keyframe_intervals_uncovered(sim):
    """NaN samples (perception's IMU gap, 1 s here) are missing samples: the keyframe intervals that touch
    them are not covered and hold the identity, every other interval integrates exactly as without the
    gap, and the calibration ignores the gap (bias, mounting and gravity as on the clean stream)."""
    inputs, truth = sim.simulate()
    t = inputs.t_s
    start, stop = t[300] + 0.01, t[300] + 1.01
    gapped = sim.with_imu_gap(inputs, start, stop)
    touching = (t[1:] > start) & (t[:-1] < stop)
    for s, (imu, holed) in enumerate(zip(inputs.imus, gapped.imus, strict=True)):
        assert np.isnan(holed.stream.gyro_rad_s).any()
        clean, clean_covered = fa.integrate_gyro(imu.stream, t, np.zeros(3))
        delta, covered = fa.integrate_gyro(holed.stream, t, np.zeros(3))
        assert np.isfinite(delta).all() and not covered[touching].any()
        lost = clean_covered & ~covered & ~touching
        assert lost.sum() <= 1  # the last sample before the gap holds until the gap starts
        np.testing.assert_array_equal(delta[covered], clean[covered])
        np.testing.assert_array_equal(delta[~covered], np.broadcast_to(np.eye(3), delta[~covered].shape))
        cal = fa.calibrate_imu(holed, t, truth.R_world_link, CONFIG)
        assert np.array_equal(cal.covered, covered) and np.isfinite(cal.delta_R_link).all()
        assert np.linalg.norm(cal.gyro_bias_rad_s - truth.imu.gyro_bias_mean_rad_s[s]) < 0.01
        assert Rotation.from_matrix(cal.R_link_sensor.T @ truth.imu.R_link_sensor[s]).magnitude() < np.deg2rad(2.0)
    g_clean, quiet_clean = fa.keyframe_gravity(inputs.imus[0].stream, t, 0.3, 0.3)
    g, quiet = fa.keyframe_gravity(gapped.imus[0].stream, t, 0.3, 0.3)
    after = t > stop + 0.1
    np.testing.assert_allclose(g[after], g_clean[after])  # NaN stays inside the gap
    assert np.array_equal(quiet[after], quiet_clean[after]) and np.isfinite(g[quiet]).all()
    f_clean, seen_clean = fa.keyframe_specific_force(inputs.imus[0].stream, t, np.zeros(3), 0.2)
    f, seen = fa.keyframe_specific_force(gapped.imus[0].stream, t, np.zeros(3), 0.2)
    ts, finite = gapped.imus[0].stream.t_s, np.isfinite(gapped.imus[0].stream.gyro_rad_s).all(axis=1)
    edges = ts[finite & (ts < start)].max(), ts[finite & (ts >= stop)].min()  # the samples either side
    overlaps = (t + 0.2 > edges[0]) & (t - 0.2 < edges[1])  # windows that meet the gap
    assert not seen[overlaps].any() and np.array_equal(seen[~overlaps], seen_clean[~overlaps])
    np.testing.assert_allclose(f[seen], f_clean[seen], atol=1e-9)


def test_mounting_calibration_skips_pairs_with_nan():
    rng = np.random.default_rng(11)
    X = Rotation.from_rotvec([0.2, -0.1, 0.3]).as_matrix()
    delta_l = Rotation.from_rotvec(rng.normal(0, 0.3, (40, 3))).as_matrix()
    delta_s = X.T @ delta_l @ X
    holed = delta_s.copy()
    holed[5:15] = np.nan
    X_all, _, used_all = fa.calibrate_mounting(delta_s[15:], delta_l[15:])
    X_holed, _, used = fa.calibrate_mounting(np.concatenate([delta_s[:5], holed[5:]]), delta_l)
    assert used == used_all + 5 and Rotation.from_matrix(X_holed.T @ X).magnitude() < 1e-6
    assert Rotation.from_matrix(X_all.T @ X).magnitude() < 1e-6


def test_batch_evaluation_hands_gtsam_the_same_rows(sim):
    """Factors reading a BatchEvaluation linearise exactly as when they compute their own rows, and
    a cache made at another state is never used."""
    inputs, truth = sim.window(*sim.simulate(), 300, 306)
    rng = np.random.default_rng(9)
    camera = fa.Camera(inputs.intrinsics, inputs.camera_pose)
    measurement = fa.camera_measurements(inputs, CONFIG)
    batch = fa.BatchEvaluation(camera, measurement)
    prior = CentredLinearPrior(A=np.eye(21)[None] + 0.05 * rng.normal(size=(1, 21, 21)), b=np.zeros((1, 21)))
    batch.set_koopman(prior, np.zeros(6, int), np.sqrt(CONFIG.koopman_weight) / CONFIG.koopman_sigma_m, CONFIG.huber_k,
                      np.array([1, 1, 1, 2, 1]))  # a frame dropped between keyframes 3 and 4
    pairs = [
        (fa.camera_factor(2, measurement, camera, batch), fa.camera_factor(2, measurement.at(2), camera)),
        (fa.koopman_factor(3, prior, 0, CONFIG, batch, 2), fa.koopman_factor(3, prior, 0, CONFIG, steps=2)),
        (fa.contact_factor(1, 1, 0.7, CONFIG, batch), fa.contact_factor(1, 1, 0.7, CONFIG)),
        (fa.contact_factor(3, 0, 0.9, CONFIG, batch, 0.05), fa.contact_factor(3, 0, 0.9, CONFIG, roll_dt_s=0.05)),
    ]
    values = jac_values = truth_values(truth, ks=range(6), progression=1.2)
    values.insert(fa.ROLL_KEY, np.array([0.3, 0.5]))
    moved = gtsam.Values(values)
    moved.update(fa.root_key(2), values.atPoint3(fa.root_key(2)) + 0.01)
    rescaled = gtsam.Values(values)
    rescaled.update(fa.PROGRESSION_KEY, np.array([1.1]))
    from fusion.graph import read_estimate

    batch.evaluate(*read_estimate(values, range(6)), jacobian=True, scale=1.2, roll_m_s=np.array([0.3, 0.5]))
    roots = ((3, values.atPoint3(fa.root_key(3))), (4, values.atPoint3(fa.root_key(4))))
    assert batch.lookup("contact", 1, roots, True, roll=(0.3, 0.5)) is not None
    assert batch.lookup("contact", 1, roots, True, roll=(0.3, 0.4)) is None
    assert batch.lookup("koopman", 3, ((3, values.atPoint3(fa.root_key(3))),), True, 1.2) is not None
    assert batch.lookup("koopman", 3, ((3, values.atPoint3(fa.root_key(3))),), True, 1.1) is None
    assert batch.lookup("camera", 2, ((2, values.atPoint3(fa.root_key(2))),), True) is not None  # has no scale
    np.testing.assert_allclose(pairs[1][0].error(rescaled), pairs[1][1].error(rescaled), rtol=1e-12)
    rerolled = gtsam.Values(values)
    rerolled.update(fa.ROLL_KEY, np.array([0.3, 0.4]))
    np.testing.assert_allclose(pairs[3][0].error(rerolled), pairs[3][1].error(rerolled), rtol=1e-12)
    for cached, direct in pairs:
        A1, b1 = cached.linearize(jac_values).jacobian()
        A2, b2 = direct.linearize(jac_values).jacobian()
        np.testing.assert_allclose(A1, A2, atol=1e-10)
        np.testing.assert_allclose(b1, b2, atol=1e-10)
        np.testing.assert_allclose(cached.error(moved), direct.error(moved), rtol=1e-12)  # stale: recomputed
    batch.deactivate()
    for cached, direct in pairs:
        assert cached.error(moved) == pytest.approx(direct.error(moved), rel=1e-12)


def test_calibrate_imu_on_the_recording(sim):
    """Bias from still periods, mounting from true rotations plus gravity; between rotations then fit."""
    inputs, truth = sim.simulate()
    for s, imu in enumerate(inputs.imus):
        cal = fa.calibrate_imu(imu, inputs.t_s, truth.R_world_link, CONFIG)
        assert cal.mounting_calibrated and cal.bias_source == "still"
        assert np.linalg.norm(cal.gyro_bias_rad_s - truth.imu.gyro_bias_mean_rad_s[s]) < 0.01
        assert Rotation.from_matrix(cal.R_link_sensor.T @ truth.imu.R_link_sensor[s]).magnitude() < np.deg2rad(2.0)
        R = truth.R_world_link[:, imu.link]
        residual = Rotation.from_matrix(np.swapaxes(R[1:], -1, -2) @ R[:-1] @ cal.delta_R_link).magnitude()
        assert np.median(residual[cal.covered]) < 0.005 and cal.sigma_rad.shape == (inputs.n_keyframes - 1,)
    given = fa.calibrate_imu(replace(inputs.imus[0], R_link_sensor=np.eye(3), gyro_bias_rad_s=np.zeros(3)),
                             inputs.t_s, truth.R_world_link, CONFIG)
    assert not given.mounting_calibrated and given.bias_source == "given" and np.isnan(given.residual_rad)


def test_trunk_factors_hold_the_trunk_while_walking_or_standing_only():
    from pipeline.core.records import ACTIVITIES

    walking, standing, sitting, up, down = range(len(ACTIVITIES))
    assert ACTIVITIES[walking] == "walking" and ACTIVITIES[standing] == "standing"
    plain = replace(CONFIG, robust_loss="none")
    assert all(len(fa.trunk_factors(0, 1 / 30, a, plain)) == 2 for a in (walking, standing))
    assert not any(fa.trunk_factors(0, 1 / 30, a, plain) for a in (sitting, up, down))
    assert not fa.trunk_factors(0, 1 / 30, walking, replace(CONFIG, trunk_tilt_rate_rad_s=0.0))

    dt = 0.05
    for factor, link in zip(fa.trunk_factors(3, dt, walking, plain), fa.TRUNK_LINKS, strict=True):
        assert set(factor.keys()) == {fa.rot_key(3, link), fa.rot_key(4, link)}
        R = gtsam.Rot3(Rotation.from_rotvec([0.3, -0.2, 0.1]).as_matrix())

        def error(step: gtsam.Rot3) -> float:
            values = gtsam.Values()
            values.insert(fa.rot_key(3, link), R)
            values.insert(fa.rot_key(4, link), R.compose(step))
            return factor.error(values)

        assert error(gtsam.Rot3()) == pytest.approx(0.0, abs=1e-18)
        one_sigma = CONFIG.trunk_tilt_rate_rad_s * dt
        # The link's frame has z along the link: a tilt of one sigma costs 1/2, the same turn about the
        # link (a twist) (tilt rate / twist rate)^2 as much.
        assert error(gtsam.Rot3.Rx(one_sigma)) == pytest.approx(0.5, rel=1e-6)
        assert error(gtsam.Rot3.Ry(one_sigma)) == pytest.approx(0.5, rel=1e-6)
        ratio = (CONFIG.trunk_tilt_rate_rad_s / CONFIG.trunk_twist_rate_rad_s) ** 2
        assert error(gtsam.Rot3.Rz(one_sigma)) == pytest.approx(0.5 * ratio, rel=1e-6)


# --- priors of order 2 (two keyframes in) -------------------------------------------------------------


class LinearOrder2:
    """xhat = A0 vec x_k + A1 vec x_{k-1} + b: an order-2 prior with a non-trivial Jacobian [A0 | A1]."""

    order = 2

    def __init__(self, A0, A1, b):
        self.A0, self.A1, self.b = A0, A1, b

    def predict(self, x, activity):
        return (self.A0 @ x[0].reshape(-1) + self.A1 @ x[1].reshape(-1) + self.b).reshape(7, 3)

    def jacobian(self, x, activity):
        return np.hstack([self.A0, self.A1])


def _exact_order2(truth, rng, ks=(0, 1, 2)) -> LinearOrder2:
    """A random order-2 linear prior made exact on truth keyframes ks = (k - 1, k, k + 1)."""
    A0 = 2 * np.eye(21) + 0.05 * rng.normal(size=(21, 21))
    A1 = -np.eye(21) + 0.05 * rng.normal(size=(21, 21))
    xp, x0, x1 = (truth.joints_m[k].reshape(-1) for k in ks)
    return LinearOrder2(A0, A1, x1 - A0 @ x0 - A1 @ xp)


def _keyframes(truth, ts) -> gtsam.Values:
    """Keyframes 0, 1, ... of the values at truth keyframes ts (the frames between dropped)."""
    values = gtsam.Values()
    for k, t in enumerate(ts):
        fa.insert_keyframe(values, k, truth.joints_m[t, 0], truth.R_world_link[t])
    values.insert(fa.LENGTHS_KEY, np.array(truth.lengths_m, dtype=float))
    return values


def test_order2_factor_zero_at_truth_and_its_jacobians(walk, jac):
    """Keys k - 1, k, k + 1 and L, no progression scale; zero at truth for an exact prior; every block of
    the analytic Jacobian equals the numerical one; the activity reaches the prior."""
    _, truth = walk
    rng = np.random.default_rng(21)
    prior = _exact_order2(truth, rng)
    factor = fa.koopman_factor(1, prior, 0, CONFIG)
    assert list(factor.keys()) == fa.keyframe_keys(0) + fa.keyframe_keys(1) + fa.keyframe_keys(2) + [fa.LENGTHS_KEY]
    check_three_ways(jac, factor, _keyframes(truth, (0, 1, 2)), rng)
    jac.assert_match(factor, jac.perturb(_keyframes(truth, (0, 1, 2)), np.random.default_rng(22), 0.2))  # Huber tail


def test_constant_velocity_factor_residual_and_jacobians(walk, jac):
    """The constant-velocity factor's residual is the whitened second difference (x_{k+1} - 2 x_k + x_{k-1}
    with the sign of xhat - x_{k+1}), per joint coordinate by the prior's sigma_m; Jacobians match."""
    _, truth = walk
    sigma = np.linspace(0.01, 0.05, 21).reshape(7, 3)
    prior = ConstantVelocityPrior(sigma_m=sigma)
    plain = replace(CONFIG, robust_loss="none", koopman_weight=4.0)
    values = _keyframes(truth, (0, 1, 2))
    factor = fa.koopman_factor(1, prior, 3, plain)
    x = truth.joints_m
    expected = 2.0 * (2 * x[1] - x[0] - x[2]) / sigma
    np.testing.assert_allclose(factor.whitenedError(values), expected.reshape(-1), rtol=1e-9, atol=1e-9)
    assert np.abs(expected).max() > 0.1  # the walk does accelerate
    jac.assert_match(fa.koopman_factor(1, prior, 0, CONFIG), jac.perturb(values, np.random.default_rng(23)))


def test_order2_factor_has_no_first_keyframe():
    with pytest.raises(ValueError, match="order 2"):
        fa.koopman_factor(0, ConstantVelocityPrior(), 0, CONFIG)


@pytest.mark.parametrize("n, m", [(2, 1), (1, 3), (2, 3)])
def test_order2_factor_over_dropped_frames(walk, jac, n, m):
    """n periods from k to k + 1 and m from k - 1 to k: for constant velocity xhat = x_k + (n / m)(x_k -
    x_{k-1}), weighing 1/n; for a general prior x_{k-1} is moved to one period before x_k and the prior
    iterated n times (checked against doing so by hand); the chain rule matches the numerical Jacobian."""
    _, truth = walk
    x = truth.joints_m
    values = _keyframes(truth, (0, 1, 2))
    plain = replace(CONFIG, robust_loss="none")
    weight = np.sqrt(plain.koopman_weight) / plain.koopman_sigma_m / n
    cv = fa.koopman_factor(1, ConstantVelocityPrior(), 0, plain, steps=n, previous_steps=m)
    np.testing.assert_allclose(cv.whitenedError(values), weight * (x[1] + n / m * (x[1] - x[0]) - x[2]).reshape(-1),
                               rtol=1e-9, atol=1e-9)
    rng = np.random.default_rng(24)
    prior = LinearOrder2(2 * np.eye(21) + 0.05 * rng.normal(size=(21, 21)), -np.eye(21) + 0.05 * rng.normal(size=(21, 21)),
                         0.01 * rng.normal(size=21))
    a, b = x[1], x[1] - (x[1] - x[0]) / m
    for _ in range(n):
        a, b = prior.predict(np.stack([a, b]), 0), a
    factor = fa.koopman_factor(1, prior, 0, plain, steps=n, previous_steps=m)
    np.testing.assert_allclose(factor.whitenedError(values), weight * (a - x[2]).reshape(-1), rtol=1e-9, atol=1e-9)
    jac.assert_match(fa.koopman_factor(1, prior, 0, CONFIG, steps=n, previous_steps=m),
                     jac.perturb(values, np.random.default_rng(25)), atol=1e-6)


def test_order2_rows_across_a_gap_are_zero(walk):
    """A triplet with either interval beyond MAX_KOOPMAN_STEPS has zero rows; the others are as alone."""
    _, truth = walk
    rng = np.random.default_rng(26)
    x = np.concatenate([truth.joints_m, truth.joints_m[::-1]])  # 6 keyframes: 4 triplets
    Jx = rng.normal(size=(6, 21, 27))
    steps = np.array([1, 2, fa.MAX_KOOPMAN_STEPS + 1, 1, 1])
    prior = ConstantVelocityPrior()
    r, Jp, J0, J1 = fa.order2_residuals(prior, np.zeros(4, int), 30.0, 1.345, x[:-2], x[1:-1], x[2:], Jx[:-2],
                                        Jx[1:-1], Jx[2:], steps[1:], steps[:-1])
    for t in (1, 2):  # the gap is k -> k + 1 of triplet 1 and k - 1 -> k of triplet 2
        assert np.all(r[t] == 0) and np.all(Jp[t] == 0) and np.all(J0[t] == 0) and np.all(J1[t] == 0)
    for t in (0, 3):
        alone = fa.order2_residuals(prior, np.zeros(1, int), 30.0, 1.345, x[t:t + 1], x[t + 1:t + 2], x[t + 2:t + 3],
                                    Jx[t:t + 1], Jx[t + 1:t + 2], Jx[t + 2:t + 3], steps[t + 1:t + 2], steps[t:t + 1])
        for got, want in zip((r, Jp, J0, J1), alone):
            np.testing.assert_allclose(got[t], want[0], rtol=1e-12)
        assert np.any(r[t] != 0)


def test_batch_evaluation_hands_gtsam_the_same_order2_rows(sim):
    """Order-2 factors reading a BatchEvaluation (triplet k - 1, k, k + 1 at index k - 1) linearise as when
    they compute their own rows, with a dropped frame and per-joint sigmas; a stale cache is not used."""
    inputs, truth = sim.window(*sim.simulate(), 300, 306)
    rng = np.random.default_rng(27)
    camera = fa.Camera(inputs.intrinsics, inputs.camera_pose)
    batch = fa.BatchEvaluation(camera, fa.camera_measurements(inputs, CONFIG))
    prior = LinearOrder2(2 * np.eye(21) + 0.05 * rng.normal(size=(21, 21)), -np.eye(21) + 0.05 * rng.normal(size=(21, 21)),
                         np.zeros(21))
    prior.sigma_m = np.linspace(0.01, 0.04, 21).reshape(7, 3)
    steps = np.array([1, 1, 2, 1, 1])  # a frame dropped between keyframes 2 and 3
    batch.set_koopman(prior, np.zeros(6, int), fa.koopman_weight(prior, CONFIG), CONFIG.huber_k, steps)
    pairs = [(fa.koopman_factor(k, prior, 0, CONFIG, batch, steps[k], steps[k - 1]),
              fa.koopman_factor(k, prior, 0, CONFIG, steps=steps[k], previous_steps=steps[k - 1])) for k in (2, 3)]
    values = truth_values(truth, ks=range(6))
    moved = gtsam.Values(values)
    moved.update(fa.root_key(2), values.atPoint3(fa.root_key(2)) + 0.01)
    from fusion.graph import read_estimate

    batch.evaluate(*read_estimate(values, range(6)), jacobian=True)
    roots = tuple((k, values.atPoint3(fa.root_key(k))) for k in (1, 2, 3))
    assert batch.lookup("koopman", 1, roots, True) is not None
    for cached, direct in pairs:
        A1, b1 = cached.linearize(values).jacobian()
        A2, b2 = direct.linearize(values).jacobian()
        np.testing.assert_allclose(A1, A2, atol=1e-10)
        np.testing.assert_allclose(b1, b2, atol=1e-10)
        assert np.linalg.norm(b1) > 0
        np.testing.assert_allclose(cached.error(moved), direct.error(moved), rtol=1e-12)  # stale: recomputed
    batch.deactivate()


def test_a_prior_sigma_must_fit(walk):
    bad = ConstantVelocityPrior(sigma_m=np.ones((7, 2)))
    with pytest.raises(ValueError, match="sigma_m"):
        fa.koopman_factor(1, bad, 0, CONFIG)
