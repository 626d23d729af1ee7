"""95% intervals on every outcome: step-based ones by a bootstrap over the steps, event-timed ones from
skeletons sampled from the joint sigmas; each contains its value, widens with the noise, and is null
with a reason where it cannot be had."""

import dataclasses
import functools

import numpy as np
import pytest

from pipeline.core.config import OutputsConfig, load_config
from pipeline.core.records import Contacts
from pipeline.outputs import outcomes
from pipeline.outputs.outcomes import bootstrap_interval, clinical_outcomes, outcome_entries, outcome_names
from pipeline.simulator.clinical import simulate_motion
from pipeline.simulator.motion import draw_participant

KEYFRAME_STEP = 20
"""The simulator's dense 600 Hz clock every 20th sample: 30 Hz keyframes."""
CONFIG = OutputsConfig(ci_samples=60)
STEP_BASED = ("cadence", "step_time", "step_length", "stride_time", "stride_length", "step_width")


@functools.lru_cache(maxsize=4)
def _body(test: str):
    config = load_config().simulator
    sim = simulate_motion(test, draw_participant(1, config.gait), config.camera, np.random.default_rng(0))
    return sim, sim.body.every(KEYFRAME_STEP)


def _outcomes(test: str, sigma_m: float | None, ankle_noise_m: float = 0.0, config=CONFIG):
    sim, body = _body(test)
    joints = body.joints_world_m.copy()
    if ankle_noise_m:
        rng = np.random.default_rng(1)
        joints[:, [3, 6], :2] += rng.normal(0.0, ankle_noise_m, (len(joints), 2, 2))
    sigma = None if sigma_m is None else np.full(joints.shape, sigma_m)
    return clinical_outcomes(body.t_s, joints, body.activity, test, sim.course, Contacts(body.t_s, body.contact),
                             config, sigma)


def _width(entry: dict) -> float:
    return entry["ci95"][1] - entry["ci95"][0]


@pytest.mark.parametrize("test, event", [("10mwt", ("gait_speed",)),
                                         ("tug", ("tug_time", "tug_time.phases.turn")),
                                         ("5xsts", ("five_times_sit_to_stand_time",))])
def test_every_outcome_has_an_interval_that_contains_its_value_and_widens_with_the_sigmas(test, event):
    out = _outcomes(test, 0.02)
    wider = outcome_entries(_outcomes(test, 0.06))
    entries = outcome_entries(out)
    assert set(event) <= set(entries)
    if test != "5xsts":
        assert set(STEP_BASED) <= set(entries)
    for name, entry in entries.items():
        assert entry["ci95_method"], name
        lo, hi = entry["ci95"]
        assert lo <= entry["value"] <= hi, name  # the simulator's strides are all alike: some widths are 0
    for name in event:
        assert _width(entries[name]) > 0, name
        assert entries[name]["ci95_method"].startswith("sampled skeletons")
        assert _width(wider[name]) > _width(entries[name]), name
    same = outcome_entries(_outcomes(test, 0.02))
    assert all(same[n]["ci95"] == entries[n]["ci95"] for n in entries)  # seeded


def test_the_gait_speed_interval_is_the_crossing_times_error():
    """The whole skeleton off by sigma along the course (the graph's joints share the root's error), each
    crossing is off by sigma / v and the speed by sqrt(2) sigma / T: linearised propagation agrees."""
    sim, body = _body("10mwt")
    sigma_m = 0.03
    cov = np.kron(np.ones((7, 7)), np.eye(3)) * sigma_m ** 2  # one rigid offset per keyframe
    config = dataclasses.replace(CONFIG, ci_samples=300, crossing_window_s=0.0)
    out = clinical_outcomes(body.t_s, body.joints_world_m, body.activity, "10mwt", sim.course, None, config,
                            np.full(body.joints_world_m.shape, sigma_m), np.broadcast_to(cov, (len(body.t_s), 21, 21)))
    speed = out["gait_speed"]
    expected_half = 1.96 * np.sqrt(2.0) * sigma_m / speed["time_s"]
    assert _width(speed) / 2 == pytest.approx(expected_half, rel=0.2)


