"""Clinical outcomes on simulated ground truth reproduce the simulator's own parameters and labels."""

import dataclasses
import functools
import json

import numpy as np
import pytest

from pipeline.core.config import OutputsConfig, load_config
from pipeline.outputs.outcomes import (
    ANGLE_NAMES,
    OUTCOME_DEFINITIONS,
    clinical_outcomes,
    events_from_contacts,
    events_from_kinematics,
    joint_angles,
    outcome_definitions,
    sit_stand_transitions,
)
from pipeline.outputs.report import OUTCOME_ORDER
from pipeline.core.records import ACTIVITIES, Contacts, true_runs
from pipeline.simulator.clinical import simulate_motion
from pipeline.simulator.motion import draw_participant

TRUTH_STEP = 3
"""The simulator's dense 600 Hz clock every 3rd sample: the 200 Hz of truth/joints.csv."""


def _simulate(test: str, participant: int, seed: int = 0):
    config = load_config().simulator
    p = draw_participant(participant, config.gait)
    sim = simulate_motion(test, p, config.camera, np.random.default_rng(seed))
    return p, sim, sim.body.every(TRUTH_STEP)


def _outcomes(sim, body, **kwargs):
    contacts = kwargs.pop("contact", Contacts(body.t_s, body.contact))
    return clinical_outcomes(body.t_s, body.joints_world_m, body.activity, kwargs.pop("test"),
                             kwargs.pop("course", sim.course), contacts, **kwargs)


def _label_runs(t_s, activity, name):
    return [(t_s[a], t_s[min(b, len(t_s) - 1)]) for a, b in true_runs(activity == ACTIVITIES.index(name))]


@pytest.mark.parametrize("participant", [1, 2, 4])
def test_10mwt_speed_cadence_and_steps_match_the_participant(participant):
    p, sim, body = _simulate("10mwt", participant)
    out = _outcomes(sim, body, test="10mwt")
    speed = out["gait_speed"]
    assert speed["unit"] == "m/s" and speed["distance_m"] == 6.0 and speed["course"] == "recording course"
    assert speed["value"] == pytest.approx(p.speed_m_s, rel=0.01)
    assert speed["time_s"] == pytest.approx(6.0 / p.speed_m_s, rel=0.01)
    assert out["cadence"]["unit"] == "steps/min"
    assert out["cadence"]["value"] == pytest.approx(p.cadence_steps_min, abs=0.2)
    assert out["step_time"]["value"] == pytest.approx(p.step_time_s, abs=0.003)
    # right and left steps alternate (1 +- a/2) times the mean step
    assert out["step_length"]["right"] == pytest.approx(p.step_length_m * (1 + p.asymmetry / 2), abs=0.005)
    assert out["step_length"]["left"] == pytest.approx(p.step_length_m * (1 - p.asymmetry / 2), abs=0.005)
    assert out["step_length"]["value"] == pytest.approx(p.step_length_m, abs=0.015)
    assert out["stride_length"]["value"] == pytest.approx(2 * p.step_length_m, abs=0.01)
    assert out["stride_time"]["value"] == pytest.approx(2 * p.step_time_s, abs=0.005)
    assert out["step_width"]["value"] == pytest.approx(p.step_width_m, abs=0.003)
    lo, hi = speed["frames"]
    assert body.t_s[lo] >= speed["t_start_s"] and body.t_s[hi - 1] < speed["t_end_s"] <= body.t_s[hi]
    assert out["cadence"]["t_start_s"] >= speed["t_start_s"] and out["cadence"]["t_end_s"] <= speed["t_end_s"]
    assert out["events"]["source"] == "contacts" and out["notes"] == []
    assert "tug_time" not in out and "five_times_sit_to_stand_time" not in out
    json.dumps(out, allow_nan=False)


def test_10mwt_without_course_detects_the_walk():
    p, sim, body = _simulate("10mwt", 3)
    out = _outcomes(sim, body, test="10mwt", course={})
    assert out["gait_speed"]["course"].startswith("detected")
    assert out["gait_speed"]["value"] == pytest.approx(p.speed_m_s, rel=0.02)


