"""The simulated route: shapes, determinism, timing, behaviours and consistent ground truth."""
import numpy as np
import pytest

import tempjax as tj
from tempjax.cli import main
from tempjax.datasets.simulate import BEHAVIOURS, DAY, START, WORKING_HOURS, truth_path

SIZE = dict(num_maps=12, features_per_map=60, days=14, traversals_per_day=4)


@pytest.fixture(scope="module")
def route():
    return tj.datasets.simulate_route(**SIZE, seed=3)


def behaviour(route, name):
    return route.behaviour == BEHAVIOURS.index(name)


def test_shapes(route):
    history = route.history
    features, traversals = 12 * 60, 14 * 4
    assert history.layout == "maps"
    assert (history.num_maps, history.num_features, history.num_steps) == (12, features, traversals)
    assert history.keypoints.shape == (features, 6) and history.ids.shape == (features,)
    assert route.shifts.shape == (12, traversals)
    assert route.dx.shape == route.match_probability.shape == (features, traversals)
    assert route.behaviour.shape == route.change_times.shape == route.peak_hours.shape
    np.testing.assert_array_equal(history.feature_map, np.repeat(np.arange(12), 60))


def test_deterministic_for_a_seed(route):
    again = tj.datasets.simulate_route(**SIZE, seed=3)
    assert again.history == route.history
    for field in ("behaviour", "shifts", "dx", "match_probability", "change_times", "peak_hours"):
        np.testing.assert_array_equal(getattr(again, field), getattr(route, field))
    other = tj.datasets.simulate_route(**SIZE, seed=4)
    assert not np.array_equal(other.history.states, route.history.states)


def test_traversals_at_realistic_times(route):
    history = route.history
    visited = history.visit_mask
    times = np.where(visited, history.visit_times, np.nan)
    starts = times[0]
    days = (starts - START) // DAY
    np.testing.assert_array_equal(np.bincount(days.astype(int)), np.full(14, 4))
    hours = (starts - START) % DAY / 3600
    assert (hours >= WORKING_HOURS[0]).all() and (hours < WORKING_HOURS[1]).all()
    assert hours.std() > 3  # several a day, at varying hours
    gaps = np.diff(times, axis=0)[visited[1:]]
    assert gaps.min() >= 1.0 - 1e-3 and gaps.max() <= 3.0 + 1e-3  # a few seconds apart
    # Every map's visits are in time order, and the first map is always visited.
    assert all(np.all(np.diff(row[mask]) > 0) for row, mask in zip(times, visited))
    assert visited[0].all()


def test_dx_agrees_with_states_and_shifts(route):
    """Labelling every match against the true shift with the tolerance gives back the states."""
    history = route.history
    shift = route.shifts[history.feature_map]
    matched = ~np.isnan(route.dx)
    np.testing.assert_array_equal(matched, history.states != 0)
    error = np.abs(route.dx - shift)
    labels = np.where(matched, np.where(error < 30.0, 1, -1), 0)
    np.testing.assert_array_equal(labels, history.states)
    correct = history.states == 1
    assert np.nanstd((route.dx - shift)[correct]) == pytest.approx(3.0, rel=0.1)
    assert np.std(route.dx[history.states == -1]) > 150  # incorrect matches spread widely
    assert np.isnan(route.shifts[~history.visit_mask]).all()
    assert np.nanstd(route.shifts) > 10


def test_behaviours_act_as_named(route):
    history = route.history
    states, times = history.states, history.times
    rate = {name: np.mean(states[behaviour(route, name)][history.mask[behaviour(route, name)]] == 1)
            for name in BEHAVIOURS}
    wrong = {name: np.mean(states[behaviour(route, name)] == -1) for name in BEHAVIOURS}
    assert rate["stable"] > 0.6 > rate["daily"] and rate["noisy"] < 0.25
    assert max(wrong, key=wrong.get) == "noisy"
    change = route.change_times[:, None]
    vanishing, appearing = behaviour(route, "vanishing"), behaviour(route, "appearing")
    assert not (states[vanishing] == 1)[times[vanishing] >= change[vanishing]].any()
    assert not (states[appearing] == 1)[times[appearing] < change[appearing]].any()
    assert (states[vanishing] == 1).any() and (states[appearing] == 1).any()
    daily = behaviour(route, "daily")
    hours = (times[daily] - START) % DAY / 3600
    distance = np.abs((hours - route.peak_hours[daily][:, None] + 12) % 24 - 12)
    near, far = distance < 1.5, distance > 8
    assert np.mean(states[daily][near] == 1) > 0.5 > 0.05 > np.mean(states[daily][far] == 1)
    assert np.isnan(route.change_times[~(vanishing | appearing)]).all()
    assert np.isnan(route.peak_hours[~daily]).all()


