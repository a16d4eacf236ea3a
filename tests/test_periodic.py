"""The periodic model finds periods off FreMEn's grid, keeps clock periods, predicts the door."""
import numpy as np
import pytest

import tempjax as tj
from tempjax.models.periodic import INITIAL_CAPACITY

HOUR = 3600.0
DAY = 86400.0
PERIOD = 26.3 * HOUR  # between FreMEn's candidates 28 h (week / 6) and 24 h (week / 7)


def synthetic(phases, amplitude=2.0, days=40, seed=0, epoch=1.7e9):
    """Events every 10 min; logit p = -0.3 + amplitude cos(2 pi t / 26.3 h + phase), one per phase."""
    rng = np.random.default_rng(seed)
    times = epoch + np.arange(0.0, days * DAY, 600.0)
    angle = 2 * np.pi * times[None] / PERIOD + np.asarray(phases)[:, None]
    logits = -0.3 + amplitude * np.cos(angle)
    states = (rng.random(logits.shape) < 1 / (1 + np.exp(-logits))).astype(int)
    return times, states


def fitted_periods(state):
    return 2 * np.pi / np.asarray(state.stats.frequencies)[: state.num_features]


def test_recovers_an_off_grid_period():
    times, states = synthetic([0.7])
    model = tj.models.periodic(order=1)
    state = tj.fit(model, tj.History.from_events(times[None], states))
    assert abs(fitted_periods(state)[0, 0] / PERIOD - 1) < 0.005
    # Far above the buffer's initial width: the public update grew it to hold everything.
    assert int(state.stats.count[0]) == len(times) > INITIAL_CAPACITY


def test_shared_frequencies_per_map_with_own_coefficients():
    times, states = synthetic([0.0, 2.0, 4.0])
    other_times, other_states = synthetic([1.0], seed=1)
    history = tj.History.from_maps(np.stack([times, other_times + 300.0]),
                                   np.concatenate([states, other_states]), [0, 0, 0, 1])
    model = tj.models.periodic(order=1, shared=True)
    for layout in (history, tj.History.from_events(history.times, history.states)):
        state = tj.fit(model, layout)
        periods = fitted_periods(state)[:, 0]
        assert periods[0] == periods[1] == periods[2]  # one map, one frequency
        assert abs(periods[0] / PERIOD - 1) < 0.005 and abs(periods[3] / PERIOD - 1) < 0.005
        # Each feature keeps its own phase: the predictions of the three differ as their phases do.
        centre = np.asarray(state.stats.centre)[:3]
        coefficients = np.asarray(state.stats.coefficients)[:3, :, 0]
        phase = np.arctan2(coefficients[:, 1], coefficients[:, 0]) - 2 * np.pi * (
            centre + layout.origin) / periods[0]
        steps = np.angle(np.exp(1j * (phase[1:] - phase[:-1])))
        np.testing.assert_allclose(steps, [-2.0, -2.0], atol=0.15)


def test_clock_periods_stay_exact_and_growing_updates_equal_one_fit():
    """A daily pattern keeps FreMEn's exact 24 h; two updates that cross the buffer's initial width
    give the batch fit."""
    rng = np.random.default_rng(2)
    times = 1.7e9 + np.sort(rng.uniform(0, 30 * DAY, 200))
    probability = 1 / (1 + np.exp(-2.5 * np.cos(2 * np.pi * times / DAY)))
    states = (rng.random((2, 200)) < probability).astype(int)
    history = tj.History.from_events(np.stack([times, times]), states)
    model = tj.models.periodic(order=1)
    batch = tj.fit(model, history)
    np.testing.assert_allclose(fitted_periods(batch)[:, 0], DAY, atol=0.05)  # float32 of 2 pi / day
    first, second = history.before(times[100]), history.after(times[100])
    state = model.update(model.update(model.init(2), first), second)
    query = times[-1] + np.linspace(0, 2 * DAY, 7)
    np.testing.assert_allclose(np.asarray(model.predict(state, query)),
                               np.asarray(model.predict(batch, query)), atol=1e-5)