def test_4m_gait_speed_uses_its_4_m_zone():
    p, sim, body = _simulate("gait4m", 2)
    out = _outcomes(sim, body, test="gait4m")
    assert out["gait_speed"]["distance_m"] == 4.0
    assert out["gait_speed"]["value"] == pytest.approx(p.speed_m_s, rel=0.02)


def test_a_walk_too_short_for_the_zone_is_absent_with_a_note():
    _, sim, body = _simulate("gait4m", 2)
    out = _outcomes(sim, body, test="10mwt", course={})
    assert "gait_speed" not in out
    assert any(n.startswith("gait_speed: the pelvis does not cross") for n in out["notes"])


@pytest.mark.parametrize("participant", [1, 2])
def test_tug_time_matches_the_label_changes(participant):
    p, sim, body = _simulate("tug", participant)
    start = _label_runs(body.t_s, body.activity, "standing_up")[0][0]
    end = _label_runs(body.t_s, body.activity, "sitting_down")[-1][1]
    out = _outcomes(sim, body, test="tug")
    tug = out["tug_time"]
    # the kinematic start and end lie within 5 % of a transition of the labels' (which follow the motion)
    assert tug["t_start_s"] == pytest.approx(start, abs=0.05 * p.transition_s)
    assert tug["t_end_s"] == pytest.approx(end, abs=0.05 * p.transition_s)
    assert tug["value"] == pytest.approx(end - start, abs=0.2 * p.transition_s)
    labelled = _outcomes(sim, body, test="tug", config=OutputsConfig(sit_stand_source="activity"))["tug_time"]
    assert labelled["value"] == pytest.approx(end - start, abs=1e-9) and labelled["source"] == "activity labels"
    phases = tug["phases"]
    assert list(phases) == ["sit_to_stand", "walk_out", "turn", "walk_back", "turn_and_sit"]
    bounds = [ph["t_start_s"] for ph in phases.values()] + [phases["turn_and_sit"]["t_end_s"]]
    assert bounds[0] == tug["t_start_s"] and bounds[-1] == tug["t_end_s"] and np.all(np.diff(bounds) > 0)
    assert sum(ph["value"] for ph in phases.values()) == pytest.approx(tug["value"], abs=1e-3)
    assert 1.0 < phases["turn"]["value"] < 4.0
    # the turn happens out at the far end, ~3 m from the chair
    turn = (body.t_s >= phases["turn"]["t_start_s"]) & (body.t_s <= phases["turn"]["t_end_s"])
    pelvis = 0.5 * (body.joints_world_m[:, 1] + body.joints_world_m[:, 4])
    assert np.max(np.linalg.norm(pelvis[turn, :2] - sim.course["chair_xy_m"], axis=-1)) > 2.5
    assert "cadence" in out and "gait_speed" not in out


@pytest.mark.parametrize("participant", [1, 2])
def test_tug_cadence_counts_every_step_of_the_walk_and_is_robust_to_late_turn_steps(participant):
    """TUG cadence: the steps from standing up to the turn-and-sit, turns included. A heel strike marked
    0.1 s late inside the walk (as the IMU contact classifier does around turns on the bench) lengthens
    one step and shortens the next by as much: the cadence does not move. Counting straight steps only
    (the old definition) cut the walk at the turn, where such an error stays whole."""
    p, sim, body = _simulate("tug", participant)
    out = _outcomes(sim, body, test="tug")
    walk, cadence = out["tug_time"]["walk"], out["cadence"]
    assert walk["t_start_s"] == out["tug_time"]["phases"]["walk_out"]["t_start_s"]
    assert walk["t_end_s"] == out["tug_time"]["phases"]["turn_and_sit"]["t_start_s"]
    assert walk["t_start_s"] <= cadence["t_start_s"] < cadence["t_end_s"] <= walk["t_end_s"]
    strikes = sim.events.t_s[sim.events.kind == "heel_strike"]
    inside = strikes[(strikes >= walk["t_start_s"]) & (strikes <= walk["t_end_s"])]
    assert cadence["n"] == len(inside) - 1  # every step of the walk, the turn's too
    assert cadence["value"] == pytest.approx(p.cadence_steps_min, abs=0.2)
    contact = body.contact.copy()
    turn_start = out["tug_time"]["phases"]["turn"]["t_start_s"]  # the first heel strike into the turn, late
    i = np.flatnonzero((sim.events.kind == "heel_strike") & (sim.events.t_s > turn_start))[0]
    late = (body.t_s >= sim.events.t_s[i] - 0.01) & (body.t_s < sim.events.t_s[i] + 0.1)
    contact[late, "rl".index(sim.events.foot[i])] = False
    mistimed = _outcomes(sim, body, test="tug", contact=Contacts(body.t_s, contact))
    assert mistimed["events"]["heel_strikes"] == out["events"]["heel_strikes"]
    assert mistimed["cadence"]["n"] == cadence["n"]
    assert mistimed["cadence"]["value"] == pytest.approx(cadence["value"], abs=0.05)


