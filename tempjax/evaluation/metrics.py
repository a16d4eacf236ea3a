"""How well scores predict binary outcomes: ROC AUC, precision of the top fraction, Brier, log loss,
and the accuracy, precision, recall and F1 of thresholded probabilities.

Every function takes `scores` (or probabilities) of any shape, e.g. [N] or [F, Q], `outcomes` of
the same shape (bool or 0/1: 1 = the event happened, e.g. the feature was matched correctly), and
an optional boolean `mask` of the same shape selecting the entries to use. Entries are pooled; the
result is a Python float, NaN when it is undefined (nothing selected, or AUC with a single class).
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np

from .. import _checks


def roc_auc(scores, outcomes, mask=None) -> float:
    """Area under the ROC curve: P(score of a random positive > that of a random negative), ties
    counting 1/2 (the Mann-Whitney U statistic over n_pos x n_neg). NaN without both classes."""
    scores, outcomes = _selected("scores", scores, outcomes, mask)
    positives = int(outcomes.sum())
    negatives = len(outcomes) - positives
    if positives == 0 or negatives == 0:
        return float("nan")
    ranks = _average_ranks(scores)
    u_statistic = ranks[outcomes].sum() - positives * (positives + 1) / 2.0
    return float(u_statistic / (positives * negatives))


def precision_at_fraction(scores, outcomes, fraction: float = 0.5, groups=None,
                          mask=None) -> float:
    """Mean over groups of the fraction of positives among each group's top-scored entries.

    Each group keeps its ceil(fraction x n) highest-scored of its n valid entries; where tied scores
    straddle the cut, each tied entry counts with the share of the remaining places (the expected
    precision under random tie-breaking), so constant scores give the group's base rate.
    groups: ids of the same shape as `scores`, or [F] for scores [F, Q], where every column is then
    a separate selection (e.g. local map x visit). None: one group (per column for 2-D scores).
    Groups with no valid entry are left out of the mean.
    """
    fraction = _checks.probability("fraction", fraction)
    if fraction == 0.0:
        raise ValueError("fraction must be > 0, got 0.0")
    scores_array = _checks.as_numeric("scores", scores)
    group_ids = _group_ids(groups, scores_array.shape)
    selected = _mask(mask, scores_array.shape)
    scores_flat, outcomes_flat = _selected("scores", scores_array, outcomes, selected)
    if len(scores_flat) == 0:
        return float("nan")
    _, group_flat = np.unique(group_ids[selected], return_inverse=True)
    # Sort by group, then by descending score; runs of equal (group, score) are ties.
    order = np.lexsort((-scores_flat, group_flat))
    group_sorted, score_sorted = group_flat[order], scores_flat[order]
    hits = outcomes_flat[order].astype(np.float64)
    sizes = np.bincount(group_sorted)
    group_start = np.concatenate([[0], np.cumsum(sizes)[:-1]])
    places = np.ceil(fraction * sizes).astype(np.int64)
    position = np.arange(len(order)) - group_start[group_sorted]
    new_run = np.concatenate([[True], (group_sorted[1:] != group_sorted[:-1])
                              | (score_sorted[1:] != score_sorted[:-1])])
    run = np.cumsum(new_run) - 1
    run_first = position[new_run]
    run_length = np.bincount(run)
    remaining = places[group_sorted] - run_first[run]
    share = np.clip(remaining / run_length[run], 0.0, 1.0)
    precision = np.bincount(group_sorted, weights=share * hits) / places
    return float(precision.mean())


def brier_score(probabilities, outcomes, mask=None) -> float:
    """Mean squared error of probabilities in [0, 1] against the outcomes."""
    probabilities, outcomes = _selected("probabilities", probabilities, outcomes, mask,
                                        probability=True)
    if len(probabilities) == 0:
        return float("nan")
    return float(np.mean((probabilities - outcomes) ** 2))


def log_loss(probabilities, outcomes, mask=None, eps: float = 1e-7) -> float:
    """Mean negative log-likelihood (natural log) of the outcomes; probabilities in [0, 1] are
    clipped to [eps, 1 - eps] so that a confident miss costs -log(eps), not infinity."""
    eps = _checks.probability("eps", eps)
    if not 0.0 < eps < 0.5:
        raise ValueError(f"eps must be in (0, 0.5), got {eps!r}")
    probabilities, outcomes = _selected("probabilities", probabilities, outcomes, mask,
                                        probability=True)
    if len(probabilities) == 0:
        return float("nan")
    clipped = np.clip(probabilities, eps, 1.0 - eps)
    return float(-np.mean(np.where(outcomes, np.log(clipped), np.log1p(-clipped))))


class Classification(NamedTuple):
    """Scores of the decisions `probability > threshold`: accuracy, precision, recall and F1 of
    the positive class (precision 0 without a positive decision, recall 0 without a positive
    outcome, F1 0 where both are 0, as scikit-learn's zero_division=0); NaN with nothing
    selected."""

    accuracy: float
    precision: float
    recall: float
    f1: float


def classification(probabilities, outcomes, mask=None, threshold: float = 0.5) -> Classification:
    """Accuracy, precision, recall and F1 of thresholded probabilities in [0, 1] (Perpetua's
    metrics at threshold 0.5)."""
    threshold = _checks.probability("threshold", threshold)
    probabilities, outcomes = _selected("probabilities", probabilities, outcomes, mask,
                                        probability=True)
    if len(probabilities) == 0:
        return Classification(*(float("nan"),) * 4)
    decided = probabilities > threshold
    true_positives = int(np.sum(decided & outcomes))
    precision = true_positives / max(int(decided.sum()), 1)
    recall = true_positives / max(int(outcomes.sum()), 1)
    f1 = 2 * precision * recall / (precision + recall) if precision + recall > 0 else 0.0
    return Classification(float(np.mean(decided == outcomes)), float(precision), float(recall),
                          float(f1))


def _selected(name, scores, outcomes, mask, probability=False):
    """Validated float64 scores [n] and bool outcomes [n] of the selected entries."""
    scores = _checks.as_numeric(name, scores)
    outcomes = _checks.as_mask("outcomes", outcomes, scores.shape)
    mask = _mask(mask, scores.shape)
    _checks.check_finite(name, scores, where=mask)
    if probability:
        outside = mask & ((scores < 0) | (scores > 1))
        if outside.any():
            flat = int(np.flatnonzero(outside)[0])
            index = ", ".join(str(i) for i in np.unravel_index(flat, scores.shape))
            raise ValueError(f"{name}[{index}] = {scores.flat[flat].item()!r} is not a "
                             "probability in [0, 1]")
    return scores[mask].astype(np.float64), outcomes[mask]


def _mask(mask, shape) -> np.ndarray:
    return np.ones(shape, bool) if mask is None else _checks.as_mask("mask", mask, shape)


def _group_ids(groups, shape) -> np.ndarray:
    """int64 ids of shape `shape`; for 2-D scores with [F] groups, one id per (group, column)."""
    columns = shape[1] if len(shape) == 2 else 1
    if groups is None:
        ids = np.zeros(shape[:1], np.int64) if len(shape) == 2 else np.zeros(shape, np.int64)
    else:
        ids = _checks.as_numeric("groups", groups)
        if np.issubdtype(ids.dtype, np.floating):
            _checks.check_finite("groups", ids)
            if (ids != np.round(ids)).any():
                flat = int(np.flatnonzero(ids != np.round(ids))[0])
                raise ValueError(f"groups[{flat}] = {ids.flat[flat].item()!r} is not an integer")
        ids = ids.astype(np.int64)
        if ids.shape == shape:
            return ids
        if not (len(shape) == 2 and ids.shape == shape[:1]):
            raise ValueError(f"groups must have shape {shape} or, for 2-D scores, "
                             f"({shape[0]},); got {ids.shape}")
    if len(shape) == 2:
        _, dense = np.unique(ids, return_inverse=True)
        return dense.reshape(-1)[:, None] * columns + np.arange(columns)[None, :]
    return ids


def _average_ranks(values: np.ndarray) -> np.ndarray:
    """1-based ranks, tied values sharing the mean of their ranks."""
    order = np.argsort(values, kind="stable")
    sorted_values = values[order]
    new_value = np.concatenate([[True], sorted_values[1:] != sorted_values[:-1]])
    tie_group = np.cumsum(new_value) - 1
    counts = np.bincount(tie_group)
    first = np.flatnonzero(new_value)
    mean_rank = first + (counts + 1) / 2.0
    ranks = np.empty(len(values), np.float64)
    ranks[order] = mean_rank[tie_group]
    return ranks
