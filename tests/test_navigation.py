"""Navigation metrics of a selection on hand-made cases."""
import numpy as np
import pytest

from tempjax import navigation


def test_counts_ratios_and_deviation_per_case():
    # Map 0: four matches around 0 and one outlier; map 1: two matches, one of them correct.
    dx = np.array([[1.0, -2.0, 3.0, 0.0, 250.0], [100.0, 400.0, np.nan, np.nan, np.nan]],
                  np.float32)
    mask = ~np.isnan(dx)
    result = navigation.evaluate(dx, mask, expected=[2.0, 400.0])
    np.testing.assert_array_equal(np.asarray(result.n_matched), [5, 2])
    np.testing.assert_array_equal(np.asarray(result.n_correct), [4, 1])
    np.testing.assert_array_equal(np.asarray(result.n_incorrect), [1, 1])
    np.testing.assert_allclose(np.asarray(result.shift), [0.5, 0.0])  # map 1: < 3 inliers
    np.testing.assert_allclose(np.asarray(result.deviation), [1.5, 400.0])
    np.testing.assert_allclose(np.asarray(navigation.r_ca(result.n_correct, result.n_matched)),
                               [0.8, 0.5])
    np.testing.assert_allclose(np.asarray(navigation.r_ci(result.n_correct,
                                                          result.n_incorrect)), [2.0, 0.5])


def test_no_matches_give_zero_rates():
    np.testing.assert_array_equal(np.asarray(navigation.r_ca([0, 3], [0, 6])), [0.0, 0.5])
    np.testing.assert_array_equal(np.asarray(navigation.r_ci([0, 3], [0, 2])), [0.0, 1.0])


def test_grouped_layout_and_configurations_batch():
    groups = np.array([0, 0, 0, 1, 1, 1, 1])
    dx = np.array([5.0, 6.0, 7.0, -40.0, -41.0, -39.0, 300.0], np.float32)
    keep = np.array([[True] * 7, [True, True, True, False, False, False, True]])
    result = navigation.evaluate(np.broadcast_to(dx, keep.shape), keep,
                                 expected=[6.0, -40.0], groups=groups, num_groups=2)
    np.testing.assert_array_equal(np.asarray(result.n_matched), [[3, 4], [3, 1]])
    np.testing.assert_array_equal(np.asarray(result.n_correct), [[3, 3], [3, 0]])
    np.testing.assert_allclose(np.asarray(result.deviation), [[0.0, 0.0], [0.0, 40.0]])


def test_summary_columns():
    result = navigation.NavigationMetrics(
        n_matched=np.array([4, 2, 0, 6]), n_correct=np.array([3, 1, 0, 6]),
        n_incorrect=np.array([1, 1, 0, 0]), shift=np.zeros(4, np.float32),
        deviation=np.array([1.0, 3.0, 10.0, np.nan], np.float32))
    table = navigation.summary(result)
    assert table["cases"] == 3  # the unknown deviation is left out
    assert table["n_correct"] == pytest.approx(4 / 3) and table["n_matched"] == 2.0
    assert table["r_ca"] == pytest.approx((0.75 + 0.5 + 0.0) / 3)
    assert table["r_ci"] == pytest.approx((1.5 + 0.5 + 0.0) / 3)
    assert table["mean_deviation"] == pytest.approx(14 / 3) and table["median_deviation"] == 3.0
    only_first = navigation.summary(result, valid=[True, False, False, False])
    assert only_first["cases"] == 1 and only_first["r_ca"] == 0.75
    empty = navigation.summary(result, valid=[False] * 4)
    assert empty["cases"] == 0 and np.isnan(empty["r_ca"])


def test_bad_expected_shape():
    with pytest.raises(ValueError, match="per-map shape"):
        navigation.evaluate(np.zeros((2, 3)), np.ones((2, 3), bool), expected=[1.0, 2.0, 3.0])
