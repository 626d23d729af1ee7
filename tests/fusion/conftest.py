"""Shared fixtures of the fusion tests: inputs made from simulated truth by the simulator's own sensor
functions (no files written), and numerical Jacobians of gtsam factors on the manifold."""
from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from types import SimpleNamespace

import gtsam
import numpy as np
import pytest

from fusion.inputs import FusionInputs, ImuInput
from pipeline.core.config import SimulatorConfig
from pipeline.core.records import IMU_SENSORS, ImuStream
from pipeline.simulator.clinical import simulate_motion
from pipeline.simulator.depth_camera import depth_intrinsics, noise_sigma_m
from pipeline.simulator.imu import ImuTruth, simulate_imus
from pipeline.simulator.keypoints import simulate_keypoints
from pipeline.simulator.motion import draw_participant
from pipeline.core.skeleton import BODY25

CAMERA_STEP = 20
"""600 Hz dense clock / 30 Hz camera."""


@dataclass(frozen=True)
class SimTruth:
    joints_m: np.ndarray  # (K, 7, 3)
    R_world_link: np.ndarray  # (K, 6, 3, 3)
    lengths_m: np.ndarray  # (6,)
    activity: np.ndarray  # (K,)
    contact: np.ndarray  # (K, 2)
    imu: ImuTruth


@lru_cache(maxsize=4)
def simulate(test: str = "10mwt", participant: int = 1, seed: int = 0, depth_outliers: float = 0.02,
             keypoint_bias: bool = True) -> tuple[FusionInputs, SimTruth]:
    """Whole-recording inputs with all four IMUs (clock-corrected, biased, misaligned) and the truth."""
    cfg = SimulatorConfig()
    if not keypoint_bias:
        from dataclasses import replace

        cfg = replace(cfg, keypoints=replace(cfg.keypoints, joint_offset_m=0.0))
    rngs = [np.random.default_rng(s) for s in np.random.SeedSequence([seed, participant]).spawn(5)]
    sim = simulate_motion(test, draw_participant(participant, cfg.gait), cfg.camera, rngs[0])
    frames = sim.body.every(CAMERA_STEP)
    streams, imu_truth = simulate_imus(sim.body, cfg.imu, rngs[1])
    intrinsics = depth_intrinsics(cfg.camera)
    kp = simulate_keypoints(frames.joints_world_m, intrinsics, sim.camera_pose, cfg.keypoints, rngs[2])
    K = len(frames.t_s)
    uv = np.full((K, 7, 2), np.nan)
    conf = np.zeros((K, 7))
    for f, people in enumerate(kp.people):
        if len(people):
            c = people[0, list(BODY25), 2]
            seen = c > 0
            uv[f, seen] = people[0, list(BODY25), :2][seen]
            conf[f] = c
    pixel_sigma = np.clip(3.0 / np.maximum(conf, 1e-3), 3.0, 30.0)
    z = sim.camera_pose.to_camera(frames.joints_world_m)[..., 2]
    depth_sigma = np.maximum(noise_sigma_m(cfg.camera, z), 0.005)
    rng = rngs[3]
    depth = z + depth_sigma * rng.standard_normal(z.shape)
    outlier = rng.random(z.shape) < depth_outliers
    depth = np.where(outlier, z + rng.uniform(0.3, 2.0, z.shape), depth)
    depth[~np.isfinite(uv[..., 0]) | (z > cfg.camera.fill_falloff_start_m)] = np.nan
    contact_p = np.where(frames.contact, 0.9, 0.1)
    imus = tuple(
        ImuInput.for_sensor(ImuStream(s.sensor, s.t_s + imu_truth.clock_offset_s, s.gyro_rad_s, s.acc_m_s2))
        for s in streams
    )
    inputs = FusionInputs(
        t_s=frames.t_s, uv_px=uv, pixel_sigma_px=pixel_sigma, depth_m=depth, depth_sigma_m=depth_sigma,
        intrinsics=intrinsics, camera_pose=sim.camera_pose, imus=imus, contact_probability=contact_p,
        activity=frames.activity.astype(int),
    )
    truth = SimTruth(frames.joints_world_m, frames.R_world_link, frames.link_lengths_m,
                     frames.activity.astype(int), frames.contact, imu_truth)
    return inputs, truth


