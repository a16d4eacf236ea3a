"""The contract every temporal model keeps: shapes, padding, layouts, incremental use, clocks, jit."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import tempjax as tj
from helpers import as_events, compiled_functions, random_map_history, random_maps

EPOCH = 1.7e9
# Every variant of every registered model (tempjax.models.registry): a model module's
# register(ModelSpec(...)) puts it under this contract.
EXAMPLES = tj.models.registry.examples()


@pytest.fixture(params=EXAMPLES, ids=[example.name for example in EXAMPLES])
def entry(request):
    return request.param


def query_times(history, count=5):
    last = history.times[history.mask].max()
    return last + np.linspace(0.0, 3 * 86400.0, count)


def test_predict_shapes(entry):
    history = random_map_history(1)
    model = entry.build()
    state = tj.fit(model, history)
    times = query_times(history)
    scalar = model.predict(state, times[0])
    batch = model.predict(state, times)
    assert scalar.shape == (history.num_features,)
    assert batch.shape == (history.num_features, len(times))
    assert batch.dtype == jnp.float32
    np.testing.assert_allclose(np.asarray(batch[:, 0]), np.asarray(scalar),
                               atol=entry.tolerance)


@pytest.mark.parametrize("layout", ["maps", "events"])
def test_fit_is_the_update_of_the_initial_state(entry, layout):
    history = random_map_history(4)
    if layout == "events":
        history = as_events(history)
    model = entry.build()
    fitted = tj.fit(model, history)
    updated = model.update(model.init(history.num_features), history)
    assert (fitted.reference, fitted.num_features) == (updated.reference, updated.num_features)
    for fitted_array, updated_array in zip(jax.tree_util.tree_leaves(fitted.stats),
                                           jax.tree_util.tree_leaves(updated.stats)):
        assert fitted_array.shape == updated_array.shape
        assert fitted_array.dtype == updated_array.dtype
    times = query_times(history)
    np.testing.assert_allclose(np.asarray(model.predict(fitted, times)),
                               np.asarray(model.predict(updated, times)), atol=entry.tolerance)


def test_fit_of_a_model_with_checks_checks():
    history = random_map_history(4)
    with pytest.raises(TypeError, match="History"):
        tj.fit(tj.models.sum(), history.states)
    model = tj.models.persistence()
    assert model.fit is not None
    backwards = tj.History.from_events([[5.0, 1.0]], [[1, 1]])
    with pytest.raises(ValueError):
        tj.fit(model, backwards)


def test_untrained_state_predicts_finite_scores(entry):
    model = entry.build()
    scores = model.predict(model.init(7), 1000.0)
    assert scores.shape == (7,)
    assert np.isfinite(np.asarray(scores)).all()


def test_layouts_agree(entry):
    history = random_map_history(2)
    model = entry.build()
    times = query_times(history)
    by_maps = model.predict(tj.fit(model, history), times)
    by_events = model.predict(tj.fit(model, as_events(history)), times)
    np.testing.assert_allclose(np.asarray(by_maps), np.asarray(by_events), atol=entry.tolerance)


def test_padding_changes_nothing(entry):
    """More features, more maps and more (masked) steps leave the original features' scores alone."""
    visit_times, states, feature_map, visit_mask = random_maps(3, num_features=20, num_maps=4)
    small = tj.History.from_maps(visit_times, states, feature_map, visit_mask)
    rng = np.random.default_rng(4)
    extra = 300  # crosses a shape bucket
    big_times = np.concatenate([visit_times, np.sort(rng.uniform(0, 1e6, (3, visit_times.shape[1])),
                                                     axis=1) + visit_times.min()])
    big_times = np.pad(big_times, ((0, 0), (0, 5)), constant_values=np.nan)
    big_mask = np.pad(np.concatenate([visit_mask, np.ones((3, visit_mask.shape[1]), bool)]),
                      ((0, 0), (0, 5)))
    big_states = np.pad(np.concatenate([states, rng.integers(-1, 2, (extra, states.shape[1]))]),
                        ((0, 0), (0, 5)))
    big_map = np.concatenate([feature_map, rng.integers(4, 7, extra)])
    big = tj.History.from_maps(big_times, big_states, big_map, big_mask, origin=small.origin)
    model = entry.build()
    times = query_times(small)
    expected = np.asarray(model.predict(tj.fit(model, small), times))
    actual = np.asarray(model.predict(tj.fit(model, big), times))[: small.num_features]
    np.testing.assert_allclose(actual, expected, atol=entry.tolerance)


