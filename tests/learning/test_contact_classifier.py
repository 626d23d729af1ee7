"""The contact classifier on short simulated walks: accuracy, event timing, events, features, io."""

from dataclasses import replace

import numpy as np
import pytest

from learning.contact import (ContactModel, contact_labels, evaluate_contact, fit_contact,
                              foot_features, match_events, n_features)
from pipeline.core.config import ContactTrainingConfig, GaitConfig, ImuConfig
from pipeline.core.errors import InputError
from pipeline.core.records import GaitEvents
from pipeline.training_data import contact_cases, simulated_sessions

CONFIG = replace(ContactTrainingConfig(), max_samples=30000)


def _cases(participants, tests=("10mwt",)):
    return list(contact_cases(simulated_sessions(participants, tests, 1, 0, GaitConfig()), ImuConfig()))


@pytest.fixture(scope="module")
def model():
    rows, labels = [], []
    for case in _cases([1, 2], ("10mwt", "tug")):
        t, features = foot_features(case.streams, CONFIG.windows_s, CONFIG.lags_s)
        rows.append(features.reshape(-1, features.shape[-1]))
        labels.append(contact_labels(case.truth, t + case.clock_offset_s).reshape(-1))
    return fit_contact(np.concatenate(rows), np.concatenate(labels), CONFIG, "test")


def test_accuracy_and_event_timing_on_a_held_out_walk(model):
    report = evaluate_contact(model, _cases([1001]))
    assert report.accuracy_keyframe >= 0.95 and report.accuracy_imu >= 0.95
    assert report.accuracy_walking_keyframe >= 0.9
    assert report.timing.matched >= 0.9 * report.timing.true_events > 0
    assert report.timing.median_abs_frames(30.0) <= 1.0
    assert set(report.to_dict()) >= {"accuracy_keyframe", "median_abs_event_error_frames"}


def test_features_per_foot_and_missing_sensor(model):
    case = _cases([3])[0]
    t, features = foot_features(case.streams, CONFIG.windows_s, CONFIG.lags_s)
    assert features.shape == (len(t), 2, n_features(CONFIG.windows_s, CONFIG.lags_s)) == (len(t), 2, len(model.weights))
    assert np.isfinite(features).all()
    with pytest.raises(InputError, match="missing l_shank") as info:
        model.probability([s for s in case.streams if s.sensor != "l_shank"], source="rec/imu.csv")
    assert str(info.value).startswith("rec/imu.csv: ")


def test_events_from_a_known_probability(model):
    t = np.arange(200) * 0.01
    p = np.full(200, 0.1)
    p[51:120] = 0.9  # crosses 0.5 half-way between samples 50, 51 and 119, 120
    p[100] = 0.1  # a one-sample dropout inside the contact: merged away
    events = model.events(t, np.stack([p, p], -1))
    assert list(events.kind[events.foot == "r"]) == ["heel_strike", "toe_off"]
    np.testing.assert_allclose(events.t_s[events.foot == "r"], [0.505, 1.195], atol=1e-9)
    timing = match_events(events, GaitEvents(np.array([0.51, 1.19]), np.array(["r", "r"]),
                                             np.array(["heel_strike", "toe_off"])))
    np.testing.assert_allclose(np.sort(timing.errors_s), [-0.005, 0.005], atol=1e-9)


def test_probability_at_keyframes(model):
    case = _cases([5])[0]
    t, p = model.probability(case.streams, case.clock_offset_s)
    frames = np.arange(t[0], t[-1], 1 / 30)
    at = model.probability_at(case.streams, frames, case.clock_offset_s)
    assert at.shape == (len(frames), 2) and np.all((at >= 0) & (at <= 1))
    np.testing.assert_allclose(at[::4], np.stack([np.interp(frames[::4], t, p[:, f]) for f in range(2)], -1))
    truth = contact_labels(case.truth, frames)
    assert np.mean((at > 0.5) == truth) > 0.9


def test_save_load_round_trip(model, tmp_path):
    loaded = ContactModel.load(model.save(tmp_path / "contact.npz"))
    case = _cases([4])[0]
    np.testing.assert_array_equal(loaded.probability(case.streams)[1], model.probability(case.streams)[1])
    assert loaded.windows_s == model.windows_s and loaded.config_hash == "test"


def test_an_imu_gap_stays_local_in_the_features_and_the_events(model):
    """NaN samples (a gap in the perception stage's uniform clock) make the features NaN only within the
    windows' and lags' reach of the gap (a running sum once carried them to the end), and no event is
    timed next to them."""
    from pipeline.core.records import ImuStream

    case = _cases([3])[0]
    gap_s = (8.0, 9.0)
    gapped = []
    for s in case.streams:
        out = ((s.t_s > gap_s[0]) & (s.t_s < gap_s[1]))[:, None]
        gapped.append(ImuStream(s.sensor, s.t_s, np.where(out, np.nan, s.gyro_rad_s), np.where(out, np.nan, s.acc_m_s2)))
    t, full = foot_features(case.streams, CONFIG.windows_s, CONFIG.lags_s)
    _, features = foot_features(gapped, CONFIG.windows_s, CONFIG.lags_s)
    reach = max(CONFIG.windows_s) / 2 + max(abs(lag) for lag in CONFIG.lags_s) + 0.05
    far = (t < gap_s[0] - reach) | (t > gap_s[1] + reach)
    np.testing.assert_allclose(features[far], full[far], rtol=0, atol=1e-9)  # running sums: rounding
    assert np.isnan(features[(t > gap_s[0]) & (t < gap_s[1])]).all(axis=-1).any()
    p_full, p = model.probability_of(full), model.probability_of(features)
    assert np.isfinite(p[far]).all() and np.isnan(p[(t > gap_s[0]) & (t < gap_s[1])]).all()
    events, events_full = model.events(t, p), model.events(t, p_full)
    assert not np.any((events.t_s > gap_s[0] - 0.05) & (events.t_s < gap_s[1] + 0.05))
    away = (events_full.t_s < gap_s[0] - reach) | (events_full.t_s > gap_s[1] + reach)
    kept = (events.t_s < gap_s[0] - reach) | (events.t_s > gap_s[1] + reach)
    np.testing.assert_allclose(events.t_s[kept], events_full.t_s[away], rtol=0, atol=1e-6)
    assert np.sum(events_full.t_s > gap_s[1] + reach) >= 10