def test_match_probability_is_calibrated(route):
    history = route.history
    probability = route.match_probability[history.mask]
    correct = history.states[history.mask] == 1
    assert np.isnan(route.match_probability[~history.mask]).all()
    bins = np.digitize(probability, np.linspace(0, 1, 6)[1:-1])
    for b in range(5):
        inside = bins == b
        if inside.sum() > 500:
            assert correct[inside].mean() == pytest.approx(probability[inside].mean(), abs=0.03)


def test_start_moves_the_clock_only():
    early = tj.datasets.simulate_route(**SIZE, seed=5, start=0)
    late = tj.datasets.simulate_route(**SIZE, seed=5)
    np.testing.assert_array_equal(early.history.states, late.history.states)
    visited = late.history.visit_mask
    np.testing.assert_array_equal(visited, early.history.visit_mask)
    np.testing.assert_allclose(late.history.visit_times[visited] - START,
                               early.history.visit_times[visited], rtol=0, atol=1e-6)


def test_behaviour_fractions():
    only_stable = tj.datasets.simulate_route(**SIZE, behaviour_fractions={"stable": 1.0})
    assert (only_stable.behaviour_names == "stable").all()
    mixed = tj.datasets.simulate_route(**SIZE, behaviour_fractions={"daily": 1, "noisy": 3})
    assert set(mixed.behaviour_names) == {"daily", "noisy"}
    assert np.mean(mixed.behaviour_names == "noisy") == pytest.approx(0.75, abs=0.05)


@pytest.mark.parametrize("bad, message", [
    ({"num_maps": 0}, "num_maps"), ({"days": -1}, "days"), ({"seed": 1.5}, "seed"),
    ({"abort_probability": 2.0}, "abort_probability"), ({"tolerance": 0.0}, "tolerance"),
    ({"behaviour_fractions": {"stabel": 1.0}}, "stabel"),
    ({"behaviour_fractions": {"stable": -1.0}}, "stable"), ({"start": 0.5}, "start"),
    ({"image_size": (640, 0)}, r"image_size\[1\]"),
])
def test_bad_arguments(bad, message):
    with pytest.raises((ValueError, TypeError), match=message):
        tj.datasets.simulate_route(**{**SIZE, **bad})


def test_save_and_load(route, tmp_path):
    path = tmp_path / "route.npz"
    assert route.save(path) == truth_path(path) == tmp_path / "route.truth.npz"
    loaded = tj.datasets.SimulatedRoute.load(path)
    assert loaded.history == route.history == tj.History.load(path)
    for field in ("behaviour", "shifts", "dx", "match_probability", "change_times", "peak_hours"):
        np.testing.assert_array_equal(getattr(loaded, field), getattr(route, field))
    assert loaded.settings == route.settings


def test_simulate_command(tmp_path, capsys):
    out, text = tmp_path / "r.npz", tmp_path / "r.txt"
    code = main(["simulate", "--out", str(out), "--maps", "3", "--features-per-map", "5",
                 "--days", "2", "--seed", "7", "--text", str(text)])
    assert code == 0
    printed = capsys.readouterr().out
    assert "3 maps, 15 features" in printed and str(truth_path(out)) in printed
    route = tj.datasets.SimulatedRoute.load(out)
    expected = tj.datasets.simulate_route(num_maps=3, features_per_map=5, days=2, seed=7)
    assert route.history == expected.history
    from_text = tj.read_history(text)
    np.testing.assert_array_equal(from_text.states[from_text.mask],
                                  expected.history.states[expected.history.mask])
    np.testing.assert_array_equal(from_text.ids, expected.history.ids)


def test_simulate_command_bad_size(tmp_path, capsys):
    assert main(["simulate", "--out", str(tmp_path / "r.npz"), "--maps", "0"]) == 2
    assert "num_maps must be >= 1" in capsys.readouterr().err