@pytest.mark.parametrize("layout", ["maps", "events"])
def test_incremental_equals_batch(entry, layout):
    history = random_map_history(5, num_steps=12)
    if layout == "events":
        history = as_events(history)
    model = entry.build()
    times = query_times(history)
    batch = np.asarray(model.predict(tj.fit(model, history), times))
    one_at_a_time = model.init(history.num_features)
    for step in range(history.num_steps):
        one_at_a_time = model.update(one_at_a_time, history.step(step))
    chunks = model.init(history.num_features)
    for start, stop in [(0, 5), (5, 6), (6, 12)]:
        window = tj.History(history.states[:, start:stop],
                            history.observations().times[:, start:stop],
                            history.observations().mask[:, start:stop], history.origin,
                            history.feature_map)
        chunks = model.update(chunks, window)
    np.testing.assert_allclose(np.asarray(model.predict(one_at_a_time, times)), batch,
                               atol=entry.tolerance)
    np.testing.assert_allclose(np.asarray(model.predict(chunks, times)), batch,
                               atol=entry.tolerance)


def test_updates_from_histories_with_other_origins_combine(entry):
    """Each visit built on its own (own origin, epoch clock) gives the batch result."""
    visit_times, states, feature_map, visit_mask = random_maps(6, origin=EPOCH + 0.25)
    history = tj.History.from_maps(visit_times, states, feature_map, visit_mask)
    model = entry.build()
    times = query_times(history)
    batch = np.asarray(model.predict(tj.fit(model, history), times))
    state = model.init(history.num_features)
    for step in range(history.num_steps):
        visit = tj.History.from_maps(visit_times[:, step:step + 1], states[:, step:step + 1],
                                     feature_map, visit_mask[:, step:step + 1])
        state = model.update(state, visit)
    np.testing.assert_allclose(np.asarray(model.predict(state, times)), batch,
                               atol=entry.tolerance)


def test_epoch_shift_changes_nothing(entry):
    visit_times, states, feature_map, visit_mask = random_maps(7)
    model = entry.build()
    plain = tj.History.from_maps(visit_times, states, feature_map, visit_mask)
    shifted = tj.History.from_maps(visit_times + EPOCH, states, feature_map, visit_mask)
    times = query_times(plain)
    expected = np.asarray(model.predict(tj.fit(model, plain), times))
    actual = np.asarray(model.predict(tj.fit(model, shifted), times + EPOCH))
    np.testing.assert_allclose(actual, expected, atol=entry.tolerance)


def test_kernels_are_jittable_and_compile_once_per_bucket(entry):
    model = entry.build()
    first = random_map_history(8, num_features=40)
    second = random_map_history(9, num_features=50)  # same bucket of features (64)
    times = query_times(first)
    model.predict(tj.fit(model, first), times)
    with compiled_functions() as compiled:
        model.predict(tj.fit(model, second), times)
    assert compiled == []
    # The array-level kernels trace inside other compiled code.
    state = model.init(first.num_features)
    obs = jax.tree_util.tree_map(jnp.asarray, first.observations(pad=True, num_features=64))

    @jax.jit
    def fit_and_predict(stats, obs, offsets):
        return model.kernel.predict(model.kernel.update(stats, obs), offsets)

    scores = fit_and_predict(state.stats, obs, jnp.asarray(times - first.origin, jnp.float32))
    expected = model.predict(tj.fit(model, first), times)
    np.testing.assert_allclose(np.asarray(scores)[: first.num_features], np.asarray(expected),
                               atol=entry.tolerance)


