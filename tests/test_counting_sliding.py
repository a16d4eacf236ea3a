"""The counting and sliding-average scores equal the DESIGN formulas, computed here in float64."""
import numpy as np
import pytest

import tempjax as tj
from helpers import random_map_history


@pytest.fixture
def history():
    return random_map_history(11, num_features=60, num_steps=15)


def test_static_is_one(history):
    model = tj.models.static()
    np.testing.assert_array_equal(np.asarray(model.predict(tj.fit(model, history), 0.0)), 1.0)


def test_sum_is_matched_minus_mismatched(history):
    states = np.where(history.mask, history.states, 0)
    expected = (states == 1).sum(1) - (states == -1).sum(1)
    model = tj.models.sum()
    np.testing.assert_array_equal(np.asarray(model.predict(tj.fit(model, history), 0.0)), expected)


@pytest.mark.parametrize("w", [0.0, 0.5, 2.0, 7.0])
def test_weighted_sum(history, w):
    states = np.where(history.mask, history.states, 0)
    expected = (states == 1).sum(1) - w * (states == -1).sum(1)
    model = tj.models.weighted_sum(w)
    np.testing.assert_allclose(np.asarray(model.predict(tj.fit(model, history), 0.0)), expected,
                               rtol=1e-6)


@pytest.mark.parametrize("tau", [600.0, 43200.0, 1e7])
def test_sliding_average_formula(history, tau):
    later = history.times[history.mask].max() + 3600.0
    weights = np.where(history.mask, np.exp(-(later - history.times) / tau), 0.0)
    numerator = (weights * history.states).sum(1)
    denominator = weights.sum(1)
    with np.errstate(invalid="ignore", divide="ignore"):
        expected = np.where(denominator > 0, numerator / denominator, 0.0)
    model = tj.models.sliding_average(tau)
    actual = np.asarray(model.predict(tj.fit(model, history), later))
    np.testing.assert_allclose(actual, expected, atol=1e-5)


def test_sliding_average_without_observations_is_zero():
    history = tj.History.from_events(np.zeros((3, 2)), np.ones((3, 2)),
                                     mask=np.array([[0, 0], [1, 0], [0, 1]], bool))
    model = tj.models.sliding_average(100.0)
    np.testing.assert_allclose(np.asarray(model.predict(tj.fit(model, history), 10.0)), [0, 1, 1])


def test_sliding_average_survives_long_gaps():
    """Observations a year apart with tau = 1 minute neither overflow nor underflow to NaN."""
    times = np.array([[0.0, 3.15e7, 3.15e7 + 60.0]])
    history = tj.History.from_events(times + 1.7e9, np.array([[1, -1, 1]]))
    model = tj.models.sliding_average(60.0)
    score = float(model.predict(tj.fit(model, history), 1.7e9 + 3.2e7)[0])
    expected = (np.exp(-1.0) * -1 + 1) / (np.exp(-1.0) + 1)
    assert score == pytest.approx(expected, abs=1e-6)
