"""Runs of equal values (pipeline.core.records): activity codes, contact flags."""

import numpy as np
import pytest

from pipeline.core.records import merge_short_runs, runs, true_runs


def test_runs_of_codes():
    starts, stops = runs(np.array([2, 2, 0, 0, 0, 3, 2]))
    np.testing.assert_array_equal(starts, [0, 2, 5, 6])
    np.testing.assert_array_equal(stops, [2, 5, 6, 7])
    starts, stops = runs(np.array([4]))
    assert starts.tolist() == [0] and stops.tolist() == [1]
    starts, stops = runs(np.array([], int))
    assert len(starts) == len(stops) == 0


@pytest.mark.parametrize("mask, expected", [
    ([0, 1, 1, 0, 1], [[1, 3], [4, 5]]),
    ([1, 1, 0], [[0, 2]]),
    ([0, 0], np.zeros((0, 2), int)),
    ([], np.zeros((0, 2), int)),
])
def test_true_runs(mask, expected):
    np.testing.assert_array_equal(true_runs(np.array(mask, bool)), expected)


def test_merge_short_runs_by_length_keeps_the_ends():
    flags = np.array([1, 0, 1, 1, 1, 0, 0, 0, 1, 0], bool)
    np.testing.assert_array_equal(merge_short_runs(flags, lambda a, b: b - a, 2), [1, 1, 1, 1, 1, 0, 0, 0, 0, 0])
    assert flags.tolist() == [1, 0, 1, 1, 1, 0, 0, 0, 1, 0]  # the input is left alone


def test_merge_short_runs_shortest_first_by_time():
    t = np.array([0.0, 0.1, 0.2, 0.3, 0.4, 0.45, 0.55, 0.65, 0.75])
    flags = np.array([0, 0, 1, 1, 0, 1, 1, 1, 0], bool)
    # inner runs: [2, 4) lasts 0.2 s, [4, 5) 0.05 s, [5, 8) 0.3 s; under 0.25 s the 0.05 s one goes first
    # and joins the two runs of True around it into one of 0.55 s, which then stays (flipping [2, 4)
    # first would have left [0, 0, 0, 0, 0, 1, 1, 1, 0])
    duration = lambda a, b: t[b] - t[a]  # noqa: E731
    np.testing.assert_array_equal(merge_short_runs(flags, duration, 0.25), [0, 0, 1, 1, 1, 1, 1, 1, 0])
    np.testing.assert_array_equal(merge_short_runs(flags, duration, 0.6), np.zeros(9, bool))