@pytest.mark.parametrize("participant", [1, 2])
def test_5xsts_time_matches_the_label_changes(participant):
    p, sim, body = _simulate("5xsts", participant)
    ups = _label_runs(body.t_s, body.activity, "standing_up")
    assert len(ups) == 5
    out = _outcomes(sim, body, test="5xsts")
    sts = out["five_times_sit_to_stand_time"]
    assert sts["value"] == pytest.approx(ups[4][1] - ups[0][0], abs=0.3)
    assert sts["unit"] == "s" and len(sts["stands"]) == 5 and "fifth" in sts["convention"]
    quick = 0.6 * p.transition_s  # the simulator's 5xSTS stand-up
    for found, (a, b) in zip(sts["stands"], ups):  # within 5 % of a transition of the labels' start and end
        assert found["t_start_s"] == pytest.approx(a, abs=0.05 * quick)
        assert found["t_end_s"] == pytest.approx(b, abs=0.05 * quick)
    labelled = _outcomes(sim, body, test="5xsts", config=OutputsConfig(sit_stand_source="activity"))
    assert labelled["five_times_sit_to_stand_time"]["value"] == pytest.approx(ups[4][1] - ups[0][0], abs=1e-9)
    assert "cadence" not in out and "gait_speed" not in out and "events" not in out


def test_fewer_than_five_stands_is_absent_with_a_note():
    _, sim, body = _simulate("5xsts", 2)
    cut = np.searchsorted(body.t_s, _label_runs(body.t_s, body.activity, "standing_up")[4][0] - 0.5)
    out = clinical_outcomes(body.t_s[:cut], body.joints_world_m[:cut], body.activity[:cut], "5xsts", sim.course)
    assert "five_times_sit_to_stand_time" not in out
    assert out["notes"] == ["five_times_sit_to_stand_time: 4 stand-ups found; the 5xSTS needs 5"]


def test_outcomes_on_a_noisy_copy_agree_with_those_on_truth():
    """The estimate's outcome error is what the benchmark reports: same functions on noisy joints."""
    rng = np.random.default_rng(3)
    for test, key, tolerance in (("10mwt", "gait_speed", 0.02), ("tug", "tug_time", 0.3),
                                 ("5xsts", "five_times_sit_to_stand_time", 0.3)):
        _, sim, dense = _simulate(test, 2)
        body = sim.body.every(20)  # 30 Hz keyframes
        noisy = body.joints_world_m + rng.normal(0.0, 0.01, body.joints_world_m.shape)
        truth = _outcomes(sim, dense, test=test)
        estimate = clinical_outcomes(body.t_s, noisy, None, test, sim.course, Contacts(body.t_s, body.contact))
        assert estimate[key]["value"] == pytest.approx(truth[key]["value"], abs=tolerance), test


