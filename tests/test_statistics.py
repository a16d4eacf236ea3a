import numpy as np
import pytest
import scipy.stats

from tempjax.evaluation.statistics import cdf, domination, paired_tests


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
