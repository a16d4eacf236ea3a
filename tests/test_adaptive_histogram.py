"""The adaptive histogram splits its bins where the rate changes, and only there."""
import numpy as np
import pytest

import tempjax as tj

DAY = 86400.0
HOUR = 3600.0


def history_with_rates(rates_by_hour, days=20, step=300.0, seed=0):
    """Observations every `step` s over `days`; P(+1) is rates_by_hour(hour of day)."""
    rng = np.random.default_rng(seed)
    times = np.arange(0.0, days * DAY, step)
    rate = rates_by_hour(np.mod(times, DAY) / HOUR)
    states = (rng.random(len(times)) < rate).astype(int)
    return tj.History.from_events(times[None], states[None]), times, states


def test_splits_where_the_rate_changes_and_not_where_it_does_not():
    history, times, states = history_with_rates(
        lambda hour: np.where((hour >= 6) & (hour < 12), 0.9, 0.1))
    model = tj.models.adaptive_histogram(period=DAY, depth=4)  # 16 base bins of 1.5 h
    state = tj.fit(model, history)
    hours = np.arange(0.75, 24, 1.5)  # the centre of every base bin
    predicted = np.asarray(model.predict(state, hours * HOUR))[0]
    hour = np.mod(times, DAY) / HOUR

    def rate(low, high):
        inside = (hour >= low) & (hour < high)
        return states[inside].mean()

    # The change points 6 h and 12 h are bin edges at the second level: [0, 6) and [6, 12) are
    # leaves, and the constant [12, 24) stays one bin.
    expected = np.where(hours < 6, rate(0, 6), np.where(hours < 12, rate(6, 12), rate(12, 24)))
    np.testing.assert_allclose(predicted, expected, atol=1e-6)


def test_a_short_event_inside_a_bin_is_kept_at_its_resolution():
    # 10:30-12:00 and 12:00-13:30 straddle the middle of the day: the halves of the day have
    # equal rates, but the event's own bins differ from their neighbours.
    history, times, states = history_with_rates(
        lambda hour: np.where((hour >= 10.5) & (hour < 13.5), 0.95, 0.05))
    model = tj.models.adaptive_histogram(period=DAY, depth=4)
    predicted = np.asarray(model.predict(tj.fit(model, history),
                                         np.arange(0.75, 24, 1.5) * HOUR))[0]
    assert predicted[7] > 0.85 and predicted[8] > 0.85  # [10.5, 12) and [12, 13.5)
    assert np.all(np.delete(predicted, [7, 8]) < 0.15)


def test_without_enough_observations_nothing_splits():
    history, times, states = history_with_rates(
        lambda hour: np.where(hour < 12, 0.9, 0.1), days=1, step=4 * HOUR)
    model = tj.models.adaptive_histogram(period=DAY, depth=3, min_observations=5)
    predicted = np.asarray(model.predict(tj.fit(model, history), np.arange(0, 24, 3) * HOUR))[0]
    np.testing.assert_allclose(predicted, states.mean(), atol=1e-6)


def test_an_empty_leaf_takes_the_rate_of_its_ancestor():
    # Observations only in [0, 6 h), with a change at 3 h: [0, 12) splits (its half [0, 6) does),
    # and its empty half [6, 12) takes the rate of [0, 12), the pooled rate of what was observed.
    history, times, states = history_with_rates(lambda hour: np.where(hour < 3, 0.9, 0.1),
                                                days=10)
    hour = np.mod(times, DAY) / HOUR
    observed = hour < 6
    history = tj.History.from_events(times[None, observed], states[None, observed])
    model = tj.models.adaptive_histogram(period=DAY, depth=3)  # 8 base bins of 3 h
    predicted = np.asarray(model.predict(tj.fit(model, history),
                                         np.array([1.5, 4.5, 9.0, 15.0]) * HOUR))[0]
    seen = states[observed]
    first = hour[observed] < 3
    np.testing.assert_allclose(predicted, [seen[first].mean(), seen[~first].mean(), seen.mean(),
                                           seen.mean()], atol=1e-6)
    assert float(model.predict(model.init(1), 0.0)[0]) == 0.5


@pytest.mark.parametrize("params, name", [({"depth": 0}, "depth"), ({"z": 0.0}, "z"),
                                          ({"min_observations": 0}, "min_observations"),
                                          ({"period": -5.0}, "period")])
def test_bad_parameters_name_themselves(params, name):
    with pytest.raises(ValueError, match=name):
        tj.models.adaptive_histogram(**params)


@pytest.mark.parametrize("depth", [1, 3, 6])
def test_more_times_than_bins_give_each_time_its_bins_prediction(depth):
    # Up to 2**depth times follow only their own bins through the tree; more take every bin's
    # prediction once: both give every time the same score.
    history, times, states = history_with_rates(
        lambda hour: np.where((hour >= 7) & (hour < 9), 0.9, 0.2), days=15, step=600.0)
    model = tj.models.adaptive_histogram(period=DAY, depth=depth, min_observations=3)
    state = tj.fit(model, history)
    query = np.random.default_rng(depth).uniform(0, 2 * DAY, (1 << depth) + 3)
    together = np.asarray(model.predict(state, query))
    apart = np.concatenate([np.asarray(model.predict(state, query[i:i + 2]))
                            for i in range(0, len(query), 2)], axis=1)
    np.testing.assert_array_equal(together, apart)
    assert len(np.unique(together)) > 1  # the bins differ: the comparison sees their order