def test_events_from_truth_contacts_reproduce_the_simulators_events():
    for test in ("10mwt", "tug"):
        _, sim, body = _simulate(test, 2)
        events = events_from_contacts(body.t_s, body.contact)
        truth = sim.events
        assert len(events.t_s) == len(truth.t_s) > 10
        assert np.array_equal(events.foot, truth.foot) and np.array_equal(events.kind, truth.kind)
        assert np.max(np.abs(events.t_s - truth.t_s)) <= 0.5 / 200 + 1e-9


def test_contact_probabilities_with_glitches_give_clean_events():
    t = np.arange(0, 4, 1 / 30)
    p = np.clip(0.5 + 0.6 * np.sin(2 * np.pi * t), 0, 1)[:, None].repeat(2, 1)  # contact in (k, k + 0.5) s
    p[7, 0] = 0.1  # a one-frame dropout inside the right foot's first contact
    events = events_from_contacts(t, p, 0.5, min_phase_s=0.1)
    for foot in ("r", "l"):
        strikes = events.t_s[(events.foot == foot) & (events.kind == "heel_strike")]
        offs = events.t_s[(events.foot == foot) & (events.kind == "toe_off")]
        assert strikes == pytest.approx([1.0, 2.0, 3.0], abs=0.005)
        assert offs == pytest.approx([0.5, 1.5, 2.5, 3.5], abs=0.005)
    assert np.all(np.diff(events.t_s) >= 0)


def test_kinematic_events_without_contacts():
    p, sim, body = _simulate("10mwt", 2)
    events = events_from_kinematics(body.t_s, body.joints_world_m)
    truth = sim.events
    for kind in ("heel_strike", "toe_off"):
        for foot in ("r", "l"):
            found = events.t_s[(events.kind == kind) & (events.foot == foot)]
            true = truth.t_s[(truth.kind == kind) & (truth.foot == foot)]
            nearest = np.abs(found[:, None] - true[None, :]).min(axis=1)
            assert len(found) >= len(true) - 3 and np.median(nearest) < 0.1, (kind, foot)
    out = clinical_outcomes(body.t_s, body.joints_world_m, body.activity, "10mwt", sim.course, None)
    assert out["events"]["source"] == "kinematics"
    assert out["cadence"]["value"] == pytest.approx(p.cadence_steps_min, abs=1.0)
    assert out["step_length"]["value"] == pytest.approx(p.step_length_m, abs=0.03)


def test_sit_stand_transitions_come_in_pairs_in_time_order():
    _, _, body = _simulate("5xsts", 1)
    transitions, source = sit_stand_transitions(body.t_s, body.joints_world_m, None)
    assert source == "kinematics"
    assert [tr.kind for tr in transitions] == ["stand_up", "sit_down"] * 5
    starts = [tr.t_start_s for tr in transitions]
    assert np.all(np.diff(starts) > 0) and all(tr.t_end_s > tr.t_start_s for tr in transitions)


def _ramp(t: np.ndarray, t0: float, duration: float, a: float, b: float) -> np.ndarray:
    """a before t0, b after t0 + duration, a half-cosine between."""
    u = np.clip((t - t0) / duration, 0.0, 1.0)
    return a + (b - a) * 0.5 * (1.0 - np.cos(np.pi * u))


def _sit_stand_joints(t: np.ndarray, lean_deg: np.ndarray, pelvis_z: np.ndarray) -> np.ndarray:
    """Hips and sternum of a trunk leaning forward (+x) by lean_deg over a pelvis at pelvis_z; legs straight
    down (they do not enter the sit-to-stand timing)."""
    joints = np.zeros((len(t), 7, 3))
    lean = np.deg2rad(lean_deg)
    for side, (h, k, f) in ((-1, (1, 2, 3)), (1, (4, 5, 6))):
        joints[:, h, 1], joints[:, h, 2] = 0.09 * side, pelvis_z
        joints[:, k] = joints[:, h] - [0.0, 0.0, 0.25]
        joints[:, f] = joints[:, k] - [0.0, 0.0, 0.25]
    joints[:, 0, 0], joints[:, 0, 2] = 0.5 * np.sin(lean), pelvis_z + 0.5 * np.cos(lean)
    return joints


