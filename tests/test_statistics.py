import numpy as np
import pytest
import scipy.stats

from tempjax.evaluation.statistics import (against_reference, bootstrap_interval, cdf, domination,
                                          holm, paired_tests)


def test_paired_tests_agree_with_scipy():
    rng = np.random.default_rng(0)
    values = rng.normal(size=(5, 30)) + np.array([0.0, 0.1, 0.8, 0.8, 2.0])[:, None]
    tests = paired_tests(values)
    for i in range(5):
        for j in range(5):
            if i == j:
                continue
            expected = scipy.stats.ttest_rel(values[i], values[j])
            np.testing.assert_allclose(tests.statistic[i, j], expected.statistic, rtol=1e-12)
            np.testing.assert_allclose(tests.pvalue[i, j], expected.pvalue, rtol=1e-12)
            significant = expected.pvalue < 0.05
            assert tests.better[i, j] == (significant and values[i].mean() < values[j].mean())


def test_identical_rows_are_never_significant():
    values = np.array([[1.0, 2.0, 3.0, 4.0], [1.0, 2.0, 3.0, 4.0], [2.0, 3.0, 4.0, 5.0]])
    tests = paired_tests(values)
    assert np.isnan(tests.pvalue[0, 1]) and np.isnan(tests.pvalue[0, 0])
    # A constant non-zero difference is, as scipy has it, certain (t = -inf, p = 0).
    assert tests.pvalue[0, 2] == 0.0 and tests.better[0, 2] and tests.better[1, 2]
    assert tests.better.sum() == 2


def test_domination_counts_on_a_hand_made_case():
    # a is clearly best, b and c tie, d is clearly worst.
    noise = np.array([0.3, -0.2, 0.1, -0.4, 0.25, -0.05, 0.15, -0.1, 0.2, -0.3])
    values = np.stack([1.0 + noise, 5.0 + noise[::-1], 5.0 + np.roll(noise, 3), 9.0 + noise * 0.5])
    tests = paired_tests(values)
    expected = np.array([[0, 1, 1, 1],
                         [0, 0, 0, 1],
                         [0, 0, 0, 1],
                         [0, 0, 0, 0]], bool)
    np.testing.assert_array_equal(tests.better, expected)
    counts = domination(tests.better)
    np.testing.assert_array_equal(counts.n_d, [3, 1, 1, 0])
    np.testing.assert_array_equal(counts.n_s, [0, 1, 1, 3])
    np.testing.assert_array_equal(counts.delta, [3, 0, 0, -3])


def test_higher_is_better_flips_the_verdict():
    values = np.array([[1.0, 1.2, 0.9, 1.1, 1.0], [3.0, 3.3, 2.8, 3.1, 2.9]])
    assert paired_tests(values).better[0, 1]
    assert paired_tests(values, lower_is_better=False).better[1, 0]


def test_alpha_is_the_threshold():
    rng = np.random.default_rng(1)
    values = np.stack([rng.normal(size=12), rng.normal(size=12) + 0.6])
    p = paired_tests(values).pvalue[0, 1]
    assert paired_tests(values, alpha=p * 1.01).better[0, 1]
    assert not paired_tests(values, alpha=p * 0.99).better[0, 1]


def test_cdf():
    values = np.array([[0.0, 10.0, 20.0, 30.0], [5.0, 5.0, 5.0, 50.0]])
    np.testing.assert_allclose(cdf(values, [0, 10, 35]), [[0.25, 0.5, 1.0], [0.0, 0.75, 0.75]])


@pytest.mark.parametrize("values, message", [
    (np.ones((3, 1)), "at least 2 paired samples"),
    (np.array([[1.0, np.nan]]), r"values\[0, 1\] = nan is not finite"),
    (np.ones(4), "must have 2 dimension"),
])
def test_bad_values(values, message):
    with pytest.raises(ValueError, match=message):
        paired_tests(values)


def test_domination_needs_a_square_matrix():
    with pytest.raises(ValueError, match="square"):
        domination(np.zeros((2, 3), bool))


def test_holm_against_a_hand_computation():
    # m = 5; sorted p: 0.001 0.01 0.02 0.04 0.3 -> x5 x4 x3 x2 x1 = 0.005 0.04 0.06 0.08 0.3,
    # then the running maximum (already increasing); back in the given order.
    adjusted = holm([0.04, 0.001, 0.3, 0.02, 0.01])
    np.testing.assert_allclose(adjusted, [0.08, 0.005, 0.3, 0.06, 0.04])
    # The running maximum: sorted 0.01 0.011 0.5 -> 0.03 0.022 0.5 -> 0.03 0.03 0.5; capped at 1.
    np.testing.assert_allclose(holm([0.5, 0.011, 0.01]), [0.5, 0.03, 0.03])
    np.testing.assert_allclose(holm([0.6, 0.7]), [1.0, 1.0])
    # A NaN counts in m (here 3) and stays NaN.
    adjusted = holm([0.01, np.nan, 0.02])
    np.testing.assert_allclose(adjusted[[0, 2]], [0.03, 0.04])
    assert np.isnan(adjusted[1])
    with pytest.raises(ValueError, match=r"pvalues\[1\] = 1.5 is not a probability"):
        holm([0.1, 1.5])


def test_bootstrap_interval_is_seeded_and_holds_the_mean():
    rng = np.random.default_rng(3)
    differences = rng.normal(size=(4, 150)) + np.array([0.0, 0.5, -1.0, 3.0])[:, None]
    low, high = bootstrap_interval(differences, seed=7)
    again = bootstrap_interval(differences, seed=7)
    np.testing.assert_array_equal(low, again[0])
    np.testing.assert_array_equal(high, again[1])
    means = differences.mean(axis=1)
    assert np.all(low < means) and np.all(means < high)
    # About the normal theory's width: 2 x 1.96 sigma / sqrt(N).
    width = 2 * 1.96 * differences.std(axis=1, ddof=1) / np.sqrt(150)
    np.testing.assert_allclose(high - low, width, rtol=0.15)
    narrow = bootstrap_interval(differences, confidence=0.5, seed=7)
    assert np.all(narrow[0] > low) and np.all(narrow[1] < high)


def test_against_reference_corrects_for_the_number_of_configurations():
    rng = np.random.default_rng(4)
    base = rng.normal(size=60)
    shift = np.array([0.0, -0.8, 0.0, 0.35, 0.9])
    values = base + shift[:, None] + rng.normal(scale=0.8, size=(5, 60))
    values[2] = values[0]  # identical to the reference: no test
    result = against_reference(values, alpha=0.05)
    raw = np.array([np.nan] + [scipy.stats.ttest_rel(values[i], values[0]).pvalue
                               for i in (1, 2, 3, 4)])
    np.testing.assert_allclose(result.pvalue[[1, 3, 4]], raw[[1, 3, 4]], rtol=1e-12)
    assert np.isnan(result.pvalue[0]) and np.isnan(result.pvalue[2])
    np.testing.assert_allclose(result.adjusted[1:], holm(raw[1:]))
    np.testing.assert_allclose(result.difference, (values - values[0]).mean(axis=1))
    assert result.better.tolist() == [False, True, False, False, False]
    assert result.worse[4] and not result.worse[2]
    # Higher is better: the verdicts swap.
    flipped = against_reference(values, lower_is_better=False)
    assert flipped.worse[1] and flipped.better[4]
