"""The predictive metrics against direct implementations of their definitions."""
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import tempjax as tj
from tempjax.evaluation import brier_score, log_loss, precision_at_fraction, roc_auc


def pairwise_auc(scores, outcomes):
    """P(positive > negative) + P(tie) / 2 over every (positive, negative) pair."""
    positive, negative = scores[outcomes][:, None], scores[~outcomes][None, :]
    return np.mean((positive > negative) + 0.5 * (positive == negative))


def expected_top_precision(scores, outcomes, fraction):
    """Precision of the ceil(fraction n) best entries; entries tied at the cut share the places."""
    places = int(np.ceil(fraction * len(scores)))
    cut = np.sort(scores)[::-1][places - 1]
    above = scores > cut
    tied = scores == cut
    return (outcomes[above].sum() + (places - above.sum()) * outcomes[tied].mean()) / places


@settings(max_examples=60, deadline=None)
@given(st.lists(st.tuples(st.integers(0, 4), st.booleans()), min_size=2, max_size=60))
def test_auc_is_the_pairwise_probability(pairs):
    scores = np.array([p[0] for p in pairs], float)
    outcomes = np.array([p[1] for p in pairs])
    if outcomes.all() or not outcomes.any():
        assert np.isnan(roc_auc(scores, outcomes))
    else:
        assert roc_auc(scores, outcomes) == pytest.approx(pairwise_auc(scores, outcomes))


def test_auc_special_cases():
    outcomes = np.array([0, 0, 1, 1, 1])
    assert roc_auc([1, 2, 3, 4, 5], outcomes) == 1.0
    assert roc_auc([5, 4, 3, 2, 1], outcomes) == 0.0
    assert roc_auc(np.ones(5), outcomes) == 0.5
    # Masked entries are ignored, whatever they hold.
    assert roc_auc([1, np.nan, 3, 4, 0], outcomes, mask=[1, 0, 1, 1, 0]) == 1.0
    assert np.isnan(roc_auc([1.0, 2.0], [1, 0], mask=[False, False]))


def test_auc_pools_two_dimensional_scores():
    rng = np.random.default_rng(0)
    scores, outcomes = rng.random((30, 7)), rng.random((30, 7)) < 0.4
    mask = rng.random((30, 7)) < 0.8
    assert roc_auc(scores, outcomes, mask) == pytest.approx(
        pairwise_auc(scores[mask], outcomes[mask]))
    assert roc_auc(tj.models.static().predict(tj.models.static().init(30), np.zeros(7)),
                   outcomes) == 0.5  # jax arrays are accepted


@settings(max_examples=60, deadline=None)
@given(st.lists(st.tuples(st.integers(0, 3), st.booleans(), st.integers(0, 2)), min_size=1,
                max_size=40), st.sampled_from([0.1, 0.25, 0.5, 0.9, 1.0]))
def test_precision_per_group(entries, fraction):
    scores = np.array([e[0] for e in entries], float)
    outcomes = np.array([e[1] for e in entries])
    groups = np.array([e[2] for e in entries])
    expected = np.mean([expected_top_precision(scores[groups == g], outcomes[groups == g], fraction)
                        for g in np.unique(groups)])
    assert precision_at_fraction(scores, outcomes, fraction, groups=groups) == pytest.approx(
        expected)


def test_precision_special_cases():
    outcomes = np.arange(10) >= 5
    assert precision_at_fraction(np.arange(10), outcomes) == 1.0
    assert precision_at_fraction(-np.arange(10), outcomes) == 0.0
    assert precision_at_fraction(np.ones(10), outcomes) == 0.5  # ties: the base rate
    assert precision_at_fraction(np.arange(10), outcomes, fraction=1.0) == 0.5
    assert precision_at_fraction(np.arange(10), outcomes, fraction=0.01) == 1.0  # one place
    assert np.isnan(precision_at_fraction(np.arange(3), [1, 0, 1], mask=np.zeros(3, bool)))


def test_precision_of_two_dimensional_scores_selects_per_group_and_column():
    rng = np.random.default_rng(1)
    scores = rng.integers(0, 4, (24, 5)).astype(float)
    outcomes = rng.random((24, 5)) < 0.5
    mask = rng.random((24, 5)) < 0.9
    feature_group = np.repeat([3, 8, 9], 8)
    per_entry = feature_group[:, None] * 10 + np.arange(5)[None, :]
    by_features = precision_at_fraction(scores, outcomes, 0.5, groups=feature_group, mask=mask)
    by_entries = precision_at_fraction(scores, outcomes, 0.5, groups=per_entry, mask=mask)
    expected = np.mean([
        expected_top_precision(scores[:, q][(feature_group == g) & mask[:, q]],
                               outcomes[:, q][(feature_group == g) & mask[:, q]], 0.5)
        for g in (3, 8, 9) for q in range(5)])
    assert by_features == pytest.approx(expected) and by_entries == pytest.approx(expected)
    # Without groups every column of 2-D scores is one selection.
    columns = np.mean([expected_top_precision(scores[:, q], outcomes[:, q], 0.5) for q in range(5)])
    assert precision_at_fraction(scores, outcomes) == pytest.approx(columns)


def test_brier_and_log_loss():
    probabilities = np.array([0.9, 0.2, 0.5, 0.0, 1.0])
    outcomes = np.array([1, 0, 1, 1, 1])
    assert brier_score(probabilities, outcomes) == pytest.approx(
        np.mean((probabilities - outcomes) ** 2))
    clipped = np.clip(probabilities, 1e-7, 1 - 1e-7)
    assert log_loss(probabilities, outcomes) == pytest.approx(
        -np.mean(outcomes * np.log(clipped) + (1 - outcomes) * np.log(1 - clipped)))
    mask = np.array([1, 1, 1, 0, 1], bool)
    assert log_loss(probabilities, outcomes, mask) == pytest.approx(
        -np.mean(np.log([0.9, 0.8, 0.5, 1 - 1e-7])))
    assert np.isnan(brier_score([0.5], [1], mask=[False]))


@pytest.mark.parametrize("call, message", [
    (lambda: roc_auc([1, 2, 3], [1, 0]), "outcomes must have shape"),
    (lambda: roc_auc([1, 2, 3], [1, 0, 2]), r"outcomes\[2\] = 2 is not a boolean"),
    (lambda: roc_auc([1, np.nan, 3], [1, 0, 1]), r"scores\[1\] = nan is not finite"),
    (lambda: roc_auc(["a", "b"], [1, 0]), "scores must be numeric"),
    (lambda: roc_auc([1, 2], [1, 0], mask=[1, 0, 1]), "mask must have shape"),
    (lambda: brier_score([[0.5, 1.5]], [[1, 0]]), r"probabilities\[0, 1\] = 1.5 is not a prob"),
    (lambda: log_loss([0.5], [1], eps=0.7), "eps"),
    (lambda: precision_at_fraction([1, 2], [1, 0], fraction=0.0), "fraction must be > 0"),
    (lambda: precision_at_fraction([1, 2], [1, 0], fraction=1.5), "fraction must be in"),
    (lambda: precision_at_fraction([1, 2], [1, 0], groups=[0, 1, 2]), "groups must have shape"),
    (lambda: precision_at_fraction([1, 2], [1, 0], groups=[0, 0.5]), r"groups\[1\] = 0.5"),
])
def test_bad_input(call, message):
    with pytest.raises((ValueError, TypeError), match=message):
        call()