@pytest.mark.parametrize("early_lean_deg", [8.0, 4.0, 12.0])
@pytest.mark.parametrize("hold_s", [0.0, 0.4])
def test_transition_times_hold_against_earlier_posture_and_a_held_lean(early_lean_deg, hold_s):
    """A stand-up and a sit-down with the trunk leaning from 8 deg seated to 40 deg and back to 3 deg
    standing. Seated posture shifted 1-2 s away from the transition (a participant settling into the
    chair) and the flexion held at its peak must not move the times: the start is where the lean first
    leaves its level by 5% of the excursion, the end where it comes within 5% of its next level."""
    t = np.arange(0.0, 12.0, 1 / 30)
    rise, fall = 3.0, 7.0  # the trunk starts to lean forward here, for 0.6 s
    lean = (_ramp(t, 1.0, 0.5, early_lean_deg, 8.0) + _ramp(t, rise, 0.6, 0.0, 32.0)
            + _ramp(t, rise + 0.6 + hold_s, 0.8, 0.0, -37.0) + _ramp(t, fall, 0.8, 0.0, 37.0)
            + _ramp(t, fall + 0.8 + hold_s, 0.6, 0.0, -32.0) + _ramp(t, 10.0, 0.5, 0.0, early_lean_deg - 8.0))
    pelvis_z = _ramp(t, rise + 0.5 + hold_s, 1.0, 0.53, 0.9) + _ramp(t, fall + 0.2, 1.0, 0.0, -0.37)
    transitions, _ = sit_stand_transitions(t, _sit_stand_joints(t, lean, pelvis_z), None)
    assert [tr.kind for tr in transitions] == ["stand_up", "sit_down"]
    u = np.arccos(0.9) / np.pi  # a half-cosine covers 5% of its way at this fraction of its duration
    up, down = transitions
    assert up.t_start_s == pytest.approx(rise + u * 0.6, abs=0.1)  # 3 keyframes: the 0.25 s smoothing
    assert down.t_end_s == pytest.approx(fall + 0.8 + hold_s + (1 - u) * 0.6, abs=0.1)


def _pose(hip_deg: float, knee_deg: float, lean_deg: float = 0.0, yaw_deg: float = 0.0) -> np.ndarray:
    """A skeleton facing +x (then turned by yaw): both legs with this hip and knee flexion."""
    lean, hip, knee = np.deg2rad([lean_deg, hip_deg, knee_deg])
    joints = np.zeros((7, 3))
    pelvis = np.array([0.0, 0.0, 0.9])
    joints[0] = pelvis + 0.5 * np.array([np.sin(lean), 0.0, np.cos(lean)])
    thigh_dir = hip - lean  # thigh angle forward of straight down; the trunk-down line is behind by lean
    for side, (h, k, f) in ((-1, (1, 2, 3)), (1, (4, 5, 6))):
        joints[h] = pelvis + np.array([0.0, 0.09 * side, 0.0])
        joints[k] = joints[h] + 0.42 * np.array([np.sin(thigh_dir), 0.0, -np.cos(thigh_dir)])
        shank_dir = thigh_dir - knee
        joints[f] = joints[k] + 0.42 * np.array([np.sin(shank_dir), 0.0, -np.cos(shank_dir)])
    c, s = np.cos(np.deg2rad(yaw_deg)), np.sin(np.deg2rad(yaw_deg))
    return joints @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]).T


@pytest.mark.parametrize("yaw", [0.0, 90.0, 215.0])
def test_joint_angle_definitions(yaw):
    cases = [(0, 0, 0), (30, 0, 0), (-10, 5, 0), (30, 60, 10), (90, 90, 8)]
    t = np.arange(len(cases) * 20) / 30.0
    joints = np.concatenate([np.repeat(_pose(*c, yaw_deg=yaw)[None], 20, 0) for c in cases])
    angles = np.rad2deg(joint_angles(t, joints))
    assert ANGLE_NAMES == ("r_hip_flexion", "r_knee_flexion", "l_hip_flexion", "l_knee_flexion")
    for i, (hip, knee, _) in enumerate(cases):
        k = 20 * i + 10
        assert angles[k] == pytest.approx([hip, knee, hip, knee], abs=1e-6), (hip, knee)