def window(inputs: FusionInputs, truth: SimTruth, first: int, stop: int, sensors=IMU_SENSORS
           ) -> tuple[FusionInputs, SimTruth]:
    """Keyframes [first, stop) and the chosen IMUs."""
    from dataclasses import replace

    sub = inputs.subset(first, stop)
    sub = replace(sub, imus=tuple(imu for imu in sub.imus if imu.stream.sensor in sensors))
    t = SimTruth(truth.joints_m[first:stop], truth.R_world_link[first:stop], truth.lengths_m,
                 truth.activity[first:stop], truth.contact[first:stop], truth.imu)
    return sub, t


def with_imu_gap(inputs: FusionInputs, start_s: float, stop_s: float) -> FusionInputs:
    """Every IMU's samples in [start_s, stop_s) set to NaN, as perception keeps a gap on its uniform clock."""
    from dataclasses import replace

    def gapped(stream: ImuStream) -> ImuStream:
        gone = ((stream.t_s >= start_s) & (stream.t_s < stop_s))[:, None]
        return ImuStream(stream.sensor, stream.t_s, np.where(gone, np.nan, stream.gyro_rad_s),
                         np.where(gone, np.nan, stream.acc_m_s2))

    return replace(inputs, imus=tuple(replace(imu, stream=gapped(imu.stream)) for imu in inputs.imus))


def analytic_jacobian(factor, values: gtsam.Values) -> np.ndarray:
    """The factor's whitened Jacobian (rows, sum of key dims), keys in factor order."""
    A, _ = factor.linearize(values).jacobian()
    return A


def tangent_delta(values: gtsam.Values, steps: dict) -> gtsam.VectorValues:
    """A VectorValues for every key of values: the given steps, zeros elsewhere."""
    zero = values.zeroVectors()
    delta = gtsam.VectorValues()
    for key in values.keys():
        delta.insert(key, np.asarray(steps.get(key, zero.at(key)), dtype=float))
    return delta


def numerical_jacobian(factor, values: gtsam.Values, eps: float = 1e-6) -> np.ndarray:
    """Central differences of the whitened error under retraction of each key (right perturbation)."""
    columns = []
    for key in factor.keys():
        dim = values.zeroVectors().at(key).shape[0]
        for axis in range(dim):
            errors = []
            for sign in (1.0, -1.0):
                step = np.zeros(dim)
                step[axis] = sign * eps
                errors.append(factor.whitenedError(values.retract(tangent_delta(values, {key: step}))))
            columns.append((errors[0] - errors[1]) / (2.0 * eps))
    return np.stack(columns, axis=1)


def assert_jacobians_match(factor, values: gtsam.Values, atol: float = 1e-6, rtol: float = 1e-6) -> None:
    A = analytic_jacobian(factor, values)
    N = numerical_jacobian(factor, values)
    assert A.shape == N.shape
    np.testing.assert_allclose(A, N, atol=atol, rtol=rtol)


def perturb(values: gtsam.Values, rng: np.random.Generator, scale: float = 0.05) -> gtsam.Values:
    """values moved by a random tangent step (normal, `scale` per coordinate) on every key."""
    zero = values.zeroVectors()
    steps = {key: rng.normal(0.0, scale, zero.at(key).shape[0]) for key in values.keys()}
    return values.retract(tangent_delta(values, steps))


@pytest.fixture(scope="session")
def sim():
    """sim.simulate(test, participant, seed, ...) -> (FusionInputs, SimTruth); sim.window(inputs, truth, a, b);
    sim.with_imu_gap(inputs, start_s, stop_s)."""
    return SimpleNamespace(simulate=simulate, window=window, with_imu_gap=with_imu_gap)


@pytest.fixture(scope="session")
def jac():
    """jac.assert_match(factor, values), jac.delta(values, {key: step}), jac.numerical(factor, values),
    jac.perturb(values, rng, scale)."""
    return SimpleNamespace(assert_match=assert_jacobians_match, delta=tangent_delta, numerical=numerical_jacobian,
                           perturb=perturb)
