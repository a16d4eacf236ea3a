"""Comparing configurations on paired samples: paired t-tests, the domination table, the CDF.

Samples are paired when every configuration was run on the same N cases (test traversal x local
map), so `values` is [C, N]. Lower values are better by default (heading deviations).
"""
from __future__ import annotations

import warnings
from typing import NamedTuple

import numpy as np

from .. import _checks
from .._optional import require


class PairedTests(NamedTuple):
    """statistic, pvalue: [C, C] paired t-test of configuration i against j (NaN where all the
    differences are 0, e.g. i == j; p = 0 where they are one non-zero constant). better: [C, C] bool, i is significantly better than j
    (p < alpha and i's mean is the better one)."""

    statistic: np.ndarray
    pvalue: np.ndarray
    better: np.ndarray
    alpha: float


class Domination(NamedTuple):
    """n_d: [C] configurations each one significantly beats; n_s: [C] that significantly beat it;
    delta = n_d - n_s."""

    n_d: np.ndarray
    n_s: np.ndarray
    delta: np.ndarray


def _values(values) -> np.ndarray:
    values = _checks.as_numeric("values", values, ndim=2).astype(np.float64)
    _checks.check_finite("values", values)
    if values.shape[1] < 2:
        raise ValueError(f"values needs at least 2 paired samples per configuration, got shape "
                         f"{values.shape}")
    return values


def paired_tests(values, alpha: float = 0.05, lower_is_better: bool = True) -> PairedTests:
    """Paired two-sided t-test (`scipy.stats.ttest_rel`) between every pair of rows of `values`."""
    stats = require("scipy.stats", "the paired t-test")
    values = _values(values)
    alpha = _checks.probability("alpha", alpha)
    with warnings.catch_warnings(), np.errstate(divide="ignore", invalid="ignore"):
        # Pairs whose differences are all 0 have no t statistic; scipy says so with a warning and
        # a NaN, and a NaN is never significant below.
        warnings.simplefilter("ignore", RuntimeWarning)
        result = stats.ttest_rel(values[:, None, :], values[None, :, :], axis=-1)
    statistic, pvalue = np.asarray(result.statistic), np.asarray(result.pvalue)
    means = values.mean(axis=1)
    ahead = means[:, None] < means[None, :] if lower_is_better else means[:, None] > means[None, :]
    better = ahead & (pvalue < alpha)
    return PairedTests(statistic, pvalue, better, alpha)


def domination(better) -> Domination:
    """The domination counts of a [C, C] `better` matrix (e.g. `paired_tests(...).better`)."""
    better = np.asarray(better, bool)
    if better.ndim != 2 or better.shape[0] != better.shape[1]:
        raise ValueError(f"better must be a square [C, C] matrix, got shape {better.shape}")
    n_d = better.sum(axis=1)
    n_s = better.sum(axis=0)
    return Domination(n_d, n_s, n_d - n_s)


def cdf(values, thresholds) -> np.ndarray:
    """[C, X] share of each row's values that are <= each threshold."""
    values = _checks.as_numeric("values", values, ndim=2)
    thresholds = _checks.as_numeric("thresholds", thresholds, ndim=1)
    return (values[:, :, None] <= thresholds[None, None, :]).mean(axis=1)


def holm(pvalues) -> np.ndarray:
    """Holm-Bonferroni adjusted p-values of a family of m tests (any shape).

    The i-th smallest p-value (i = 1 .. m) becomes max over j <= i of min(1, (m - j + 1) p_(j)); a
    hypothesis is rejected at level alpha where its adjusted p-value is below alpha, which keeps the
    family-wise error rate at alpha. A NaN (a test without a statistic, e.g. identical samples)
    counts in m, is never rejected and stays NaN.
    """
    pvalues = np.asarray(pvalues, np.float64)
    flat = pvalues.ravel()
    inside = np.isnan(flat) | ((flat >= 0) & (flat <= 1))
    if not inside.all():
        index = int(np.flatnonzero(~inside)[0])
        raise ValueError(f"pvalues[{index}] = {float(flat[index])!r} is not a probability")
    count = flat.size
    order = np.argsort(np.where(np.isnan(flat), np.inf, flat), kind="stable")
    scaled = np.minimum(1.0, (count - np.arange(count)) * np.nan_to_num(flat[order], nan=1.0))
    adjusted = np.empty(count)
    adjusted[order] = np.maximum.accumulate(scaled)
    adjusted[np.isnan(flat)] = np.nan
    return adjusted.reshape(pvalues.shape)


class PairedDifference(NamedTuple):
    """Each configuration against a reference on paired samples, [C] each.

    difference: mean of (values - reference values); low, high: its bootstrap confidence interval;
    pvalue: paired two-sided t-test (NaN where every difference is 0); adjusted: Holm's correction
    over the C tests; better, worse: significantly better or worse after the correction.
    """

    difference: np.ndarray
    low: np.ndarray
    high: np.ndarray
    pvalue: np.ndarray
    adjusted: np.ndarray
    better: np.ndarray
    worse: np.ndarray


def bootstrap_interval(differences, confidence: float = 0.95, resamples: int = 4000,
                       seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Percentile bootstrap interval (low, high) [C] of the mean of each row of `differences`
    [C, N]. Every row is resampled with the same draws of the N paired cases (seeded, so the
    interval is reproducible)."""
    differences = _values(differences)
    confidence = _checks.probability("confidence", confidence)
    resamples = _checks.count("resamples", resamples)
    if resamples < 2:
        raise ValueError(f"resamples must be >= 2, got {resamples}")
    cases = differences.shape[1]
    rng = np.random.default_rng(seed)
    # How often each case is drawn in each resample: the means are one matrix product.
    counts = rng.multinomial(cases, np.full(cases, 1.0 / cases), size=resamples)
    means = differences @ counts.T.astype(np.float64) / cases                       # [C, B]
    tail = 100 * (1 - confidence) / 2
    low, high = np.percentile(means, [tail, 100 - tail], axis=1)
    return low, high


def against_reference(values, reference: int = 0, alpha: float = 0.05,
                      lower_is_better: bool = True, confidence: float = 0.95,
                      resamples: int = 4000, seed: int = 0) -> PairedDifference:
    """Every row of `values` [C, N] against row `reference`: mean paired difference with its
    bootstrap interval, paired t-test, Holm's correction over the C - 1 other rows (the reference's
    own entries are NaN and not counted)."""
    stats = require("scipy.stats", "the paired t-test")
    values = _values(values)
    alpha = _checks.probability("alpha", alpha)
    reference = _checks.count("reference", reference)
    if reference >= len(values):
        raise ValueError(f"reference must be a row of values (0 .. {len(values) - 1}), got "
                         f"{reference}")
    differences = values - values[reference]
    low, high = bootstrap_interval(differences, confidence, resamples, seed)
    with warnings.catch_warnings(), np.errstate(divide="ignore", invalid="ignore"):
        warnings.simplefilter("ignore", RuntimeWarning)
        pvalue = np.asarray(stats.ttest_rel(values, np.broadcast_to(values[reference],
                                                                     values.shape),
                                            axis=1).pvalue, np.float64)
    pvalue[reference] = np.nan
    others = np.arange(len(values)) != reference
    adjusted = np.full(len(values), np.nan)
    adjusted[others] = holm(pvalue[others])
    difference = differences.mean(axis=1)
    significant = adjusted < alpha
    ahead = difference < 0 if lower_is_better else difference > 0
    return PairedDifference(difference, low, high, pvalue, adjusted, significant & ahead,
                            significant & ~ahead & (difference != 0))
