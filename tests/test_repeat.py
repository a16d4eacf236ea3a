"""The repeat loop: one compiled step per traversal equals the pipeline written out on the host,
`replay` equals the steps one after the other, and the simulated route behaves as the loop needs."""
import jax
import numpy as np
import pytest

import tempjax as tj
from helpers import compiled_functions
from tempjax import repeat

S, H = tj.strategies, tj.heading


@pytest.fixture(scope="module")
def route():
    return tj.datasets.simulate_route(num_maps=6, features_per_map=25, days=5, seed=4)


def split(route, train_steps=12):
    """(training History, Visits of the later traversals)."""
    history = route.history
    columns = np.arange(train_steps, history.num_steps)
    visits = repeat.Visits(history.visit_times[:, columns].T, (history.states[:, columns] != 0).T,
                           route.dx[:, columns].T, history.feature_map,
                           visited=history.visit_mask[:, columns].T,
                           expected=route.shifts[:, columns].T)
    first = np.where(history.visit_mask[:, train_steps], history.visit_times[:, train_steps],
                     np.inf).min()
    return history.before(first), visits


def host_step(model, state, strategy_fn, visits, index):
    """The repeat loop at traversal `index`, written out with the public host functions."""
    feature_map, maps = visits.feature_map, visits.num_maps
    scores = np.asarray(model.predict(state, visits.at[index]))
    selected = np.asarray(strategy_fn(scores, feature_map, maps))
    matched, dx = visits.matched[index], visits.dx[index]
    vote = H.histogram_vote(dx, matched & selected, groups=feature_map, num_groups=maps)
    centre = (np.asarray(vote.winner) - 20) * 20.0
    agrees = matched & (np.abs(dx - centre[feature_map]) < 30.0)
    labels = np.where(matched, np.where(agrees, 1, -1), 0)
    step = tj.History.from_maps(visits.times[index][:, None], labels[:, None], feature_map,
                                visits.visited[index][:, None])
    expected = visits.expected[index]
    true = matched & (np.abs(dx - expected[feature_map]) < 30.0)
    known = ~np.isnan(expected)[feature_map]
    correct = np.where(known, true, agrees) & matched & selected
    n_correct = np.bincount(feature_map, weights=correct, minlength=maps)
    return model.update(state, step), selected, labels, vote, n_correct


@pytest.mark.parametrize("model_name", ["sum", "sliding_average"])
def test_a_step_is_the_pipeline_written_out(route, model_name):
    model = tj.models.registry.build(model_name)
    train, visits = split(route)
    state = tj.fit(model, train)
    strategy = S.strategy("n_best", 7)
    later = visits.at[-1] + 3600.0
    for index in (0, 3):
        new_state, outcome = repeat.repeat_step(model, state, strategy, visits, index)
        expected_state, selected, labels, vote, n_correct = host_step(
            model, state, lambda s, g, m: S.n_best(s, 7, g, m), visits, index)
        np.testing.assert_array_equal(np.asarray(outcome.selected), selected)
        np.testing.assert_array_equal(np.asarray(outcome.labels), labels)
        np.testing.assert_array_equal(np.asarray(outcome.winner), np.asarray(vote.winner))
        np.testing.assert_allclose(np.asarray(outcome.metrics.shift), np.asarray(vote.shift),
                                   rtol=1e-6)
        np.testing.assert_array_equal(np.asarray(outcome.metrics.n_correct), n_correct)
        np.testing.assert_array_equal(np.asarray(outcome.n_selected),
                                      np.bincount(visits.feature_map, weights=selected,
                                                  minlength=visits.num_maps))
        deviation = np.abs(visits.expected[index] - np.asarray(vote.shift))
        np.testing.assert_allclose(np.asarray(outcome.metrics.deviation), deviation, rtol=1e-6)
        np.testing.assert_allclose(np.asarray(model.predict(new_state, later)),
                                   np.asarray(model.predict(expected_state, later)), atol=1e-5)
        state = new_state


