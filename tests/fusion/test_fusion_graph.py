"""The solvers on short simulated walks: they improve on the EKF, with any subset of IMUs, with and
without the Koopman factor, re-classify activities, and the fixed-lag window matches the batch."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from fusion import factors as fa
from fusion import graph as gr
from fusion.ekf import run_ekf
from fusion.prior import ConstantPositionPrior, fit_centred_linear_prior
from pipeline.core.config import EkfConfig, GraphConfig
from pipeline.core.records import IMU_SENSORS, frame_steps, true_runs
from pipeline.core.skeleton import LEG_PAIRS, LINKS, forward_kinematics

CONFIG = GraphConfig()


def form_error(joints: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """Skeleton form error (K, 7): joints centred on their centroid per keyframe (DESIGN.md "Evaluation")."""
    centre = lambda j: j - j.mean(axis=1, keepdims=True)  # noqa: E731
    return np.linalg.norm(centre(joints) - centre(truth), axis=-1)


@pytest.fixture(scope="module")
def walk(sim):
    """30 keyframes of walking 3-5 m from the camera, its EKF guess, and a prior fitted on other people."""
    inputs, truth = sim.window(*sim.simulate(), 250, 280)
    others = [sim.simulate(participant=p)[1] for p in (2, 3)]
    prior = fit_centred_linear_prior([t.joints_m for t in others], [t.activity for t in others])
    return inputs, truth, run_ekf(inputs, EkfConfig()), prior


@pytest.fixture(scope="module")
def far_walk(sim):
    """The 10MWT from 8 m on, walking to 13.7 m and standing there: inputs, truth, EKF guess, and the
    keyframes past 12 m (no depth there)."""
    inputs, truth = sim.window(*sim.simulate(), 450, 835)
    far = inputs.camera_pose.to_camera(truth.joints_m.mean(axis=1))[:, 2] > 12.0
    assert far.sum() >= 100 and np.all(np.isnan(inputs.depth_m[far]))
    return inputs, truth, run_ekf(inputs, EkfConfig()), far


def test_trunk_factors_hold_the_far_trunk(far_walk, walk):
    """Past 12 m there is no depth and the trunk carries no IMU, so the trunk links' lean towards the
    camera is unseen; the trunk factors (on while walking or standing) carry it from nearer keyframes."""
    inputs, truth, ekf, far = far_walk
    prior = walk[3]

    def trunk_error_deg(config: GraphConfig) -> float:
        joints = gr.solve_batch(inputs, ekf, config, prior=prior).joints_m[far]
        errors = []
        for hip in (1, 4):
            est, true = joints[:, hip] - joints[:, 0], truth.joints_m[far, hip] - truth.joints_m[far, 0]
            cos = np.sum(est * true, axis=-1) / np.linalg.norm(est, axis=-1) / np.linalg.norm(true, axis=-1)
            errors.append(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))
        return float(np.median(errors))

    held, free = trunk_error_deg(CONFIG), trunk_error_deg(replace(CONFIG, trunk_tilt_rate_rad_s=0.0))
    assert held < 0.85 * free


@pytest.mark.parametrize("test", ["10mwt", "tug"])
def test_a_still_body_with_upright_or_level_thighs_stands_or_sits(sim, test):
    """Every IMU quiet and both thighs within 30 deg of vertical: standing, whatever the skeleton's label
    (far away the classifier called the 10MWT's standing end walking); both more than 60 deg from it:
    sitting (seen obliquely, a TUG's seated end was called walking). Never the other way round, and
    never while walking but for the walks' first and last steps."""
    inputs, truth = sim.simulate(test)
    imus = gr.calibrate_imus(inputs, run_ekf(inputs, EkfConfig()), CONFIG)
    posture = gr.still_posture(inputs, imus, CONFIG)
    walking, standing, sitting = (truth.activity == a for a in (gr.WALKING, gr.STANDING, gr.SITTING))
    assert (posture[standing] == gr.STANDING).mean() >= 0.9
    assert not (posture[sitting] == gr.STANDING).any() and not (posture[standing] == gr.SITTING).any()
    assert (posture[walking] >= 0).mean() <= 0.03
    if test == "tug":
        assert (posture[sitting] == gr.SITTING).mean() >= 0.9
    for wrong in (gr.WALKING, gr.SITTING, gr.STANDING):
        labelled = replace(inputs, activity=np.where(np.isin(truth.activity, (gr.STANDING, gr.SITTING)), wrong,
                                                     truth.activity))
        codes = gr._activities(labelled, None, inputs.t_s, None, np.arange(inputs.n_keyframes), posture)
        held = (posture >= 0) & np.isin(labelled.activity, (gr.WALKING, gr.STANDING, gr.SITTING))
        np.testing.assert_array_equal(codes, np.where(held, posture, labelled.activity))
    one_thigh = replace(inputs, imus=tuple(imu for imu in inputs.imus if imu.stream.sensor != "l_thigh"))
    assert (gr.still_posture(one_thigh, tuple(i for i in imus if i.sensor != "l_thigh"), CONFIG) == -1).all()
    off = replace(CONFIG, standing_max_thigh_tilt_deg=0.0, sitting_min_thigh_tilt_deg=0.0)
    assert (gr.still_posture(inputs, imus, off) == -1).all()
    no_sitting = gr.still_posture(inputs, imus, replace(CONFIG, sitting_min_thigh_tilt_deg=0.0))
    np.testing.assert_array_equal(no_sitting, np.where(posture == gr.SITTING, -1, posture))


def test_a_long_unseen_stretch_starts_from_the_gyros(sim):
    """Nothing seen for 3 s of a TUG's walk: the EKF draws each joint along the straight line across the
    gap. bridged_rotations gives the IMU links their gyros' rotations there (integrated from the keyframes
    seen either side, blended), far nearer the truth's, and leaves the trunk and the seen keyframes as
    they were; at the recording's end it integrates forward only. The batch graph started from them
    tracks the unseen legs better than from the straight line."""
    inputs, truth = sim.window(*sim.simulate("tug"), 200, 400)
    gap = np.zeros(inputs.n_keyframes, bool)
    gap[60:150] = True
    blind = replace(inputs, uv_px=np.where(gap[:, None, None], np.nan, inputs.uv_px),
                    depth_m=np.where(gap[:, None], np.nan, inputs.depth_m))
    assert gr.unseen_stretches(blind, 0.5) == [(60, 150)]
    assert gr.unseen_stretches(blind, 3.5) == [] and gr.unseen_stretches(inputs, 0.5) == []
    ekf = run_ekf(blind, EkfConfig())
    imus = gr.calibrate_imus(blind, ekf, CONFIG)
    legs = [imu.link for imu in imus]
    R = gr.bridged_rotations(ekf.R_world_link, imus, [(60, 150)])

    def axis_error_deg(R_world_link: np.ndarray) -> np.ndarray:
        cos = np.sum(R_world_link[gap][:, legs, :, 2] * truth.R_world_link[gap][:, legs, :, 2], axis=-1)
        return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))

    assert np.median(axis_error_deg(R)) < 0.5 * np.median(axis_error_deg(ekf.R_world_link))
    np.testing.assert_array_equal(R[~gap], ekf.R_world_link[~gap])
    trunk = [link for link in range(len(LINKS)) if link not in legs]
    np.testing.assert_array_equal(R[:, trunk], ekf.R_world_link[:, trunk])
    end = gr.bridged_rotations(ekf.R_world_link, imus, [(190, 200)])
    for imu in imus:
        expected = ekf.R_world_link[189, imu.link]
        for k in range(190, 200):
            expected = expected @ imu.delta_R_link[k - 1]
            np.testing.assert_allclose(end[k, imu.link], expected, atol=1e-9)

    bridged = gr.solve_batch(blind, ekf, CONFIG)
    straight = gr.solve_batch(blind, ekf, replace(CONFIG, gap_bridge_min_s=0.0))
    assert (np.median(form_error(bridged.joints_m[gap], truth.joints_m[gap]))
            < np.median(form_error(straight.joints_m[gap], truth.joints_m[gap])))