def test_step_based_intervals_widen_with_noisier_footprints():
    clean, noisy = outcome_entries(_outcomes("10mwt", 0.02)), outcome_entries(_outcomes("10mwt", 0.02, ankle_noise_m=0.03))
    for name in ("step_length", "stride_length", "step_width"):
        assert noisy[name]["ci95_method"] == "bootstrap over steps"
        assert _width(noisy[name]) > _width(clean[name]), name


def test_one_stride_gives_a_null_interval_with_its_reason():
    ci = bootstrap_interval(np.array([1.1, np.nan]), lambda x: np.mean(x, axis=-1), CONFIG, "stride_length", 4)
    assert ci["ci95"] is None and "1 step(s)" in ci["ci95_note"]


def test_without_joint_sigmas_the_event_intervals_are_null_with_their_reason():
    out = _outcomes("10mwt", None)
    assert out["gait_speed"]["ci95"] is None
    assert out["gait_speed"]["ci95_note"] == "no joint sigmas for this estimate"
    assert out["step_length"]["ci95"] is not None  # the bootstrap needs none


def _event_names(test: str) -> list[str]:
    return [n for n in outcome_names(test) if n == "gait_speed" or n.startswith(("tug_time", "five_times"))]


@pytest.mark.parametrize("test, course", [("10mwt", None), ("10mwt", {}), ("tug", None), ("5xsts", None)])
def test_the_outcomes_of_a_batch_of_sampled_skeletons_are_those_of_each_skeleton_alone(test, course, monkeypatch):
    """The intervals measure the sampled skeletons all at once; each one's values are what the outcome
    functions give it alone (recording course or each skeleton's own detected walk), whatever the batch."""
    sim, body = _body(test)
    course = sim.course if course is None else course
    t_s, joints, activity = body.t_s, body.joints_world_m, body.activity
    config = dataclasses.replace(CONFIG, ci_samples=5)
    (skeletons,) = outcomes.sampled_skeletons(t_s, joints, np.full(joints.shape, 0.03), config)
    monkeypatch.setattr(outcomes, "SAMPLE_BATCH_DRAWS", 1)  # one skeleton per batch: the same draws
    alone = list(outcomes.sampled_skeletons(t_s, joints, np.full(joints.shape, 0.03), config))
    assert skeletons.shape == (len(t_s), 5, 7, 3) and len(alone) == 5
    assert all(np.array_equal(a[:, 0], skeletons[:, s]) for s, a in enumerate(alone))
    names = _event_names(test)
    batch = outcomes._event_outcomes(t_s, skeletons, activity, test, course, names, config)
    for s in range(5):
        one = skeletons[:, s]
        if test == "10mwt":
            expected = {"gait_speed": outcomes.timed_walk(t_s, one, activity, test, course, config)["value"]}
        else:
            transitions, _ = outcomes.sit_stand_transitions(t_s, one, activity, config)
            if test == "tug":
                tug = outcomes.timed_up_and_go(t_s, one, transitions, config)
                expected = {"tug_time": tug["value"]} | {f"tug_time.phases.{k}": v["value"]
                                                         for k, v in tug["phases"].items()}
            else:
                expected = {"five_times_sit_to_stand_time": outcomes.five_times_sit_to_stand(t_s, transitions)["value"]}
        assert set(expected) == set(names)
        assert {n: batch[n][s] for n in names} == expected


def test_running_medians_match_nanmedian_over_the_padded_windows():
    rng = np.random.default_rng(3)
    x = rng.normal(size=(40, 3))
    gappy = x.copy()
    gappy[[5, 30], 1] = np.nan
    for values in (x, gappy, x[:4]):
        for size in (2, 4, 7):
            before, after = outcomes._running_medians(values, size)
            for k in range(len(values)):
                np.testing.assert_array_equal(before[k], np.nanmedian(values[max(k - size + 1, 0):k + 1], axis=0))
                np.testing.assert_array_equal(after[k], np.nanmedian(values[k:k + size], axis=0))