def _written(outcomes: dict) -> dict:
    """Every outcome in a clinical_outcomes dict by dotted name ('tug_time.phases.turn') -> its entry."""
    found = {}
    for key, entry in outcomes.items():
        if isinstance(entry, dict) and ("value" in entry or key == "events"):
            found[key] = entry
            found.update({f"{key}.phases.{p}": e for p, e in entry.get("phases", {}).items()})
    return found


@pytest.mark.parametrize("test", ["10mwt", "gait4m", "tug", "5xsts"])
def test_every_outcome_written_has_its_definition_and_unit(test):
    _, sim, body = _simulate(test, 1)
    written = _written(_outcomes(sim, body, test=test))
    definitions = outcome_definitions(test)
    assert written and set(written) <= set(definitions) <= set(OUTCOME_DEFINITIONS)
    for name, entry in written.items():
        assert entry.get("unit", "count") == definitions[name]["unit"], name
        # every outcome with a value says how its 95% interval is had (ci95 beside it, null with a note)
        assert name == "events" or ("ci95" in entry and entry["ci95_method"] and "interval" in definitions[name])
    for name, d in definitions.items():
        assert set(d) == {"unit", "definition", "source"} | ({"interval"} if name != "events" else set())
        assert all(d.values()) and "{" not in "".join(d.values())  # every template field filled in
    assert set(OUTCOME_ORDER) <= set(OUTCOME_DEFINITIONS)  # every outcome the report and compare show


def test_definitions_state_the_configured_numbers():
    default, changed = outcome_definitions("tug"), outcome_definitions(
        "tug", OutputsConfig(bout_trim_steps=3, turn_rate_deg_s=30.0, sit_stand_source="activity"))
    assert "first and last 2 heel strikes" in default["step_length"]["definition"]
    assert "first and last 3 heel strikes" in changed["step_length"]["definition"]
    assert "faster than 45 deg/s" in default["tug_time.phases.walk_out"]["definition"]
    assert "faster than 30 deg/s" in changed["tug_time.phases.walk_out"]["definition"]
    assert "from kinematics: each rise" in default["tug_time"]["definition"]
    assert "activity labels standing_up" in changed["tug_time"]["definition"]
    assert "2-8 m from the start" in outcome_definitions("10mwt")["gait_speed"]["definition"]
    assert "1-5 m from the start" in outcome_definitions("gait4m")["gait_speed"]["definition"]
    assert "gait_speed" not in default and list(outcome_definitions("5xsts")) == ["five_times_sit_to_stand_time"]


def test_outcomes_config_is_part_of_the_config_tree():
    config = load_config(None, ["outputs.transition_threshold=0.1", "outputs.sit_stand_source=activity"])
    assert config.outputs == dataclasses.replace(OutputsConfig(), transition_threshold=0.1,
                                                 sit_stand_source="activity")


# --- an IMU gap ----------------------------------------------------------------------------------------------


def test_no_contact_event_is_found_inside_or_across_an_unknown_stretch():
    t = np.arange(300) / 30.0
    p = (np.sin(2 * np.pi * t / 1.2) > 0).astype(float)  # a stride of 1.2 s
    p[120:140] = np.nan  # 4.0-4.63 s unknown, in contact before and not after: an edge in there somewhere
    events = events_from_contacts(t, np.stack([p, p], -1))
    assert not np.any((events.t_s > t[119]) & (events.t_s < t[140]))
    known = events_from_contacts(t, np.stack([np.nan_to_num(p, nan=1.0)] * 2, -1))
    outside = (known.t_s < t[119]) | (known.t_s > t[140])
    np.testing.assert_allclose(events.t_s, known.t_s[outside])
    assert len(events.t_s) == np.sum(outside) >= 28


