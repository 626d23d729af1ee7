"""From the perception stage's result to a skeleton estimate by one of the methods of the paper's
comparison: `vision` (keypoints back-projected with their sampled depth), `ekf` (the EKF initial guess),
`baseline` (the factor graph without a motion prior), `cv` (the graph with the constant-velocity prior
in the Koopman factor's place) and `koopman` (the graph with the Koopman factor).

This is where the learned priors (learning/) meet fusion: fusion sees them only through its protocols.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from pipeline.core.config import Config
from pipeline.core.errors import InputError
from pipeline.core.records import Recording

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Estimate:
    """One method's skeleton over the keyframes."""

    method: str
    t_s: np.ndarray
    """(K,)"""
    joints_m: np.ndarray
    """(K, 7, 3) world frame; NaN where the method has no estimate (vision only)."""
    activity: np.ndarray
    """(K,) activity codes (-1 where unknown)."""
    joint_sigma_m: np.ndarray | None = None
    """(K, 7, 3) when the method provides it."""


def fusion_inputs(recording: Recording, perception, config: Config, contact_probability=None):
    """fusion.inputs.FusionInputs from the perception result, with the configured subset of IMUs.

    The contact probabilities (K, 2) come from the contact classifier, which reads all four leg IMUs: with
    fewer configured they are left out, so a run with fewer sensors uses nothing of the others.
    """
    from fusion.inputs import FusionInputs, ImuInput
    from learning.contact import LEG_SENSORS

    unknown = [s for s in config.fusion.imus if s not in ("r_thigh", "r_shank", "l_thigh", "l_shank")]
    if unknown:
        raise InputError(None, f"unknown IMU {unknown[0]!r} in fusion.imus; valid: r_thigh, r_shank, l_thigh, l_shank")
    imus = []
    if perception.imu is not None:
        placements = {p.sensor: p for p in recording.meta.imus}
        for k, sensor in enumerate(perception.imu.sensors):
            if sensor in config.fusion.imus:
                imus.append(ImuInput(perception.imu.stream(sensor), placements[sensor].link,
                                     placements[sensor].R_link_sensor, perception.imu.gyro_bias_rad_s[k]))
    if not set(sum(LEG_SENSORS.values(), ())) <= set(config.fusion.imus):
        contact_probability = None
    depth = perception.depth
    return FusionInputs(
        t_s=perception.keypoints.t_s, uv_px=perception.keypoints.uv_px,
        pixel_sigma_px=perception.keypoints.sigma_px,
        depth_m=np.where(depth.valid, depth.depth_m, np.nan), depth_sigma_m=np.where(depth.valid, depth.sigma_m, np.nan),
        intrinsics=recording.meta.depth_intrinsics, camera_pose=recording.meta.camera_pose,
        imus=tuple(imus), contact_probability=contact_probability, depth_pair_mixed=depth.pair_mixed,
    )


def contact_probability(perception, t_s: np.ndarray, model=None):
    """P(foot contact) (K, 2) at the keyframes from the contact classifier `model` (default: the shipped
    one, loaded now), or None without IMUs."""
    if perception.imu is None:
        return None
    if model is None:
        from learning.contact import ContactModel
        from learning.train import CONTACT_MODEL

        model = ContactModel.load(CONTACT_MODEL)
    streams = [perception.imu.stream(s) for s in perception.imu.sensors]
    return model.probability_at(streams, t_s)


def activity_classifier():
    """The shipped ST-GCN activity classifier, or None where this version ships none."""
    from learning import train

    path = getattr(train, "STGCN_MODEL", None)
    if path is None or not path.exists():
        return None
    from learning.stgcn import ActivityClassifierModel

    return ActivityClassifierModel.load(path)


def constant_velocity_prior(path=None):
    """fusion.prior.ConstantVelocityPrior with its sigma from a cv artifact (default: the shipped one)."""
    from fusion.prior import ConstantVelocityPrior
    from learning.train import CV_MODEL, load_cv_sigma

    return ConstantVelocityPrior(sigma_m=load_cv_sigma(CV_MODEL if path is None else path))


def graph_setup(config: Config):
    """(graph config, prior, classifier) of `config.fusion.method`: baseline without a motion prior; cv with the
    constant-velocity prior (no activities: no classifier, and no trunk factors, which the activities switch
    on); koopman with the Koopman prior and the activity classifier."""
    import dataclasses

    method = config.fusion.method
    graph_config = dataclasses.replace(config.fusion.graph, use_koopman=method in ("cv", "koopman"))
    prior = classifier = None
    if method == "koopman":
        from learning.koopman import load_koopman
        from learning.train import KOOPMAN_MODEL

        prior, classifier = load_koopman(KOOPMAN_MODEL), activity_classifier()
    elif method == "cv":
        prior = constant_velocity_prior()
        graph_config = dataclasses.replace(graph_config, trunk_tilt_rate_rad_s=0.0)
    return graph_config, prior, classifier


def run_graph(inputs, initial, config: Config):
    """The factor graph of `config.fusion.method` (graph_setup) on an initial guess."""
    from fusion.graph import solve

    return solve(inputs, initial, *graph_setup(config))