def test_batch_improves_on_the_ekf(walk):
    inputs, truth, ekf, prior = walk
    result = gr.solve_batch(inputs, ekf, CONFIG)
    assert result.final_error < result.initial_error and result.converged and result.mode == "batch"
    assert result.joints_m.shape == (30, 7, 3) and result.R_world_link.shape == (30, 6, 3, 3)
    assert np.median(form_error(result.joints_m, truth.joints_m)) < np.median(form_error(ekf.joints_m, truth.joints_m))
    assert np.all(result.activity == -1)  # no Koopman factor
    R = result.R_world_link
    np.testing.assert_allclose(R @ np.swapaxes(R, -1, -2), np.broadcast_to(np.eye(3), R.shape), atol=1e-9)
    assert set(result.timings_s) >= {"linearize", "solve", "total"}
    assert {c.sensor for c in result.imu} == set(IMU_SENSORS)


def test_koopman_prior_helps(walk):
    inputs, truth, ekf, prior = walk
    plain = gr.solve_batch(inputs, ekf, CONFIG)
    koopman = gr.solve_batch(inputs, ekf, CONFIG, prior=prior)
    e_koopman, e_plain = (np.median(form_error(r.joints_m, truth.joints_m)) for r in (koopman, plain))
    assert e_koopman < e_plain
    np.testing.assert_array_equal(koopman.activity, np.where(inputs.activity < 0, 0, inputs.activity))
    off = gr.solve_batch(inputs, ekf, replace(CONFIG, use_koopman=False), prior=prior)
    np.testing.assert_allclose(off.joints_m, plain.joints_m)


@pytest.mark.parametrize("sensors", [(), ("r_thigh",), ("l_thigh", "l_shank"), IMU_SENSORS])
def test_any_subset_of_imus(walk, sensors):
    inputs, truth, ekf, prior = walk
    sub = replace(inputs, imus=tuple(imu for imu in inputs.imus if imu.stream.sensor in sensors))
    result = gr.solve_batch(sub, ekf, CONFIG, prior=ConstantPositionPrior())
    assert len(result.imu) == len(sensors) and result.final_error < result.initial_error
    assert np.median(form_error(result.joints_m, truth.joints_m)) < 0.05


def test_an_imu_gap_is_carried_by_the_other_factors(sim, walk):
    """No IMU factor over a gap (NaN samples); the camera, contact and Koopman factors carry those keyframes."""
    inputs, truth, ekf, prior = walk
    gapped = sim.with_imu_gap(inputs, inputs.t_s[10], inputs.t_s[20])
    result = gr.solve_batch(gapped, ekf, CONFIG, prior=prior)
    assert len(result.imu) == 4 and all(not c.covered[9:20].any() and c.covered[:8].all() for c in result.imu)
    assert np.isfinite(result.joints_m).all() and result.final_error < result.initial_error
    assert np.median(form_error(result.joints_m[10:20], truth.joints_m[10:20])) < 0.05


def test_depth_gate_drops_gross_outliers(walk):
    """Depth samples far off the solution (another surface seen at the joint's pixel) are dropped and the
    graph solved again: the result is that of the clean depths, and the gate leaves those alone."""
    inputs, truth, ekf, prior = walk
    bad = np.zeros(inputs.depth_m.shape, bool)
    bad[5:25:2, 3] = bad[6:26:3, 0] = True  # the right foot and the sternum, seen 1.5 m too near
    hit = replace(inputs, depth_m=np.where(bad, inputs.depth_m - 1.5, inputs.depth_m))
    clean = gr.solve_batch(inputs, ekf, CONFIG, prior=prior)
    gated = gr.solve_batch(hit, ekf, CONFIG, prior=prior)
    ungated = gr.solve_batch(hit, ekf, replace(CONFIG, depth_gate_sigma=0.0), prior=prior)
    assert ungated.depth_rejected is None and not clean.depth_rejected[np.isfinite(inputs.depth_m)].mean() > 0.01
    assert np.array_equal(gated.depth_rejected & bad, bad & np.isfinite(hit.depth_m))
    moved = lambda r: np.max(np.linalg.norm(r.joints_m - clean.joints_m, axis=-1))  # noqa: E731
    assert moved(gated) < 0.01 < moved(ungated)


def test_camera_and_prior_only(walk):
    """No IMUs, no contacts: the camera factors and the Koopman prior alone."""
    inputs, truth, ekf, prior = walk
    bare = replace(inputs, imus=(), contact_probability=None)
    result = gr.solve_batch(bare, ekf, CONFIG, prior=prior)
    assert result.imu == () and np.median(form_error(result.joints_m, truth.joints_m)) < 0.04


class _Scripted:
    """A classifier whose labels for every keyframe follow a script, one entry per call (then its last)."""

    def __init__(self, script):
        self.script, self.calls = script, 0

    def classify(self, joints, t_s):
        assert joints.shape == (len(t_s), 7, 3)
        label = self.script[min(self.calls, len(self.script) - 1)]
        self.calls += 1
        return np.full(len(t_s), label)


def test_activities_are_reclassified_once_per_iteration(walk):
    inputs, truth, ekf, prior = walk
    classifier = _Scripted((0, 1, 2, 3, 4))
    result = gr.solve_batch(inputs, ekf, replace(CONFIG, max_iterations=5, relative_tolerance=0.0,
                                                 depth_gate_sigma=0.0, calibration_refinements=0),
                            prior=prior, classifier=classifier)
    assert result.iterations == 5 and classifier.calls == result.iterations  # the start, then once per iteration
    assert np.all(result.activity == 4)


def test_labels_flipping_back_and_forth_do_not_keep_lm_going(walk):
    """Every relabelling re-weights the Koopman factors and raises the error again, so each step lowers it
    by much: LM also judges the progress of two steps together, relabellings included, and a classifier
    that flips 0, 1, 0, 1, ... stops it once the estimate cycles, not at max_iterations."""
    inputs, truth, ekf, prior = walk
    config = replace(CONFIG, max_iterations=40, depth_gate_sigma=0.0, calibration_refinements=0)
    steady = gr.solve_batch(inputs, ekf, config, prior=prior, classifier=_Scripted((0,)))
    flipping = gr.solve_batch(inputs, ekf, config, prior=prior, classifier=_Scripted((0, 1) * 20))
    assert steady.converged and flipping.converged and flipping.iterations <= config.max_iterations // 4  # 10 and 4


def test_short_stand_ups_and_sit_downs_take_the_label_after_them():
    W, S, SU, SD = gr.WALKING, gr.STANDING, gr.TRANSITIONS[0], gr.TRANSITIONS[1]
    t = np.arange(40) / 30.0
    codes = np.array([W] * 10 + [S] * 5 + [SD] * 6 + [W] * 10 + [SU] * 9)  # a 0.2 s sit-down in a walk
    out = gr.drop_short_transitions(codes, t, 0.4)
    np.testing.assert_array_equal(out, [W] * 10 + [S] * 5 + [W] * 16 + [SU] * 9)  # the last run is kept
    real = np.array([S] * 10 + [SD] * 13 + [2] * 17)  # a 0.43 s sit-down stays
    np.testing.assert_array_equal(gr.drop_short_transitions(real, t, 0.4), real)
    np.testing.assert_array_equal(gr.drop_short_transitions(codes, t, 0.0), codes)
    # a short sit-down, then a short stand-up, then the sit-down goes on: both take the sit-down after them
    chain = np.array([SD] * 15 + [W] + [SD] * 8 + [SU] + [SD] * 15)
    np.testing.assert_array_equal(gr.drop_short_transitions(chain, t, 0.4), [SD] * 15 + [W] + [SD] * 24)