def test_replay_is_the_steps_in_order_in_one_compiled_call(route):
    model = tj.models.sliding_average()
    train, visits = split(route)
    state = tj.fit(model, train)
    key = jax.random.key(7)
    strategy = S.strategy("monte_carlo", 5)
    final, outcomes = repeat.replay(model, state, strategy, visits, key=key)
    assert outcomes.selected.shape == (len(visits), visits.num_features)
    assert outcomes.metrics.deviation.shape == (len(visits), visits.num_maps)
    stepped = state
    for index in range(len(visits)):
        stepped, outcome = repeat.repeat_step(model, stepped, strategy, visits, index, key=key)
        np.testing.assert_array_equal(np.asarray(outcome.selected),
                                      np.asarray(outcomes.selected[index]))
        np.testing.assert_array_equal(np.asarray(outcome.labels),
                                      np.asarray(outcomes.labels[index]))
    later = visits.at[-1] + 60.0
    np.testing.assert_allclose(np.asarray(model.predict(final, later)),
                               np.asarray(model.predict(stepped, later)), atol=1e-5)
    # Another n of the same kind reuses the compiled scan.
    with compiled_functions() as compiled:
        repeat.replay(model, state, S.strategy("monte_carlo", 9), visits, key=key)
    assert not [name for name in compiled if "replay" in name]
    other = repeat.replay(model, state, strategy, visits, key=jax.random.key(8))[1]
    assert (np.asarray(other.selected) != np.asarray(outcomes.selected)).any()
    # Several configurations in one vmapped call: each as if replayed alone.
    specs = ["all", "n_best:4", "quantile:0.5", strategy]
    finals, batched = repeat.replay(model, state, specs, visits, key=key)
    for index, spec in enumerate(specs):
        alone_state, alone = repeat.replay(model, state, spec, visits, key=key)
        np.testing.assert_array_equal(np.asarray(batched.labels[index]), np.asarray(alone.labels))
        np.testing.assert_allclose(np.asarray(batched.metrics.shift[index]),
                                   np.asarray(alone.metrics.shift), rtol=1e-6)
        np.testing.assert_allclose(np.asarray(model.predict(finals[index], later)),
                                   np.asarray(model.predict(alone_state, later)), atol=1e-5)


def test_learning_from_the_truth_and_a_fresh_state(route):
    model = tj.models.sum()
    _, visits = split(route)
    fresh = model.init(visits.num_features)
    truth = repeat.RepeatSettings(learn_from="truth")
    state, outcome = repeat.replay(model, fresh, "all", visits, settings=truth)
    assert state.reference == visits.reference()
    expected = visits.expected[:, None, :][..., visits.feature_map][:, 0]
    true = np.abs(visits.dx - expected) < 30.0
    np.testing.assert_array_equal(np.asarray(outcome.labels),
                                  np.where(visits.matched, np.where(true, 1, -1), 0))
    # The sum model counts what it learned: n+ - n- over the traversals.
    np.testing.assert_array_equal(np.asarray(model.predict(state, visits.at[-1])),
                                  np.asarray(outcome.labels).sum(axis=0))
    assert np.asarray(outcome.selected).all()


def test_temporal_selection_pays_off_on_the_simulated_route():
    """On a route where the vote can fail, selecting by a temporal model gives more correct
    matches per match and a smaller heading deviation than matching everything."""
    route = tj.datasets.simulate_route(num_maps=40, features_per_map=60, days=12, seed=2)
    train, visits = split(route, train_steps=36)
    results = {}
    for name, strategy in (("static", "all"), ("sliding_average", "quantile:0.5")):
        model = tj.models.registry.build(name)
        _, outcome = repeat.replay(model, tj.fit(model, train), strategy, visits)
        results[name] = tj.evaluation.navigation.summary(outcome.metrics)
    assert results["sliding_average"]["r_ca"] > results["static"]["r_ca"] + 0.05
    assert results["sliding_average"]["mean_deviation"] < results["static"]["mean_deviation"]


def test_simulated_wrong_matches_cohere_per_map(route):
    """Wrong matches mostly go to the map's repeated structure: one offset per map."""
    history = route.history
    wrong = history.states == -1
    offsets = (route.dx - route.shifts[history.feature_map])[wrong]
    maps = np.broadcast_to(history.feature_map[:, None], wrong.shape)[wrong]
    for index in range(history.num_maps):
        mine = offsets[maps == index]
        # The most wrong matches within 20 px (a few pixel-noise sigmas) of one offset.
        together = (np.abs(mine[:, None] - mine[None, :]) < 20.0).sum(axis=1).max()
        assert together > 0.2 * len(mine)  # uniform wrong matches: about 0.05
    with pytest.raises(ValueError, match="alias_probability"):
        tj.datasets.simulate_route(num_maps=2, features_per_map=2, days=1, alias_probability=2)


def test_bad_input(route):
    model = tj.models.sum()
    train, visits = split(route)
    state = tj.fit(model, train)
    with pytest.raises(ValueError, match="needs key="):
        repeat.replay(model, state, "monte_carlo:3", visits)
    with pytest.raises(ValueError, match="visits.num_features"):
        repeat.replay(model, model.init(3), "all", visits)
    with pytest.raises(ValueError, match="outside"):
        repeat.repeat_step(model, state, "all", visits, index=len(visits))
    with pytest.raises(ValueError, match="learn_from"):
        repeat.replay(model, state, "all", visits, settings=repeat.RepeatSettings(learn_from="x"))
    with pytest.raises(ValueError, match="was not visited"):
        repeat.Visits(visits.times, visits.matched, visits.dx, visits.feature_map,
                      visited=np.zeros(visits.times.shape, bool))
    dx = visits.dx.copy()
    dx[visits.matched] = np.nan
    with pytest.raises(ValueError, match="is not finite"):
        repeat.Visits(visits.times, visits.matched, dx, visits.feature_map)
    with pytest.raises(TypeError, match="strategy must be"):
        repeat.replay(model, state, 5, visits)
