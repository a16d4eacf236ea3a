"""Histogram voting and match labels against a plain re-statement of the BearNav rule."""
import math
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import tempjax as tj
from tempjax._aligned import padded_on_device

H = tj.heading


def reference_vote(dx, mask, bins=41, bin_width=20.0, tolerance=30.0, min_inliers=3):
    """One map: the rule of DESIGN.md written out with Python floats (float32 inputs)."""
    half = np.float32(bin_width) / np.float32(2)
    histogram = [0] * bins
    for value, valid in zip(dx, mask):
        if valid:
            index = math.floor(np.float32(value + half) / np.float32(bin_width)) + bins // 2
            histogram[min(max(index, 0), bins - 1)] += 1
    winner = histogram.index(max(histogram))
    centre = (winner - bins // 2) * bin_width
    inliers = [bool(valid) and abs(float(value) - centre) < tolerance
               for value, valid in zip(dx, mask)]
    chosen = [float(value) for value, inlier in zip(dx, inliers) if inlier]
    shift = sum(chosen) / len(chosen) if len(chosen) >= max(min_inliers, 1) else 0.0
    return histogram, winner, inliers, shift


shift_values = st.one_of(
    st.integers(-60, 60).map(lambda k: 10.0 * k),  # bin edges and centres
    st.floats(-1500, 1500, width=32), st.floats(-12, 12, width=32))


@st.composite
def batches(draw):
    rows = draw(st.integers(1, 5))
    width = draw(st.integers(1, 24))
    dx = np.array(draw(st.lists(shift_values, min_size=rows * width, max_size=rows * width)),
                  np.float32).reshape(rows, width)
    mask = np.array(draw(st.lists(st.booleans(), min_size=rows * width,
                                  max_size=rows * width))).reshape(rows, width)
    dx[~mask & (np.arange(width) % 2 == 0)] = np.nan  # anything may stand where masked out
    return dx, mask


vote_settings = st.sampled_from([
    dict(), dict(bins=5, bin_width=7.0, tolerance=4.0, min_inliers=1),
    dict(bins=1, bin_width=20.0, tolerance=30.0, min_inliers=0),
    dict(bins=41, bin_width=20.0, tolerance=10.0, min_inliers=2)])


@settings(max_examples=80, deadline=None)
@given(batches(), vote_settings)
def test_vote_equals_the_bearnav_rule(batch, options):
    dx, mask = batch
    vote = H.histogram_vote(dx, mask, **options)
    for row in range(len(dx)):
        histogram, winner, inliers, shift = reference_vote(dx[row], mask[row], **options)
        np.testing.assert_array_equal(np.asarray(vote.histogram[row]), histogram)
        assert int(vote.winner[row]) == winner
        np.testing.assert_array_equal(np.asarray(vote.inliers[row]), inliers)
        np.testing.assert_allclose(float(vote.shift[row]), shift, rtol=1e-5, atol=1e-4)


def test_the_centre_bin_is_one_bin_wide():
    dx = np.array([-10.0, -10.001, 9.999, 10.0, -15.0, 0.0, -29.0, 29.0, 1e6, -1e6], np.float32)
    vote = H.histogram_vote(dx[None], np.ones((1, len(dx)), bool))
    counts = np.asarray(vote.histogram[0])
    # [-10, 10) is bin 20; C's truncation toward zero also put (-20, -10) there.
    assert counts[20] == 3 and counts[19] == 3 and counts[21] == 2
    assert counts[0] == 1 and counts[40] == 1


def test_shift_needs_min_inliers():
    dx = np.array([[3.0, 5.0, 400.0, 0.0], [3.0, 5.0, 7.0, 0.0]], np.float32)
    mask = np.array([[True, True, True, False], [True, True, True, False]])
    vote = H.histogram_vote(dx, mask)
    np.testing.assert_allclose(np.asarray(vote.shift), [0.0, 5.0])
    np.testing.assert_array_equal(np.asarray(vote.winner), [20, 20])
    nothing = H.histogram_vote(np.zeros((1, 3), np.float32), np.zeros((1, 3), bool))
    assert float(nothing.shift[0]) == 0.0 and not np.asarray(nothing.inliers).any()


def test_grouped_layout_equals_one_map_per_row():
    rng = np.random.default_rng(0)
    groups = np.repeat(np.arange(4), [5, 0, 7, 3])
    dx = rng.normal(0, 60, (2, len(groups))).astype(np.float32)
    mask = rng.random((2, len(groups))) < 0.8
    grouped = H.histogram_vote(dx, mask, groups=groups, num_groups=4)
    assert grouped.shift.shape == (2, 4) and grouped.histogram.shape == (2, 4, 41)
    for map_index in range(4):
        members = groups == map_index
        padded = np.zeros((2, 8), np.float32)
        padded_mask = np.zeros((2, 8), bool)
        padded[:, : members.sum()] = dx[:, members]
        padded_mask[:, : members.sum()] = mask[:, members]
        rows = H.histogram_vote(padded, padded_mask)
        np.testing.assert_array_equal(np.asarray(grouped.histogram[:, map_index]),
                                      np.asarray(rows.histogram))
        np.testing.assert_array_equal(np.asarray(grouped.winner[:, map_index]),
                                      np.asarray(rows.winner))
        np.testing.assert_allclose(np.asarray(grouped.shift[:, map_index]),
                                   np.asarray(rows.shift), rtol=1e-6)
        np.testing.assert_array_equal(np.asarray(grouped.inliers[:, members]),
                                      np.asarray(rows.inliers)[:, : members.sum()])


def test_leading_axes_batch():
    rng = np.random.default_rng(1)
    dx = rng.normal(0, 50, (2, 3, 30)).astype(np.float32)
    mask = rng.random((2, 3, 30)) < 0.7
    vote = H.histogram_vote(dx, mask)
    assert vote.shift.shape == (2, 3) and vote.inliers.shape == (2, 3, 30)
    flat = H.histogram_vote(dx.reshape(6, 30), mask.reshape(6, 30))
    np.testing.assert_array_equal(np.asarray(vote.histogram).reshape(6, 41),
                                  np.asarray(flat.histogram))


def test_labels_against_the_vote_and_against_a_known_shift():
    dx = np.array([[0.0, 5.0, 100.0, -3.0, np.nan], [200.0, 210.0, 205.0, 0.0, 1.0]], np.float32)
    mask = ~np.isnan(dx)
    vote = H.histogram_vote(dx, mask)
    np.testing.assert_array_equal(np.asarray(H.label_matches(dx, mask, vote=vote)),
                                  [[1, 1, -1, 1, 0], [-1, -1, -1, 1, 1]])
    truth = H.label_matches(dx, mask, expected=[0.0, 200.0])
    np.testing.assert_array_equal(np.asarray(truth), [[1, 1, -1, 1, 0], [1, 1, 1, -1, -1]])
    assert truth.dtype == jnp.int8
    groups = np.array([0, 0, 1, 1, 1])
    by_map = H.label_matches(dx, mask, expected=[[0.0, 100.0], [200.0, 0.0]], groups=groups)
    np.testing.assert_array_equal(np.asarray(by_map), [[1, 1, 1, -1, 0], [1, 1, -1, 1, 1]])


def test_compiled_use():
    vote = jax.jit(lambda d, m: H.vote(d, m, H.Rows(), H.VoteSettings()))
    dx = jnp.asarray(np.linspace(-50, 50, 20, dtype=np.float32))[None]
    mask = jnp.ones((1, 20), bool)
    np.testing.assert_array_equal(np.asarray(vote(dx, mask).histogram),
                                  np.asarray(H.histogram_vote(dx, mask).histogram))
    grouped = jax.jit(lambda d, m, g: H.histogram_vote(d, m, groups=g, num_groups=2))
    result = grouped(dx[0], mask[0], jnp.asarray(np.arange(20) % 2, jnp.int32))
    assert result.shift.shape == (2,)


def test_bad_input_is_a_clear_error():
    dx = np.array([[1.0, np.nan]], np.float32)
    with pytest.raises(ValueError, match=r"dx\[0, 1\] = nan is not finite"):
        H.histogram_vote(dx, np.array([[True, True]]))
    with pytest.raises(ValueError, match="bins must be odd"):
        H.histogram_vote(np.zeros((1, 2)), bins=40)
    with pytest.raises(ValueError, match="bin_width must be > 0"):
        H.histogram_vote(np.zeros((1, 2)), bin_width=0.0)
    with pytest.raises(ValueError, match="mask must have shape"):
        H.histogram_vote(np.zeros((1, 2)), np.ones((1, 3), bool))
    with pytest.raises(ValueError, match=r"groups\[1\] = 4 is outside"):
        H.histogram_vote(np.zeros(2), groups=[0, 4], num_groups=2)
    with pytest.raises(ValueError, match="exactly one of"):
        H.label_matches(np.zeros((1, 2)), np.ones((1, 2), bool))
    with pytest.raises(ValueError, match="per-map shape"):
        H.label_matches(np.zeros((2, 2)), np.ones((2, 2), bool), expected=[1.0, 2.0, 3.0])


def test_matches_float32_cannot_hold_are_refused_where_they_are_matches():
    with pytest.raises(ValueError, match=r"dx\[0, 1\] = 1e\+39 is beyond \+-3.4e38"):
        H.histogram_vote(np.array([[1.0, 1e39, 2.0]]))
    with pytest.raises(ValueError, match=r"dx\[2\] = 16777217 is beyond \+-2\*\*24"):
        H.histogram_vote(np.array([1, 2, 2**24 + 1]))
    with pytest.raises(ValueError, match=r"dx\[0\] = 3000000000 is beyond \+-2\*\*24"):
        H.histogram_vote(np.array([3_000_000_000, 1, 2]), groups=[0, 0, 1])
    with pytest.raises(ValueError, match=r"expected = 1e\+39 is beyond \+-3.4e38"):
        H.label_matches(np.zeros(2), np.ones(2, bool), expected=1e39)
    with pytest.raises(ValueError, match=r"groups\[1\] = 3000000000 is outside \[0, 16777216\)"):
        H.histogram_vote(np.zeros(2), groups=np.array([0, 3_000_000_000]))
    with pytest.raises(ValueError, match=r"groups\[0\] = nan is not finite"):
        H.histogram_vote(np.zeros(2), groups=np.array([np.nan, 0.0]))
    # Where they are not matches, entries may be anything, without a warning.
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        vote = H.histogram_vote(np.array([1e39, 1.0, 2.0, 3.0, np.nan, 3e9]),
                                np.array([False, True, True, True, False, False]))
    assert float(vote.shift) == 2.0
    assert np.asarray(vote.inliers).tolist() == [False, True, True, True, False, False]
    # Integers float32 holds exactly are matches as they are.
    edges = H.histogram_vote(np.array([2**24, 2**24 - 20, -(2**24)]))
    assert np.flatnonzero(np.asarray(edges.histogram)).tolist() == [0, 40]


@pytest.mark.parametrize("shape", [(0,), (3, 0), (0, 5), (2, 2, 0)])
def test_no_matches_give_no_shift(shape):
    for vote in (H.histogram_vote(np.zeros(shape)),
                 jax.jit(H.histogram_vote)(jnp.zeros(shape, jnp.float32))):
        assert vote.shift.shape == vote.winner.shape == shape[:-1]
        assert vote.histogram.shape == shape[:-1] + (41,)
        assert vote.inliers.shape == shape
        assert not np.asarray(vote.shift).any() and not np.asarray(vote.histogram).any()
    grouped = H.histogram_vote(np.zeros(shape), groups=np.zeros(shape[-1], np.int32),
                               num_groups=3)
    assert grouped.shift.shape == shape[:-1] + (3,) and not np.asarray(grouped.shift).any()


def test_padding_is_invisible_to_the_vote():
    """Sizes that are and are not shape buckets give the vote of the unpadded matches."""
    rng = np.random.default_rng(4)
    settings = H.VoteSettings()
    compiled = jax.jit(lambda d, m, r: H.vote(d, m, r, settings))
    for shape in [(1, 1024), (3, 1000), (1025, 8), (2, 3, 9)]:
        dx = rng.uniform(-500, 500, shape).astype(np.float32)
        mask = rng.random(shape) < 0.8
        groups = np.sort(rng.integers(0, 4, shape[-1])).astype(np.int32)
        for rows, extra in ((H.Rows(), {}), (H.Rows(jnp.asarray(groups), 4),
                                              dict(groups=groups, num_groups=4))):
            called, direct = H.histogram_vote(dx, mask, **extra), compiled(dx, mask, rows)
            for name in ("winner", "histogram", "inliers"):
                np.testing.assert_array_equal(np.asarray(getattr(called, name)),
                                              np.asarray(getattr(direct, name)),
                                              err_msg=f"{name} of {shape}")
            # The same inliers; their mean may differ by float32 rounding, as XLA orders a sum
            # over a padded row differently (the pure-JAX kernel).
            np.testing.assert_allclose(np.asarray(called.shift), np.asarray(direct.shift),
                                       rtol=1e-6, err_msg=f"shift of {shape}")


@pytest.mark.parametrize("dtype", [np.float32, np.bool_, np.int32])
def test_padded_on_device_zeroes_exactly_the_padding(dtype):
    """The host copy behind the padded calls: `array` in the corner, zeros everywhere else."""
    rng = np.random.default_rng(5)
    for shape, padded in [((3, 5), (4, 8)), ((3, 5), (3, 8)), ((3, 5), (4, 5)),
                          ((2, 3, 4), (4, 4, 8)), ((7,), (16,)), ((2, 2), (2, 2))]:
        array = (rng.integers(1, 100, shape)).astype(dtype)
        expected = np.zeros(padded, dtype)
        expected[tuple(slice(0, n) for n in shape)] = array
        # Memory just freed full of ones, which the buffer is likely to reuse.
        stale = np.full(int(np.prod(padded)) * array.itemsize + 64, 0xFF, np.uint8)
        del stale
        device = padded_on_device(array, padded)
        assert isinstance(device, jax.Array) and device.dtype == dtype
        np.testing.assert_array_equal(np.asarray(device), expected, err_msg=f"{shape} {padded}")


def test_traced_input_is_checked_for_its_shapes():
    """Inside compiled code the same checks as on the host, as far as shapes tell."""
    dx = jnp.zeros(4, jnp.float32)
    with pytest.raises(ValueError, match=r"groups must have shape \(4,\)"):
        jax.jit(lambda d, g: H.histogram_vote(d, groups=g, num_groups=2))(
            dx, jnp.zeros(3, jnp.int32))
    with pytest.raises(ValueError, match="inside compiled code give num_groups"):
        jax.jit(lambda d, g: H.histogram_vote(d, groups=g))(dx, jnp.zeros(4, jnp.int32))
    with pytest.raises(ValueError, match="mask must have shape"):
        jax.jit(lambda d, m: H.histogram_vote(d, m))(dx, jnp.ones(3, bool))
    with pytest.raises(ValueError, match="at least 1 dimension"):
        jax.jit(lambda d: H.histogram_vote(d))(jnp.float32(1.0))
