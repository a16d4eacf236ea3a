"""Warped hypertime: a short daily event, EM against plain numpy, the period choice, parameters."""
import numpy as np
import pytest

import tempjax as tj
from tempjax.models.hypertime import fit_mixtures

DAY = 86400.0
EPOCH = 1_700_000_000


def daily_event(seed, days, start_hour=7.0, hours=2.0, step=900):
    """States every `step` s: +1 with probability 0.95 in [start_hour, start_hour + hours) of
    every day, 0.03 otherwise."""
    rng = np.random.default_rng(seed)
    times = EPOCH + np.arange(0, days * DAY, step, dtype=np.int64)
    hour = np.mod(times, DAY) / 3600.0
    inside = (hour >= start_hour) & (hour < start_hour + hours)
    states = (rng.random(len(times)) < np.where(inside, 0.95, 0.03)).astype(np.int8)
    return times, states


def test_a_short_daily_event_that_few_harmonics_cannot_follow():
    times, states = daily_event(0, 21)
    training, test = slice(0, 14 * 96), slice(14 * 96, None)
    history = tj.History.from_events(times[None, training], states[None, training])
    outcomes = states[test] == 1
    hypertime = tj.models.hypertime(periods=2, components=2)
    state = tj.fit(hypertime, history)
    # The expansion's first period is the day (week / 7 among FreMEn's candidates).
    assert hypertime.params["periods"] == 2
    assert tj.models.fremen().params["periods"][int(state.stats.index[0, 0])] == DAY
    scores = {"hypertime": np.asarray(hypertime.predict(state, times[test]))[0]}
    for order in (1, 2):
        fremen = tj.models.fremen(order=order)
        scores[f"fremen {order}"] = np.asarray(fremen.predict(tj.fit(fremen, history),
                                                              times[test]))[0]
    brier = {name: tj.evaluation.brier_score(p, outcomes) for name, p in scores.items()}
    assert brier["hypertime"] < 0.6 * min(brier["fremen 1"], brier["fremen 2"]), brier
    event = (np.mod(times[test], DAY) >= 7.25 * 3600) & (np.mod(times[test], DAY) < 8.75 * 3600)
    assert scores["hypertime"][event].mean() > 0.8
    assert scores["hypertime"][~event].mean() < 0.15


def numpy_em(points, member, components, iterations, regularization):
    """One class of one feature, the documented EM written plainly in float64."""
    y = points[member]
    n, dimensions = y.shape
    angle = np.arctan2(y[:, 1], y[:, 0])
    order = np.argsort(angle, kind="stable")
    ranks = np.minimum(np.floor((np.arange(components) + 0.5) * n / components).astype(int),
                       n - 1)
    means = y[order[ranks]]
    centred = y - y.mean(axis=0)
    covariances = np.stack([centred.T @ centred / n] * components)
    weights = np.full(components, 1.0 / components)
    for _ in range(iterations):
        regularised = covariances + regularization * np.eye(dimensions)
        log_joint = np.empty((components, n))
        for c in range(components):
            diff = y - means[c]
            inverse = np.linalg.inv(regularised[c])
            log_joint[c] = (np.log(max(weights[c], 1e-30))
                            - 0.5 * np.einsum("nd,de,ne->n", diff, inverse, diff)
                            - 0.5 * np.log(np.linalg.det(regularised[c]))
                            - 0.5 * dimensions * np.log(2 * np.pi))
        log_joint -= log_joint.max(axis=0)
        responsibility = np.exp(log_joint) / np.exp(log_joint).sum(axis=0)
        mass = responsibility.sum(axis=1)
        means = responsibility @ y / mass[:, None]
        covariances = np.stack([(responsibility[c, :, None] * (y - means[c])).T @ (y - means[c])
                                / mass[c] for c in range(components)])
        weights = mass / n
    return weights, means, covariances + regularization * np.eye(dimensions)


def test_em_matches_plain_numpy():
    rng = np.random.default_rng(3)
    features, steps, components, iterations, regularization = 3, 50, 2, 12, 1e-3
    angles = np.concatenate([rng.normal(1.0, 0.3, (features, steps // 2)),
                             rng.normal(-2.0, 0.5, (features, steps - steps // 2))], axis=1)
    second = rng.uniform(-np.pi, np.pi, (features, steps))
    points = np.stack([np.cos(angles), np.sin(angles), np.cos(second), np.sin(second)], axis=-1)
    hits = rng.random((features, steps)) < 0.5
    valid = np.ones((features, steps), bool)
    valid[0, -5:] = False  # padding takes no part
    membership = np.stack([valid & hits, valid & ~hits], axis=1).astype(np.float32)
    counts, log_weights, means, whitening, _ = fit_mixtures(
        points.astype(np.float32), membership, np.arctan2(points[..., 1], points[..., 0]),
        components, iterations, regularization)
    for f in range(features):
        for s in range(2):
            member = membership[f, s] > 0
            weights, expected_means, covariances = numpy_em(points[f], member, components,
                                                            iterations, regularization)
            assert float(counts[f, s]) == member.sum()
            np.testing.assert_allclose(np.exp(np.asarray(log_weights[f, s])), weights, atol=2e-4)
            np.testing.assert_allclose(np.asarray(means[f, s]), expected_means, atol=2e-4)
            factor = np.linalg.inv(np.asarray(whitening[f, s], np.float64))
            np.testing.assert_allclose(factor @ np.swapaxes(factor, -1, -2), covariances,
                                       atol=2e-4)


def test_given_periods_are_used_as_given():
    times, states = daily_event(0, 14)  # the expansion's first period is the day (test above)
    history = tj.History.from_events(times[None], states[None])
    given = tj.models.hypertime(periods=[DAY], components=2)
    chosen = tj.models.hypertime(periods=1, components=2)
    assert given.params["periods"] == (DAY,)
    query = times[-1] + np.arange(0, DAY, 3600)
    np.testing.assert_allclose(np.asarray(given.predict(tj.fit(given, history), query)),
                               np.asarray(chosen.predict(tj.fit(chosen, history), query)),
                               atol=1e-6)


def test_untrained_and_one_sided_features():
    history = tj.History.from_events(EPOCH + np.arange(0, 20 * 3600, 3600)[None].repeat(2, 0),
                                     np.array([[1] * 20, [0] * 20]))
    model = tj.models.hypertime(periods=1, components=1)
    scores = np.asarray(model.predict(tj.fit(model, history), EPOCH + 30 * 3600.0))
    np.testing.assert_array_equal(scores, [1.0, 0.0])
    assert float(model.predict(model.init(1), 0.0)[0]) == 0.5


@pytest.mark.parametrize("params, name", [({"components": 0}, "components"),
                                          ({"periods": 0}, "periods"),
                                          ({"periods": [DAY, -1.0]}, "periods"),
                                          ({"periods": [0.0]}, "periods"),
                                          ({"iterations": 0}, "iterations")])
def test_bad_parameters_name_themselves(params, name):
    with pytest.raises(ValueError, match=name):
        tj.models.hypertime(**params)


def test_command_line_option_reads_a_count_or_periods():
    option = {o.name: o for o in tj.models.registry.spec("hypertime").options}["periods"]
    assert option.parse("3") == 3
    assert option.parse("86400,43200") == (86400.0, 43200.0)
    assert option.parse("86400,") == (86400.0,)
    with pytest.raises(ValueError):
        option.parse("day")
