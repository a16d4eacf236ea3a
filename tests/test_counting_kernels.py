"""The fast paths of the counting and sliding kernels give exactly the plain formulas, for any shape."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import tempjax as tj
from tempjax.models import sliding
from tempjax.models.counting import tally

STATES = np.array([-1, 0, 1], np.int8)


@pytest.mark.parametrize("steps", [1, 7, 8, 15, 16, 17, 32, 48, 128, 144, 256, 1000, 1 << 15])
def test_tally_counts_nonzero_and_negative_states(steps):
    rng = np.random.default_rng(steps)
    states = rng.choice(STATES, size=(6, steps))
    states[0] = -1  # the largest counts a row can have
    states[1] = 1
    nonzero, negative = jax.jit(tally)(jnp.asarray(states))
    np.testing.assert_array_equal(np.asarray(nonzero), (states != 0).sum(1))
    np.testing.assert_array_equal(np.asarray(negative), (states == -1).sum(1))


@pytest.mark.parametrize("features, block", [(0, 4), (5, 2), (37, 8), (64, 16)])
@pytest.mark.parametrize("order", ["grouped", "shuffled"])
@pytest.mark.parametrize("path", ["_weighted_in_blocks", "_weighted_gathered"])
def test_weighted_sums_by_group(monkeypatch, features, block, order, path):
    """Both implementations (CPU: blocks; elsewhere: the fused gather) for any number of features
    (whole blocks and a remainder) and any map order."""
    maps, steps = 4, 24
    monkeypatch.setattr(sliding, "_BLOCK_VALUES", block * steps)
    rng = np.random.default_rng(features)
    row_weights = rng.random((maps, steps)).astype(np.float32)
    group = np.sort(rng.integers(0, maps, features)).astype(np.int32)
    if order == "shuffled":
        rng.shuffle(group)
    states = rng.choice(STATES, size=(features, steps))
    actual = jax.jit(getattr(sliding, path))(row_weights, group, states)
    expected = (row_weights[group].astype(np.float64) * states).sum(1)
    np.testing.assert_allclose(np.asarray(actual), expected, rtol=1e-6, atol=1e-6)


@pytest.mark.parametrize("features", [0, 5, 37])
def test_event_sums_in_blocks_equal_the_whole(monkeypatch, features):
    monkeypatch.setattr(sliding, "_BLOCK_VALUES", 8 * 12)
    rng = np.random.default_rng(features)
    times = np.sort(rng.uniform(0, 1e5, (features, 12)), axis=1).astype(np.float32)
    mask = rng.random((features, 12)) < 0.7
    mask[:1] = False  # a feature with no observation
    states = np.where(mask, rng.choice(STATES, size=(features, 12)), 0).astype(np.int8)
    tau = 3e4
    whole = jax.jit(lambda *a: sliding._event_rows(*a, tau=tau))(times, mask, states)
    blocks = jax.jit(lambda *a: sliding._in_blocks(
        lambda *b: sliding._event_rows(*b, tau=tau), *a))(times, mask, states)
    latest = np.where(mask, times, -np.inf).max(1, initial=-np.inf)
    weights = np.where(mask, np.exp((times - latest[:, None]) / tau), 0.0)
    for actual, expected in zip(blocks, (latest, weights.sum(1), (weights * states).sum(1))):
        np.testing.assert_allclose(np.asarray(actual), expected, rtol=1e-6, atol=1e-6)
    for actual, expected in zip(blocks, whole):
        np.testing.assert_allclose(np.asarray(actual), np.asarray(expected), rtol=1e-6)


@pytest.mark.parametrize("name", ["sum", "weighted_sum", "sliding_average"])
def test_features_in_any_map_order(name):
    """Shuffling which features belong to which map changes nothing but the order of the scores."""
    rng = np.random.default_rng(3)
    maps, per_map, steps = 7, 30, 20
    visit_times = 1.7e9 + np.sort(rng.uniform(0, 30 * 86400, (maps, steps)), axis=1)
    visit_mask = rng.random((maps, steps)) < 0.8
    feature_map = np.repeat(np.arange(maps), per_map)
    states = rng.choice(STATES, size=(maps * per_map, steps))
    order = rng.permutation(len(feature_map))
    model = getattr(tj.models, name)()
    grouped = tj.History.from_maps(visit_times, states, feature_map, visit_mask)
    shuffled = tj.History.from_maps(visit_times, states[order], feature_map[order], visit_mask)
    t = visit_times.max() + 60.0
    np.testing.assert_allclose(np.asarray(model.predict(tj.fit(model, shuffled), t)),
                               np.asarray(model.predict(tj.fit(model, grouped), t))[order],
                               rtol=1e-6, atol=1e-6)


def test_history_keeps_its_kernel_arrays_padded_and_aligned():
    """The kernels get the stored arrays themselves (no padding copy per call, no host copy on the
    CPU): the same objects every time, 64-byte aligned, zero beyond the data."""
    history = tj.History.from_maps(np.arange(30.0).reshape(3, 10), np.ones((20, 10)),
                                   np.arange(20) % 3)
    first, second = history.observations(pad=True), history.observations(pad=True)
    for a, b in zip(first, second):
        assert a is b
        assert a.ctypes.data % 64 == 0
    assert first.states.shape == (32, 16) and first.times.shape == (8, 16)
    assert not first.states[20:].any() and not first.states[:, 10:].any()
    np.testing.assert_array_equal(first.states[:20, :10], history.states)