def test_a_function_compiled_over_a_state_serves_every_clock(entry):
    """The clock is array data of the state: states on other clocks (same shapes) reuse the code
    compiled over a state, and fitting and predicting them compiles nothing new."""
    model = entry.build()

    @jax.jit
    def scores_and_clock(state, offsets):
        return model.kernel.predict(state.stats, offsets), state.clock

    offsets = jnp.linspace(0.0, 16 * 86400.0, 4, dtype=jnp.float32)
    histories = [random_map_history(11, origin=origin) for origin in (1.5e9 + 0.5, 1.7e9 + 0.5)]
    first = tj.fit(model, histories[0])
    scores_and_clock(first, offsets)
    model.predict(first, first.reference + np.asarray(offsets, np.float64))
    with compiled_functions() as compiled:
        second = tj.fit(model, histories[1])
        scores, clock = scores_and_clock(second, offsets)
        expected = model.predict(second, second.reference + np.asarray(offsets, np.float64))
    assert compiled == []
    assert [first.reference, second.reference] == [history.origin for history in histories]
    assert second.reference - first.reference == 200_000_000
    # The clock comes out of compiled code exact, as it went in.
    assert tj.ModelState(second.stats, clock, second.num_features).reference == second.reference
    np.testing.assert_allclose(np.asarray(scores)[: second.num_features], np.asarray(expected),
                               atol=entry.tolerance)


def test_the_clock_is_exact_array_data_and_refuses_what_it_cannot_hold():
    stats = tj.models.sum().init(3).stats
    identity = jax.jit(lambda state: state)
    for seconds in (0, -5, 1_700_000_000, 2**40 + 1, 2**62 - 1, -(2**62)):
        state = tj.ModelState(stats, seconds, 3)
        assert state.reference == seconds
        assert [np.asarray(word).dtype for word in state.clock] == [np.int32, np.int32, bool]
        assert identity(state).reference == seconds  # through compiled code, exact
    assert tj.ModelState(stats, None, 3).reference is None
    assert identity(tj.ModelState(stats, None, 3)).reference is None
    for seconds in (2**62, -(2**62) - 1, 2**70):
        with pytest.raises(ValueError, match="reference"):
            tj.ModelState(stats, seconds, 3)
    with pytest.raises(ValueError, match="reference"):
        tj.ModelState(stats, 1.5, 3)
    far = tj.History(np.array([[1, -1]], np.int8), np.array([[0.0, 60.0]], np.float32),
                     np.ones((1, 2), bool), 2**62)
    for model in (tj.models.sum(), tj.models.persistence()):
        with pytest.raises(ValueError, match="reference"):
            tj.fit(model, far)
    with pytest.raises(TypeError, match="array data"):
        jax.jit(lambda state: state.reference)(tj.ModelState(stats, 7, 3))


def test_bad_parameters_raise(entry):
    for params in entry.invalid:
        with pytest.raises(ValueError):
            entry.build(**params)


def test_bad_use_raises(entry):
    model = entry.build()
    history = random_map_history(10)
    with pytest.raises(ValueError, match="num_features"):
        model.update(model.init(history.num_features + 1), history)
    state = tj.fit(model, history)
    with pytest.raises(ValueError, match=r"times\[1\] = nan"):
        model.predict(state, [1.0, float("nan")])
    with pytest.raises(ValueError, match="1-D"):
        model.predict(state, np.zeros((2, 2)))
    with pytest.raises(TypeError, match="History"):
        model.update(state, history.states)


@pytest.mark.parametrize("padded_queries, queries, scalar", [(4, 4, False), (4, 3, False),
                                                             (1, 1, True), (4, 1, True)])
def test_scores_of_the_real_features_are_cut_from_the_padded_ones(padded_queries, queries,
                                                                   scalar):
    from tempjax.models.base import _slice_scores
    padded = jnp.arange(16 * padded_queries, dtype=jnp.float32).reshape(16, padded_queries)
    scores = _slice_scores(padded, 10, queries, scalar)
    expected = np.asarray(padded)[:10, 0] if scalar else np.asarray(padded)[:10, :queries]
    np.testing.assert_array_equal(np.asarray(scores), expected)
    prefix = (1 if scalar else queries) == padded_queries
    if prefix and jax.devices()[0].platform == "cpu":   # a prefix of the buffer: no copy
        assert scores.unsafe_buffer_pointer() == padded.unsafe_buffer_pointer()
    del padded
    np.testing.assert_array_equal(np.asarray(scores), expected)   # the view outlives the padding
