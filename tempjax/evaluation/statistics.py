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