class _Blip:
    """Walking, with a 0.2 s sit-down in the middle."""

    def classify(self, joints, t_s):
        codes = np.full(len(t_s), gr.WALKING)
        codes[len(t_s) // 2:len(t_s) // 2 + 6] = gr.TRANSITIONS[1]
        return codes


def test_the_graph_drops_a_sit_down_too_short_to_be_one(walk):
    inputs, truth, ekf, prior = walk
    config = replace(CONFIG, max_iterations=3, depth_gate_sigma=0.0, calibration_refinements=0)
    kept = gr.solve_batch(inputs, ekf, replace(config, min_transition_s=0.0), prior=prior, classifier=_Blip())
    dropped = gr.solve_batch(inputs, ekf, config, prior=prior, classifier=_Blip())
    assert np.sum(kept.activity == gr.TRANSITIONS[1]) == 6 and np.all(dropped.activity == gr.WALKING)


def test_no_koopman_factor_across_a_gap_in_the_recording(walk):
    """Keyframes 0.5 s or more apart (more than MAX_KOOPMAN_STEPS frame periods) get no Koopman factor;
    an interval with dropped frames within that keeps its factor."""
    inputs, _, ekf, prior = walk
    t_s = np.array(inputs.t_s)
    t_s[10:] += 2 / 30  # two frames dropped before keyframe 10
    t_s[20:] += 1.0  # a second lost before keyframe 20
    gapped = replace(inputs, t_s=t_s)
    np.testing.assert_array_equal(frame_steps(t_s)[[8, 9, 18, 19]], [1, 3, 1, 31])
    problem = gr._Problem(gapped, (ekf.root_m, ekf.R_world_link, ekf.lengths_m), CONFIG, prior)
    problem.set_activities(np.zeros(inputs.n_keyframes, int))
    assert problem.koopman_graph.size() == inputs.n_keyframes - 2


def test_fixed_lag_matches_the_batch(walk):
    inputs, truth, ekf, prior = walk
    causal = run_ekf(inputs, EkfConfig(smooth=False))
    config = replace(CONFIG, fixed_lag_keyframes=10)
    online = gr.solve_fixed_lag(inputs, causal, config, prior=prior, calibration_guess=ekf)
    batch = gr.solve_batch(inputs, ekf, config, prior=prior)
    assert online.mode == "fixed_lag" and online.joints_m.shape == (30, 7, 3)
    e_online = np.median(form_error(online.joints_m, truth.joints_m))
    e_causal = np.median(form_error(causal.joints_m, truth.joints_m))
    assert e_online < e_causal and e_online < np.median(form_error(batch.joints_m, truth.joints_m)) + 0.01
    assert np.all(online.activity[:-1] >= 0) and online.activity[-1] == -1
    via_mode = gr.solve(inputs, causal, replace(config, mode="fixed_lag"), prior=prior)
    assert via_mode.mode == "fixed_lag"



def test_fixed_lag_starts_each_keyframe_near_the_window_and_updates_it_again(walk, far_walk):
    """On the far walk (weak depth, a causal guess): each new keyframe starts from the estimate of the one
    before, moved by the guess's step: one iSAM2 update per keyframe leaves a graph error of 646 (1221 from the
    guess itself). A second update relinearises what the first moved and lowers the error further (315).
    Where nothing moves by more than the relinearisation threshold the further updates are skipped: the
    result is that of one update."""
    inputs, truth, ekf, _ = far_walk
    causal = run_ekf(inputs, EkfConfig(smooth=False))
    config = replace(CONFIG, fixed_lag_keyframes=10)
    one, two = (gr.solve_fixed_lag(inputs, causal, replace(config, fixed_lag_updates=n), prior=walk[3],
                                   calibration_guess=ekf) for n in (1, 2))
    worst = [np.max(form_error(r.joints_m, truth.joints_m)) for r in (one, two)]
    assert one.final_error < 850
    assert two.final_error < 0.6 * one.final_error and worst[1] < worst[0]
    inputs, _, ekf, prior = walk
    still = replace(config, relinearize_threshold=1e9)
    np.testing.assert_array_equal(
        gr.solve_fixed_lag(inputs, ekf, replace(still, fixed_lag_updates=3), prior=prior).joints_m,
        gr.solve_fixed_lag(inputs, ekf, replace(still, fixed_lag_updates=1), prior=prior).joints_m)


def _poisoned_after(inputs, k: int):
    """The inputs with every keyframe after k, and the IMU samples more than 0.6 frame periods after keyframe k
    (the standing test reads half a period), replaced by other plausible values: a step that read any of
    them would give another result."""
    K = inputs.n_keyframes
    after = np.arange(K) > k
    t_s = inputs.t_s + np.where(after, 0.5, 0.0)
    rng = np.random.default_rng(k)
    imus = []
    for imu in inputs.imus:
        s = imu.stream
        late = s.t_s > inputs.t_s[k] + 0.6 * np.median(np.diff(inputs.t_s))
        stream = type(s)(s.sensor, s.t_s, np.where(late[:, None], -3.0 * s.gyro_rad_s, s.gyro_rad_s),
                         np.where(late[:, None], s.acc_m_s2[:, ::-1], s.acc_m_s2))
        imus.append(replace(imu, stream=stream))
    return replace(
        inputs, t_s=t_s, uv_px=np.where(after[:, None, None], inputs.uv_px + 40.0, inputs.uv_px),
        depth_m=np.where(after[:, None], inputs.depth_m + 1.0, inputs.depth_m),
        contact_probability=np.where(after[:, None], 1.0 - inputs.contact_probability, inputs.contact_probability),
        activity=np.where(after, rng.integers(0, 5, K), inputs.activity), imus=tuple(imus))


@pytest.mark.parametrize("order", [1, 2])
def test_fixed_lag_step_by_step_reads_nothing_after_k(walk, order):
    """FixedLagGraph fed keyframe by keyframe, at step k with inputs whose keyframes after k are garbage,
    gives exactly solve_fixed_lag's result; its batched factor rows give the rows the factors compute alone
    (a prior of order 1 with its progression scale, and the constant-velocity prior of order 2)."""
    from fusion.prior import ConstantVelocityPrior

    inputs, truth, ekf, prior = walk
    if order == 2:
        prior = ConstantVelocityPrior(sigma_m=np.full((7, 3), 0.01))
    causal = run_ekf(inputs, EkfConfig(smooth=False))
    config = replace(CONFIG, fixed_lag_keyframes=10)
    whole = gr.solve_fixed_lag(inputs, causal, config, prior=prior, calibration_guess=ekf, sigma=True)
    period = float(np.median(np.diff(inputs.t_s)))

    def stepwise(poison: bool, cached: bool = True):
        lag = gr.FixedLagGraph(fa.Camera(inputs.intrinsics, inputs.camera_pose, config.min_depth_m), config,
                               gr.calibrate_imus(inputs, ekf, config), causal.lengths_m, period, prior, sigma=True)
        if not cached:
            lag.rows.lookup = lambda *args, **kwargs: None
        left = []
        for k in range(inputs.n_keyframes):
            left += lag.step(k, _poisoned_after(inputs, k) if poison else inputs, causal.root_m[k],
                             causal.R_world_link[k])
        assert [x.k for x in left] == list(range(inputs.n_keyframes - 9))
        return left + lag.finish(), lag

    left, lag = stepwise(poison=True)
    assert [x.k for x in left] == list(range(inputs.n_keyframes))
    assert lag.rows.hits > 15 * inputs.n_keyframes and lag.rows.misses == 0  # a window of 10: ~30 per update
    np.testing.assert_array_equal(np.array([x.root_m for x in left]), whole.root_m)
    np.testing.assert_array_equal(np.array([x.R_world_link for x in left]), whole.R_world_link)
    np.testing.assert_array_equal(np.array([x.joint_sigma_m for x in left]), whole.joint_sigma_m)
    np.testing.assert_array_equal(lag.activity[:inputs.n_keyframes], whole.activity)
    alone, _ = stepwise(poison=False, cached=False)
    np.testing.assert_allclose(np.array([x.root_m for x in alone]), whole.root_m, atol=1e-9)
    with pytest.raises(ValueError, match="keyframe 30 comes next, found 31"):
        lag.step(31, inputs, causal.root_m[0], causal.R_world_link[0])


def test_fixed_lag_contacts_are_weighed_as_the_batch_weighs_them(walk, monkeypatch):
    """Each contact factor waits in the window until its weight is settled (the contact's heel roll at its
    end, a short break bridged): the fixed lag adds the batch graph's contact factors, weights included,
    the last ones (a contact lasting to the end) at finish. With contacts weighed as they come, the walk
    slid back at each contact's end (BENCHMARKS.md, Far range)."""
    inputs, truth, ekf, prior = walk
    config = replace(CONFIG, fixed_lag_keyframes=20)
    weights, rolling = gr.contact_weights(inputs.contact_probability, inputs.t_s, config)
    expected = sorted((j - 1, foot, min(weights[j - 1, foot], weights[j, foot])) for j in range(1, inputs.n_keyframes)
                      for foot in range(2) if min(weights[j - 1, foot], weights[j, foot]) > 0)
    rolled = weights < np.where(inputs.contact_probability > config.contact_min_probability,
                                inputs.contact_probability, 0.0)
    assert rolled.sum() >= 4, rolled.sum()  # the walk has contacts that end, and their heels roll
    assert np.array_equal(rolled, rolling)
    added = []

    def spy(k, foot, probability, *args, **kwargs):
        added.append((k, foot, probability))
        return contact_factor(k, foot, probability, *args, **kwargs)

    contact_factor = fa.contact_factor
    monkeypatch.setattr(fa, "contact_factor", spy)
    gr.solve_fixed_lag(inputs, run_ekf(inputs, EkfConfig(smooth=False)), config, prior=prior, calibration_guess=ekf)
    assert sorted(added) == expected


def test_fixed_lag_guess_in_pieces_steps_within_each_piece(walk):
    """A guess made in pieces (live: one EKF per block), the second piece 2 m off the first: given the second
    piece's own keyframe before its first (`previous`), each keyframe starts from the estimate of the one
    before moved by that piece's step, and the result is that of one guess; without it the start jumps by
    the pieces' difference."""
    inputs, truth, ekf, prior = walk
    causal = run_ekf(inputs, EkfConfig(smooth=False))
    config = replace(CONFIG, fixed_lag_keyframes=10)
    period = float(np.median(np.diff(inputs.t_s)))
    imus = gr.calibrate_imus(inputs, ekf, config)
    piece = 15
    off = np.where(np.arange(inputs.n_keyframes)[:, None] >= piece, [2.0, 0.0, 0.0], 0.0)

    def run(root, previous=None):
        lag = gr.FixedLagGraph(fa.Camera(inputs.intrinsics, inputs.camera_pose, config.min_depth_m), config, imus,
                               causal.lengths_m, period, prior)
        left = []
        for k in range(inputs.n_keyframes):
            left += lag.step(k, inputs, root[k], causal.R_world_link[k], previous=previous if k == piece else None)
        return np.array([x.root_m for x in left + lag.finish()])

    one = run(causal.root_m)
    pieces = run(causal.root_m + off, (causal.root_m[piece - 1] + off[piece], causal.R_world_link[piece - 1]))
    np.testing.assert_allclose(pieces, one, atol=1e-9)
    assert np.max(np.abs(run(causal.root_m + off) - one)) > 0.01


def test_fixed_lag_extends_its_imus_over_the_intervals_still_to_use(walk):
    """extend_imus (live: each block grows the streams) keeps the between-keyframe rotations of the
    intervals the graph has used and integrates the others again: those equal integrating every interval
    on the whole stream, bit for bit, and a block costs its own keyframes."""
    inputs, truth, ekf, prior = walk
    config = replace(CONFIG, fixed_lag_keyframes=10)
    period = float(np.median(np.diff(inputs.t_s)))
    imus = gr.calibrate_imus(inputs, ekf, config)

    def graph():
        return gr.FixedLagGraph(fa.Camera(inputs.intrinsics, inputs.camera_pose, config.min_depth_m), config, imus,
                                ekf.lengths_m, period, prior)

    fresh, stepped = graph(), graph()
    for k in range(25):
        stepped.step(k, inputs, ekf.root_m[k], ekf.R_world_link[k])
    used = [replace(cal, delta_R_link=np.broadcast_to(np.eye(3), cal.delta_R_link.shape).copy())
            for cal in stepped.imus]
    stepped.imus = tuple(used)  # marks the kept intervals
    fresh.extend_imus(inputs)
    stepped.extend_imus(inputs)
    for again, kept, whole in zip(stepped.imus, used, fresh.imus):
        np.testing.assert_array_equal(again.delta_R_link[:24], kept.delta_R_link[:24])
        for name in ("delta_R_link", "covered", "sigma_rad"):
            assert np.array_equal(getattr(again, name)[24:], getattr(whole, name)[24:]), name
        assert not np.allclose(whole.delta_R_link[:24], np.eye(3))
    stepped.imus = tuple(replace(cal, covered=cal.covered[:10]) for cal in stepped.imus)
    with pytest.raises(ValueError, match="the IMUs cover 10 intervals, 24 used"):
        stepped.extend_imus(inputs)


def test_fixed_lag_sigmas_from_the_smoother(walk):
    """The smoother's joint sigmas: finite, positive, near the batch's marginals, and, where the camera's depth
    is taken away, larger along the camera's view only."""
    inputs, truth, ekf, prior = walk
    causal = run_ekf(inputs, EkfConfig(smooth=False))
    config = replace(CONFIG, fixed_lag_keyframes=10)
    online = gr.solve_fixed_lag(inputs, causal, config, prior=prior, calibration_guess=ekf, sigma=True)
    sigma = online.joint_sigma_m
    assert sigma.shape == (30, 7, 3) and np.all(np.isfinite(sigma)) and np.all(sigma > 0)
    batch = gr.solve_batch(inputs, ekf, config, prior=prior, compute_sigma=True).joint_sigma_m
    ratio = np.median(sigma / batch)
    assert 0.5 < ratio < 2.0
    depth = inputs.depth_m.copy()
    depth[8:16] = np.nan
    blind = gr.solve_fixed_lag(replace(inputs, depth_m=depth), causal, config, prior=prior, calibration_guess=ekf,
                               sigma=True).joint_sigma_m
    along = int(np.argmax(np.abs(inputs.camera_pose.R_world_camera[:, 2])))  # the world axis nearest the view
    grown = np.median(blind[8:16] / sigma[8:16], axis=(0, 1))
    assert grown[along] > 1.2 and np.all(np.delete(grown, along) < 1.05)  # the image still holds the others
    assert gr.solve_fixed_lag(inputs, causal, replace(config, fixed_lag_sigma=False), prior=prior,
                              calibration_guess=ekf).joint_sigma_m is None


def test_joint_sigmas_from_marginals(sim):
    """On by default (config.marginals); off when asked."""
    inputs, truth = sim.window(*sim.simulate(), 250, 260)
    ekf = run_ekf(inputs, EkfConfig())
    result = gr.solve_batch(inputs, ekf, CONFIG)
    assert result.joint_sigma_m.shape == (10, 7, 3)
    assert np.all(np.isfinite(result.joint_sigma_m)) and np.all(result.joint_sigma_m > 0)
    assert np.all(result.joint_sigma_m < 0.2)
    assert result.joint_cov_m2.shape == (10, 21, 21)
    assert gr.solve_batch(inputs, ekf, replace(CONFIG, marginals=False)).joint_sigma_m is None


@pytest.mark.parametrize("order", [1, 2])
def test_marginal_covariances_equal_gtsam_marginals(walk, order):
    """The block-banded selected inverse equals gtsam.Marginals' joint marginals (keyframe state and lengths)
    on the linearised graph, whose border holds the heel rolls' velocity: one-keyframe factors with the
    progression scale (order 1), and two-keyframe blocks (order 2, the constant-velocity prior)."""
    import gtsam

    from fusion.prior import ConstantVelocityPrior

    inputs, truth, ekf, prior = walk
    inputs = inputs.subset(0, 15)
    prior = prior if order == 1 else ConstantVelocityPrior(sigma_m=0.02)
    K = inputs.n_keyframes
    problem = gr._Problem(inputs, (ekf.root_m[:K], ekf.R_world_link[:K], ekf.lengths_m), CONFIG, prior)
    problem.set_imus(gr.calibrate_imus(inputs, gr._State(ekf.root_m[:K], ekf.R_world_link[:K], ekf.lengths_m),
                                       CONFIG))
    problem.set_activities(np.zeros(K, int))
    assert problem.progression == (order == 1)
    assert problem.roll and any(fa.ROLL_KEY in problem.graph.at(i).keys() for i in range(problem.graph.size()))
    values = gr._initial_values(truth.joints_m[:K, 0], truth.R_world_link[:K], ekf.lengths_m, range(K),
                                problem.progression, problem.roll)
    values.update(fa.ROLL_KEY, np.array([0.2, 0.4]))
    linear = problem.evaluate(values, True)
    cov = gr.marginal_covariances(linear, K)
    marginals = gtsam.Marginals(linear, values)
    for k in range(K):
        ref = marginals.jointMarginalCovariance(gtsam.KeyVector(fa.keyframe_keys(k) + [fa.LENGTHS_KEY])).fullMatrix()
        np.testing.assert_allclose(cov[k], ref, rtol=1e-6, atol=1e-6 * np.abs(ref).max())
    joint_cov = gr.joint_covariances(cov, truth.R_world_link[:K], ekf.lengths_m)
    sigma = gr.joint_sigmas(joint_cov)
    assert sigma.shape == (K, 7, 3) and np.all(sigma > 0)
    np.testing.assert_allclose(joint_cov, np.swapaxes(joint_cov, 1, 2), atol=1e-12)


def test_marginal_covariances_raise_on_a_singular_graph(walk):
    """Without the rotation anchors nothing fixes the unseen twists of the pelvis links: singular."""
    inputs, truth, ekf, prior = walk
    inputs = inputs.subset(0, 5)
    config = replace(CONFIG, rotation_anchor_sigma_rad=0.0)
    problem = gr._Problem(inputs, (ekf.root_m[:5], ekf.R_world_link[:5], ekf.lengths_m), config, None)
    values = gr._initial_values(ekf.root_m[:5], ekf.R_world_link[:5], ekf.lengths_m, range(5), False, problem.roll)
    with pytest.raises(np.linalg.LinAlgError):
        gr.marginal_covariances(problem.evaluate(values, True), 5)


def test_initial_guess_shapes_are_checked(walk):
    inputs, truth, ekf, prior = walk
    with pytest.raises(ValueError, match="initial guess shapes"):
        gr.solve_batch(inputs.subset(0, 10), ekf, CONFIG)


def test_blas_is_single_threaded_inside_the_solver():
    handles = gr._openblas_handles()
    if not handles:
        pytest.skip("no OpenBLAS loaded")
    with gr.single_threaded_blas():
        assert all(get() == 1 for get, _ in handles)


def test_batched_error_equals_the_graph_error(walk):
    inputs, truth, ekf, prior = walk
    problem = gr._Problem(inputs, (ekf.root_m, ekf.R_world_link, ekf.lengths_m), CONFIG, prior)
    problem.set_imus(gr.calibrate_imus(inputs, ekf, CONFIG))
    problem.set_activities(np.zeros(inputs.n_keyframes, int))
    values = gr._initial_values(ekf.root_m, ekf.R_world_link, ekf.lengths_m, range(inputs.n_keyframes),
                                problem.progression, problem.roll)
    assert problem.progression and problem.roll
    values.update(fa.ROLL_KEY, np.array([0.2, 0.4]))
    values.update(fa.PROGRESSION_KEY, np.array([1.2]))  # the factors' scale, and its prior, off their start
    assert problem.evaluate(values, False) == pytest.approx(problem.graph.error(values), rel=1e-12)


def test_the_heel_roll_weighs_less(sim):
    """The heel rolls off before toe-off: the ankle (the skeleton's foot joint) moves with the toes still
    down. In the last contact_roll_s of each contact that ends the contact factors' sigma is
    contact_roll_sigma_m: on the simulated 10MWT the ankle barely moves where the full weight stays and
    moves at walking pace where it is cut. Below contact_min_probability: no factor."""
    inputs, truth = sim.simulate()
    p = inputs.contact_probability
    weight, rolling = gr.contact_weights(p, inputs.t_s, CONFIG)
    contact = p > CONFIG.contact_min_probability
    assert np.all(weight[~contact] == 0.0)
    assert np.array_equal(rolling, contact & (weight < p))
    scale = (CONFIG.contact_sigma_m / CONFIG.contact_roll_sigma_m) ** 2
    np.testing.assert_allclose(weight[rolling], p[rolling] * scale)
    assert np.array_equal(weight[contact & ~rolling], p[contact & ~rolling])
    starts = np.flatnonzero(contact[1:, 0] & ~contact[:-1, 0]) + 1
    end = np.flatnonzero(~contact[1:, 0] & contact[:-1, 0])[2] + 1
    start = starts[starts < end][-1]  # one stance of the right foot, keyframes start .. end - 1
    assert rolling[start:end, 0].sum() == 6 and rolling[end - 6:end, 0].all()  # 0.2 s at 30 Hz
    last = np.flatnonzero(contact[:, 1])[-1]
    assert last == len(p) - 1 and not rolling[last, 1]  # still standing at the end: no roll
    speed = np.linalg.norm(np.diff(truth.joints_m[:, [3, 6]], axis=0), axis=-1) / np.diff(inputs.t_s)[:, None]
    held = contact[1:] & contact[:-1]  # the steps a contact factor spans
    assert np.median(speed[held & ~rolling[1:]]) < 0.02 and np.median(speed[held & rolling[1:]]) > 0.3
    whole = gr.contact_weights(p, inputs.t_s, replace(CONFIG, contact_roll_s=0.0))
    assert np.array_equal(whole.weight, np.where(contact, p, 0.0)) and not whole.rolling.any()


def test_a_short_break_in_a_contact_is_no_swing():
    """A walking swing lasts 0.3 s or more: a break of a foot's contact shorter than contact_min_swing_s
    (from the last keyframe in contact to the next) is the contact model's miss, and the contact holds
    through it at the smaller probability around it. A swing, a break at either end, a flicker of P just
    over contact_min_probability inside a swing and a break with the rule off stay as P says."""
    t = np.arange(40) / 30.0
    p = np.full((40, 2), 0.9)
    p[10:12, 0] = [0.2, 0.4]  # 0.1 s from the last keyframe in contact to the next: a miss
    p[9, 0], p[12, 0] = 0.95, 0.7
    p[20:30, 0] = 0.1  # 0.37 s: a swing
    p[0:2, 1] = 0.1  # from the start: may have been a swing
    p[20:30, 1] = [0.7, 0.45, 0.45, 0.53, 0.3, 0.1, 0.1, 0.1, 0.1, 0.1]  # a swing whose P flickers at its start
    p[37:, 1] = 0.1  # to the end
    config = replace(CONFIG, contact_roll_s=0.0)
    weight = gr.contact_weights(p, t, config).weight
    np.testing.assert_array_equal(weight[10:12, 0], 0.7)
    assert np.all(weight[20:30, 0] == 0.0) and np.all(weight[:2, 1] == 0.0) and np.all(weight[37:, 1] == 0.0)
    np.testing.assert_array_equal(weight[20:30, 1], np.where(p[20:30, 1] > 0.5, p[20:30, 1], 0.0))
    off = gr.contact_weights(p, t, replace(config, contact_min_swing_s=0.0)).weight
    np.testing.assert_array_equal(off, np.where(p > config.contact_min_probability, p, 0.0))
    rolled, rolling = gr.contact_weights(p, t, CONFIG)  # one contact: its heel rolls off before the swing alone
    assert rolled[9, 0] == 0.95 and rolled[11, 0] == 0.7 and np.all(rolled[14:20, 0] < 0.9)
    assert np.array_equal(np.flatnonzero(rolling[:, 0]), np.arange(14, 20))


def test_a_missed_contact_lets_no_far_stance_foot_slide(far_walk, walk):
    """Past 12 m only the legs place the walk in depth. A contact model that misses two keyframes of a
    stance while the other foot swings left neither foot held, and the walk slid back towards the camera
    (10MWT participant 1002: 13.9 -> 9.6 cm past 10 m, bench_far_range.py); bridged, the stance foot moves
    across the break as it does where the contact model missed nothing."""
    inputs, truth, ekf, far = far_walk
    a, b = next(r for r in true_runs(truth.contact[:, 1] & ~truth.contact[:, 0] & far) if r[1] - r[0] >= 10)
    middle = (a + b) // 2  # the left foot planted, the right swinging
    p = np.array(inputs.contact_probability)
    p[middle:middle + 2, 1] = 0.05
    across = slice(middle - 1, middle + 3)  # the keyframes before, in and after the break

    def slide_m(config: GraphConfig, contact: np.ndarray) -> float:
        """The left foot's steps across the break less the truth's, summed."""
        joints = gr.solve_batch(replace(inputs, contact_probability=contact), ekf, config, prior=walk[3]).joints_m
        return float(np.linalg.norm(np.diff(joints[across, 6] - truth.joints_m[across, 6], axis=0), axis=-1).sum())

    assert truth.contact[across, 1].all()
    clean, bridged = slide_m(CONFIG, inputs.contact_probability), slide_m(CONFIG, p)
    missed = slide_m(replace(CONFIG, contact_min_swing_s=0.0), p)  # 2.4, 2.4 and 12.8 mm
    assert bridged < clean + 0.001 and missed > bridged + 0.003


def test_loosening_the_heel_roll_keeps_the_far_walk_at_its_distance(far_walk, walk):
    """Walking away, past 12 m without depth: contact factors that held the rolling ankle as still as the
    planted one held every step back, and the far end came out too near the camera (with the shipped
    priors through perception: 10MWT participants 1-3, RMSE past 10 m 9.2 -> 6.7 cm, BENCHMARKS.md)."""
    inputs, truth, ekf, far = far_walk
    camera = lambda joints: inputs.camera_pose.to_camera(joints.mean(axis=1))[:, 2]  # noqa: E731

    def far_bias_m(config: GraphConfig) -> float:
        return float(np.mean(camera(gr.solve_batch(inputs, ekf, config, prior=walk[3]).joints_m)[far]
                             - camera(truth.joints_m)[far]))

    rolled, held = far_bias_m(CONFIG), far_bias_m(replace(CONFIG, contact_roll_s=0.0))
    assert held < -0.1 and abs(rolled) < 0.85 * abs(held)  # -0.26 against -0.33 m with this test prior


def test_the_heel_rolls_velocity_is_estimated(far_walk, walk):
    """The heel rolls' ankle velocity (fusion.factors.ROLL_KEY, one per recording): the batch and the fixed
    lag estimate it near the truth's mean over the rolling keyframe pairs (here 0.23 m/s forward, 0.42 up;
    the legs' lengths, from an image, take up some of the rise), and past 12 m, where the rolls carry the
    steps, the walk comes out nearer its distance than with the rolling ankle held still."""
    inputs, truth, ekf, far = far_walk
    contact = gr.contact_weights(inputs.contact_probability, inputs.t_s, CONFIG)
    steps = []
    for foot, joint in enumerate((3, 6)):
        for k in np.flatnonzero((contact.weight[:-1, foot] > 0) & (contact.weight[1:, foot] > 0)
                                & contact.rolling[1:, foot]) + 1:
            step = (truth.joints_m[k, joint] - truth.joints_m[k - 1, joint]) / (inputs.t_s[k] - inputs.t_s[k - 1])
            heading = truth.R_world_link[k - 1, joint - 1][:, 1] * [1, 1, 0]
            steps.append([step @ heading / np.linalg.norm(heading), step[2]])
    true_m_s = np.mean(steps, axis=0)
    assert len(steps) > 50 and np.all(true_m_s > 0.15)
    camera = lambda joints: inputs.camera_pose.to_camera(joints.mean(axis=1))[:, 2]  # noqa: E731
    batch = gr.solve_batch(inputs, ekf, CONFIG, prior=walk[3])
    lag = gr.solve_fixed_lag(inputs, ekf, CONFIG, prior=walk[3])
    for result in (batch, lag):
        forward, up = result.roll_velocity_m_s
        assert abs(forward - true_m_s[0]) < 0.05 and 0.5 * true_m_s[1] < up < 1.1 * true_m_s[1]
    held = gr.solve_batch(inputs, ekf, replace(CONFIG, contact_roll_speed_sigma_m_s=0.0), prior=walk[3])
    assert held.roll_velocity_m_s is None
    bias = [np.mean(camera(r.joints_m)[far] - camera(truth.joints_m)[far]) for r in (batch, held)]
    assert abs(bias[0]) < 0.85 * abs(bias[1])  # -0.54 against -0.69 m with this test prior


def test_planted_feet_stay_put_past_the_depth(far_walk):
    """Past 12 m nothing but the legs places the walk in depth, and a small steady pull of the image (its
    keypoints' hip and knee bias) moved a stance foot allowed 2 cm per keyframe by 4.6 mm a keyframe
    (5 cm a stance); held to 5 mm it slides 1.8 mm (shipped prior, true link lengths)."""
    from learning.koopman import load_koopman
    from learning.train import KOOPMAN_MODEL

    inputs, truth, ekf, far = far_walk
    true_m = np.median(np.linalg.norm(truth.joints_m[:, [c for _, c in LINKS]] - truth.joints_m[:, [p for p, _ in LINKS]],
                                      axis=-1), axis=0)
    ekf = replace(ekf, lengths_m=true_m)
    planted = truth.contact[1:] & truth.contact[:-1] & (far[1:] & far[:-1])[:, None]  # (K - 1, 2)

    def slide_m(config: GraphConfig) -> float:
        joints = gr.solve_batch(inputs, ekf, config, prior=load_koopman(KOOPMAN_MODEL)).joints_m
        moved = np.diff(joints[:, [3, 6]] - truth.joints_m[:, [3, 6]], axis=0)  # the feet's steps less the truth's
        return float(np.mean(np.linalg.norm(moved[planted], axis=-1)))

    no_taper = replace(CONFIG, image_far_m=0.0)
    loose = slide_m(replace(no_taper, contact_sigma_m=0.02))
    assert slide_m(no_taper) < 0.003 < loose
    # scaled far away (fusion.graph.image_far_m), the keypoints pull the loosely held feet less
    assert slide_m(CONFIG) < 0.003 and slide_m(replace(CONFIG, contact_sigma_m=0.02)) < 0.7 * loose


def test_far_pixel_sigmas_grow_with_the_sternum_depth(sim, walk):
    """fusion.graph.image_far_m: beyond 8 m the keypoints count less, as (depth / 8 m)^2, at the depth of a
    first solve (fixed lag: of each keyframe's start); the joints' marginal sigmas past 12 m grow with it,
    those within 6 m barely, and a walk that stays within 8 m is solved as without it, to the bit."""
    from learning.koopman import load_koopman
    from learning.train import KOOPMAN_MODEL

    np.testing.assert_array_equal(fa.far_sigma_scale(np.array([np.nan, 3.0, 8.0, 12.0]), CONFIG), [1, 1, 1, 2.25])
    np.testing.assert_array_equal(fa.far_sigma_scale(np.array([12.0]), replace(CONFIG, image_far_m=0.0)), [1.0])
    inputs, truth, ekf, prior = walk
    causal = run_ekf(inputs, EkfConfig(smooth=False))
    configs = (CONFIG, replace(CONFIG, image_far_m=0.0))
    np.testing.assert_array_equal(*(gr.solve_batch(inputs, ekf, c, prior=prior).joints_m for c in configs))
    np.testing.assert_array_equal(*(gr.solve_fixed_lag(inputs, causal, c, prior=prior, calibration_guess=ekf).joints_m
                                    for c in configs))
    inputs, truth = sim.simulate()
    ekf, causal = run_ekf(inputs, EkfConfig()), run_ekf(inputs, EkfConfig(smooth=False))
    depth = inputs.camera_pose.to_camera(truth.joints_m.mean(axis=1))[:, 2]
    koopman = load_koopman(KOOPMAN_MODEL)
    for solve in (lambda c: gr.solve_batch(inputs, ekf, c, prior=koopman, compute_sigma=True),
                  lambda c: gr.solve_fixed_lag(inputs, causal, c, prior=koopman, calibration_guess=ekf, sigma=True)):
        scaled, given = (solve(c).joint_sigma_m for c in configs)
        ratio = np.median(scaled, axis=(1, 2)) / np.median(given, axis=(1, 2))
        assert np.median(ratio[depth > 12.0]) > 1.3 and abs(np.median(ratio[depth < 6.0]) - 1.0) < 0.01


class _Slowed:
    """A prior whose predicted horizontal centroid step is `factor` of `prior`'s (a model of slower walkers)."""

    def __init__(self, prior, factor: float):
        self.prior, self.factor = prior, factor

    def predict(self, x, activity):
        xhat = self.prior.predict(x, activity)
        return xhat + (self.factor - 1.0) * fa.progression_steps(x[None], xhat[None])[0]

    def jacobian(self, x, activity):
        J = self.prior.jacobian(x, activity)
        return J + (self.factor - 1.0) * fa.PROGRESSION_MATRIX @ (J - np.eye(21))


@pytest.mark.parametrize("mode", ["batch", "fixed_lag"])
def test_the_progression_scale_absorbs_a_prior_s_pace(far_walk, walk, mode):
    """A Koopman map sees a pose, not its owner's pace. Given the same prior slowed to 0.75 of its steps,
    the graph's progression scale grows by about 1 / 0.75 and the skeleton stays where it was; with the
    scale held at 1 the slowed prior holds the walk back."""
    inputs, truth, ekf, far = far_walk
    config = replace(CONFIG, mode=mode)
    held = replace(config, koopman_progression_sigma=0.0)
    plain, slowed = (gr.solve(inputs, ekf, config, prior=p) for p in (walk[3], _Slowed(walk[3], 0.75)))
    held_plain, held_slowed = (gr.solve(inputs, ekf, held, prior=p) for p in (walk[3], _Slowed(walk[3], 0.75)))
    assert held_plain.progression_scale is None
    # 1.30 batch; 1.23 fixed lag, whose scale is fixed from each window's keyframes as they come
    assert slowed.progression_scale / plain.progression_scale == pytest.approx(1 / 0.75, rel=0.05 if mode == "batch"
                                                                               else 0.1)
    moved = lambda a, b: float(np.median(np.linalg.norm(a.joints_m - b.joints_m, axis=-1)[far]))  # noqa: E731
    # batch 0.2 against 1.7 cm; fixed lag 0.5 against 1.2 cm: the settled contacts hold the walk's steps too
    assert moved(plain, slowed) < (0.3 if mode == "batch" else 0.5) * moved(held_plain, held_slowed)


def test_mixed_leg_pairs_give_no_depth_and_the_far_end_holds(far_walk, walk):
    """Where both legs fill both windows (8-12 m), a depth stage reads a knee or foot pair at its mean, and
    nearer (the thighs' and calves' bulk). Taken as measured, those depths draw the legs towards the camera
    and the skeleton past 12 m, where no depth is left, ends nearer; marked mixed, with mixed_pairs =
    hips_mean they are left out, and the far end lies closer to the truth (both from the same guess)."""
    inputs, truth, ekf, far = far_walk
    prior = walk[3]
    true_z = inputs.camera_pose.to_camera(truth.joints_m)[..., 2]
    span = (true_z.mean(axis=1) > 8.0) & (true_z.mean(axis=1) < 12.0)
    depth, mixed = inputs.depth_m.copy(), np.zeros((len(true_z), 3), bool)
    for p, (r, l) in enumerate(LEG_PAIRS[1:], start=1):
        both = span & np.isfinite(depth[:, r]) & np.isfinite(depth[:, l])
        depth[both, r] = depth[both, l] = 0.5 * (depth[both, r] + depth[both, l]) - 0.04
        mixed[both, p] = True
    assert mixed[span, 1:].mean() > 0.3
    blended = replace(inputs, depth_m=depth, depth_pair_mixed=mixed)

    # contacts as loose as when this was measured: held to the 5 mm default, this window's EKF legs (from 8 m
    # on) carry both modes to ~0.4 m near past 12 m, 0.393 against 0.435 m
    loose = replace(CONFIG, contact_sigma_m=0.02)

    def far_depth_rmse_m(mode: str) -> float:
        joints = gr.solve_batch(blended, ekf, replace(loose, mixed_pairs=mode), prior=prior).joints_m
        z = inputs.camera_pose.to_camera(joints.mean(axis=1))[:, 2]
        return float(np.sqrt(np.mean((z - true_z.mean(axis=1))[far] ** 2)))

    assert far_depth_rmse_m("hips_mean") < 0.97 * far_depth_rmse_m("keep")  # 0.465 against 0.494 m


def test_constant_velocity_prior_in_both_solvers(walk):
    """The constant-velocity prior (order 2): factors on every triplet of keyframes but none across a
    gap, no progression scale, and both solvers beat the graph without a motion prior and the EKF."""
    from fusion.prior import ConstantVelocityPrior

    inputs, truth, ekf, _ = walk
    cv = ConstantVelocityPrior(sigma_m=np.full((7, 3), 0.01))
    config = replace(CONFIG, trunk_tilt_rate_rad_s=0.0)
    t_s = np.array(inputs.t_s)
    t_s[20:] += 1.0  # a second lost before keyframe 20: triplets 19 and 20 span it
    problem = gr._Problem(replace(inputs, t_s=t_s), (ekf.root_m, ekf.R_world_link, ekf.lengths_m), config, cv)
    problem.set_activities(np.zeros(inputs.n_keyframes, int))
    assert problem.koopman_graph.size() == inputs.n_keyframes - 2 - 2 and not problem.progression
    plain = gr.solve_batch(inputs, ekf, config)
    batch = gr.solve_batch(inputs, ekf, config, prior=cv)
    assert batch.progression_scale is None and batch.converged
    e = {name: np.median(form_error(r.joints_m, truth.joints_m)) for name, r in (("plain", plain), ("cv", batch))}
    assert e["cv"] < e["plain"] < np.median(form_error(ekf.joints_m, truth.joints_m))
    accel = lambda j: np.abs(np.diff(j, 2, axis=0)).mean()  # noqa: E731
    assert accel(batch.joints_m) < accel(plain.joints_m)
    causal = run_ekf(inputs, EkfConfig(smooth=False))
    online = gr.solve_fixed_lag(inputs, causal, replace(config, fixed_lag_keyframes=10), prior=cv, calibration_guess=ekf)
    assert online.progression_scale is None
    e_online = np.median(form_error(online.joints_m, truth.joints_m))
    assert e_online < np.median(form_error(causal.joints_m, truth.joints_m)) and e_online < e["cv"] + 0.01


def test_camera_cost_check_stays_quiet_on_a_good_solution(walk):
    inputs, truth, ekf, prior = walk
    result = gr.solve_batch(inputs, ekf, CONFIG, prior=prior)
    assert result.notes == () and result.segments == () and "check" in result.timings_s


def test_the_camera_cost_check_leaves_a_clean_standing_start_whole(sim, walk):
    """The 10MWT's first 3 s (standing, then walking off), with the hip and knee keypoints swapped left for
    right over three keyframes: the graph leaves the swap, and is not re-solved in segments. A guess that
    follows the swap (some 20 sigma off the graph's joints there) would, uncapped, make the better solution's
    camera cost there worse than the guess's; each measurement's cost capped at CHECK_BLOCK_COST, it does not."""
    inputs, truth = sim.window(*sim.simulate(), 0, 90)
    swap = slice(40, 43)
    uv, depth = inputs.uv_px.copy(), inputs.depth_m.copy()
    for r, l in LEG_PAIRS[:2]:
        uv[swap, [r, l]], depth[swap, [r, l]] = uv[swap, [l, r]], depth[swap, [l, r]]
    inputs = replace(inputs, uv_px=uv, depth_m=depth)
    ekf = run_ekf(inputs, EkfConfig())
    result = gr.solve_batch(inputs, ekf, CONFIG, prior=walk[3])
    assert result.segments == () and result.notes == ()
    error = lambda j: np.median(np.linalg.norm(j - truth.joints_m, axis=-1))  # noqa: E731
    guess = forward_kinematics(ekf.root_m, ekf.R_world_link, ekf.lengths_m)
    assert error(result.joints_m) < 0.8 * error(guess)
    follows = result.joints_m.copy()
    (r_hip, l_hip), (r_knee, l_knee) = LEG_PAIRS[:2]
    follows[swap, r_hip:r_knee + 1], follows[swap, l_hip:l_knee + 1] = (result.joints_m[swap, l_hip:l_knee + 1],
                                                                      result.joints_m[swap, r_hip:r_knee + 1])
    batch = gr._Problem(inputs, (ekf.root_m, ekf.R_world_link, ekf.lengths_m), CONFIG, None).batch
    residuals = lambda j: fa.camera_residuals(batch.measurement, batch.camera, j, None)[0]  # noqa: E731
    uncapped = lambda j: 0.5 * np.sum(residuals(j) ** 2, axis=1)  # noqa: E731
    assert gr.worse_stretches(uncapped(result.joints_m), uncapped(follows), inputs.t_s, CONFIG).any()
    assert not gr.worse_stretches(gr.camera_costs(batch, result.joints_m), gr.camera_costs(batch, follows),
                                  inputs.t_s, CONFIG).any()


def test_worse_stretches_and_segment_bounds():
    t = np.arange(100) / 10.0  # 10 s at 10 Hz
    config = replace(CONFIG, check_window_s=1.0, check_cost_ratio=1.5)
    initial = np.full(100, 10.0)
    cost = initial.copy()
    cost[40:60] = 30.0  # three times the initial guess's over 2 s
    worse = gr.worse_stretches(cost, initial, t, config)
    assert worse[42:58].all() and not worse[:30].any() and not worse[70:].any()
    assert not gr.worse_stretches(initial * 1.2, initial, t, config).any()
    seen = np.ones(100, bool)
    seen[10:25] = False  # 1.5 s without vision: cut in its middle
    bounds = gr.segment_bounds(worse, seen, t, 1.0)
    assert bounds[0][0] == 0 and bounds[-1][1] == 100
    assert all(a < b for a, b in bounds) and all(b == c for (_, b), (c, _) in zip(bounds, bounds[1:]))
    cuts = [a for a, _ in bounds[1:]]
    assert 17 in cuts and np.flatnonzero(worse)[0] in cuts
    assert all(t[b - 1] - t[a] >= 0.9 for a, b in bounds)


def test_a_solution_worse_in_view_than_its_guess_is_detected_and_solved_in_segments(walk):
    """Contacts wrongly held over a third of the walk (both feet planted, far too heavy) drag it away from
    what the camera sees: the check notices, solves in segments and keeps whichever fits the camera better."""
    inputs, truth, ekf, prior = walk
    contact = inputs.contact_probability.copy()
    contact[10:20] = 1.0
    wrong = replace(inputs, contact_probability=contact)
    heavy = replace(CONFIG, contact_weight=1.0e4, contact_roll_s=0.0, check_window_s=0.2)
    result = gr.solve_batch(wrong, ekf, heavy, prior=prior)
    off = gr.solve_batch(wrong, ekf, replace(heavy, check_cost_ratio=0.0), prior=prior)
    assert off.notes == () and off.segments == ()
    assert len(result.notes) == 1 and "worse than its initial guess" in result.notes[0]
    batch = gr._Problem(wrong, (ekf.root_m, ekf.R_world_link, ekf.lengths_m), heavy, None).batch
    cost = lambda r: gr.camera_costs(batch, r.joints_m).sum()  # noqa: E731
    assert cost(off) > cost(ekf)
    if result.segments:
        assert result.notes[0].endswith("kept") and "not kept" not in result.notes[0]
        assert result.segments[0][0] == 0 and result.segments[-1][1] == len(inputs.t_s) and len(result.segments) > 1
        assert cost(result) < cost(off) and result.joints_m.shape == off.joints_m.shape
    else:
        np.testing.assert_array_equal(result.joints_m, off.joints_m)


def test_an_imu_mounting_that_does_not_fit_the_guess_is_calibrated_again_on_the_solution(walk):
    """A guess whose link twists are noise (as the EKF's are when its hips are poor) gives mountings that fit
    nothing: the graph solves without them, calibrates them on its own solution, and beats trusting them."""
    inputs, truth, ekf, prior = walk
    twist = np.random.default_rng(0).uniform(-np.pi, np.pi, ekf.R_world_link.shape[:2])
    c, s = np.cos(twist), np.sin(twist)
    Rz = np.zeros(twist.shape + (3, 3))
    Rz[..., 0, 0], Rz[..., 0, 1], Rz[..., 1, 0], Rz[..., 1, 1], Rz[..., 2, 2] = c, -s, s, c, 1.0
    noisy = gr._State(ekf.root_m, ekf.R_world_link @ Rz, ekf.lengths_m)
    bound = CONFIG.calibration_max_residual_rad
    assert all(c.residual_rad > bound for c in gr.calibrate_imus(inputs, noisy, CONFIG))
    result = gr.solve_batch(inputs, noisy, CONFIG, prior=prior)
    assert len(result.imu) == 4 and all(c.residual_rad <= bound for c in result.imu)
    trusted = gr.solve_batch(inputs, noisy, replace(CONFIG, calibration_max_residual_rad=100.0), prior=prior)
    e_result, e_trusted = (np.median(form_error(r.joints_m, truth.joints_m)) for r in (result, trusted))
    assert e_result < e_trusted and e_result < 0.05