@functools.cache
def _walk():
    """A simulated 10MWT session and its IMUs (learning.contact.ContactCase)."""
    from pipeline.core.config import GaitConfig, ImuConfig
    from pipeline.training_data import contact_cases, simulated_sessions

    session = next(simulated_sessions([1], ["10mwt"], 1, 0, GaitConfig()))
    return session, next(contact_cases(iter([session]), ImuConfig()))


def _gap_walk(gap_s: tuple[float, float] | None, sensors=("r_thigh", "r_shank", "l_thigh", "l_shank")):
    """A simulated 10MWT's keyframes (30 Hz), truth joints there, true events, and the shipped classifier's
    P(contact) from its IMUs cleaned by the perception stage's resampling, without samples in gap_s."""
    from learning.contact import ContactModel
    from learning.train import CONTACT_MODEL
    from perception.imu import resample
    from pipeline.core.records import ImuStream

    session, case = _walk()
    streams = case.streams
    if gap_s is not None:
        lo, hi = gap_s[0] - case.clock_offset_s, gap_s[1] - case.clock_offset_s
        streams = [s if s.sensor not in sensors else
                   ImuStream(s.sensor, s.t_s[keep], s.gyro_rad_s[keep], s.acc_m_s2[keep])
                   for s in streams for keep in [(s.t_s < lo) | (s.t_s >= hi)]]
    uniform = resample(streams, load_config().perception.imu)
    cleaned = [ImuStream(s, uniform.t_s, uniform.gyro_rad_s[k], uniform.acc_m_s2[k])
               for k, s in enumerate(uniform.sensors)]
    body = session.motion.body
    t_s = np.arange(body.t_s[0], body.t_s[-1], 1 / 30.0)
    joints = np.stack([[np.interp(t_s, body.t_s, body.joints_world_m[:, j, a]) for a in range(3)]
                       for j in range(7)]).transpose(2, 0, 1)
    p = ContactModel.load(CONTACT_MODEL).probability_at(cleaned, t_s, case.clock_offset_s)
    return t_s, joints, p, case.events


@pytest.mark.parametrize("sensors", [("r_thigh", "r_shank", "l_thigh", "l_shank"), ("l_shank",)])
def test_gait_events_go_on_after_a_one_second_imu_gap(sensors):
    """1 s without IMU samples mid-walk: heel strikes after it are found as without the gap, and those
    inside it come from foot kinematics at true heel strikes, with a note saying so."""
    from pipeline.outputs.outcomes import gait_events

    gap = (10.0, 11.0)
    t_s, joints, p_full, truth = _gap_walk(None)
    _, _, p_gap, _ = _gap_walk(gap, sensors)
    assert np.isnan(p_gap).any() and np.isfinite(p_gap[t_s > gap[1] + 1.0]).all()
    full, source_full = gait_events(t_s, joints, p_full)
    events, source = gait_events(t_s, joints, p_gap)
    assert source_full == "contacts" and source == "contacts, kinematics in IMU gaps"
    strikes = events.t_s[events.kind == "heel_strike"]
    full_strikes = full.t_s[full.kind == "heel_strike"]
    after = full_strikes[full_strikes > gap[1] + 0.5]
    assert len(after) >= 10
    assert np.sum(strikes > gap[1] + 0.5) >= 0.9 * len(after)
    assert len(strikes) >= 0.9 * len(full_strikes)
    # every heel strike found lies near a true one, those inside the gap included: none invented
    true = truth.t_s[truth.kind == "heel_strike"]
    nearest = np.min(np.abs(strikes[:, None] - true[None, :]), axis=1)
    assert np.all(nearest < 0.15)
    inside = strikes[(strikes > gap[0]) & (strikes < gap[1])]
    assert len(inside) >= 1 and len(np.unique(np.round(inside, 1))) == len(inside)
    out = clinical_outcomes(t_s, joints, None, "10mwt", {}, p_gap)
    assert any("no IMU contact probability" in note and "foot kinematics" in note for note in out["notes"])
    assert out["events"]["heel_strikes"] == len(strikes)