def test_kernel_update_keeps_the_latest_observations_it_has_room_for():
    model = tj.models.periodic(order=1)
    times = np.arange(INITIAL_CAPACITY + 40, dtype=float) * 60.0
    history = tj.History.from_events(times[None], np.ones((1, len(times)), int))
    stats = model.kernel.update(model.init(1).stats, history.observations(pad=True,
                                                                          num_features=8))
    assert int(stats.count[0]) == INITIAL_CAPACITY
    np.testing.assert_array_equal(np.asarray(stats.times[0]), times[40:])


def test_bad_parameters():
    with pytest.raises(ValueError, match="order"):
        tj.models.periodic(order=0)
    with pytest.raises(ValueError, match="max_period"):
        tj.models.periodic(max_period=3600)
    with pytest.raises(ValueError, match="order = 90"):
        tj.models.periodic(order=90)
    with pytest.raises(TypeError, match="shared"):
        tj.models.periodic(shared="yes")
    for bad in ({"l2": -1.0}, {"learning_rate": 0.0}, {"tolerance": float("nan")},
                {"check_every": 0}, {"steps": -1}, {"newton_steps": -2}):
        with pytest.raises(ValueError):
            tj.models.periodic(**bad)


def read_door(folder):
    def read(name):
        values = np.loadtxt(folder / "greg_door" / name)
        return tj.History.from_events(values[:, 0][None], values[:, 1][None].astype(int))
    return read("training_data.txt"), [read(f"test_week_{week}.txt") for week in range(1, 5)]


def test_door_weeks_1_to_4(data):
    """Below the 10-minute time-of-week histogram (0.0672) and FreMEn's best order (0.0684)."""
    if not (data / "greg_door").is_dir():
        pytest.skip("greg_door is not in the data folder")
    training, weeks = read_door(data)
    model = tj.models.periodic(order=8)
    state = tj.fit(model, training)
    errors = [(np.asarray(model.predict(state, week.times[0])) - (week.states[0] == 1)) ** 2
              for week in weeks]
    mse = float(np.concatenate(errors, axis=1).mean())
    assert mse < 0.0672
    # The door keeps clock time: every fitted period is one of FreMEn's, max_period // k.
    periods = fitted_periods(state)[0]
    harmonics = 604800 / periods
    np.testing.assert_allclose(harmonics, np.round(harmonics), atol=1e-3)


def test_starting_spectrum_is_fremens():
    """The start's candidate powers are FreMEn's |c_k|^2, over several blocks of times."""
    import jax.numpy as jnp

    from tempjax.history import Observations
    from tempjax.models.fremen import stats_coefficients
    from tempjax.models.periodic import _candidate_power

    rng = np.random.default_rng(3)
    features, width = 5, 300  # three blocks of the spectrum's loop, the last one partial
    centred = np.sort(rng.uniform(-20 * DAY, 20 * DAY, (features, width)), axis=1)
    valid = rng.random((features, width)) < 0.8
    probability = 1 / (1 + np.exp(-2 * np.cos(2 * np.pi * centred / (rng.choice([12, 24, 168],
                                                                                (features, 1))
                                                                     * HOUR))))
    hits = valid & (rng.random((features, width)) < probability)
    centred = np.where(valid, centred, 0.0).astype(np.float32)
    x, weight = hits.astype(np.float32), valid.astype(np.float32)
    n = weight.sum(axis=1, keepdims=True)
    deviation = (x - (x * weight).sum(axis=1, keepdims=True) / n) * weight / n
    power = np.asarray(_candidate_power(jnp.asarray(centred), jnp.asarray(deviation), 604800))
    kernel = tj.models.fremen(order=0).kernel
    stats = kernel.update(kernel.init(features),
                          Observations(jnp.asarray(hits, jnp.int8), jnp.asarray(centred),
                                       jnp.asarray(valid), None))
    expected = np.sum(np.asarray(stats_coefficients(stats)) ** 2, axis=1)
    assert power.shape == expected.shape == (features, 84)
    np.testing.assert_allclose(power, expected, rtol=1e-3, atol=1e-6 * expected.max())
    np.testing.assert_array_equal(np.argsort(-power, axis=1, kind="stable")[:, :4],
                                  np.argsort(-expected, axis=1, kind="stable")[:, :4])
