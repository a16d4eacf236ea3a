"""Time-of-period histogram: the fraction of +1 states in each bin of the period (e.g. of the week).

A baseline for periodic models: p(t) = k_b / n_b for the bin b of (t mod period), where n_b counts a
feature's observations in that bin and k_b those with state +1; a bin without observations gives the
feature's overall fraction (0.5 for a feature never observed). Bins start at the state's reference
(the first history's origin, or an exact integer seconds), so that predictions depend only on times
relative to it.
"""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .. import _checks
from ..history import Observations
from .base import Kernel, TemporalModel, make_model
from .registry import ModelSpec, Option, number, register

__all__ = ["time_histogram"]

MAX_BINS = 1 << 20  # a week in seconds is 604800 bins
# Periods and bin widths float32 holds as normal numbers: the kernels bin float32 offsets, and a
# period float32 rounds to inf or 0 would put every observation in one bin.
SECONDS_RANGE = (float(np.finfo(np.float32).tiny), float(np.finfo(np.float32).max))


class HistogramStats(NamedTuple):
    """observed: [F, B] int32 observations per bin; matched: [F, B] int32 those with state +1."""

    observed: jax.Array
    matched: jax.Array


def time_histogram(period: float = 604800.0, bin_width: float = 600.0) -> TemporalModel:
    """Histogram of (t mod period) in bins of `bin_width` seconds (default: the week in 10 minutes);
    predict gives P(state == +1) [F]. period must be a multiple of bin_width."""
    period = _checks.within("period", period, *SECONDS_RANGE, " s")
    bin_width = _checks.within("bin_width", bin_width, *SECONDS_RANGE, " s")
    bins = round(period / bin_width)
    if bins > MAX_BINS:
        raise ValueError(f"period / bin_width = {period / bin_width:.6g} bins is outside the "
                         f"supported range [1, {MAX_BINS}] (the counts are [features, bins])")
    if bins < 1 or abs(bins * bin_width - period) > 1e-9 * period:
        raise ValueError(f"period = {period!r} must be a multiple of bin_width = {bin_width!r}")

    bin_of, init, update = _bin_counts(HistogramStats, period, bin_width, bins)

    def predict(stats: HistogramStats, offsets: jax.Array) -> jax.Array:
        observed = jnp.take(stats.observed, bin_of(offsets), axis=1).astype(jnp.float32)
        matched = jnp.take(stats.matched, bin_of(offsets), axis=1).astype(jnp.float32)
        total = jnp.sum(stats.observed, axis=1).astype(jnp.float32)
        overall = jnp.where(total > 0, jnp.sum(stats.matched, axis=1) / jnp.maximum(total, 1.0),
                            0.5)
        return jnp.where(observed > 0, matched / jnp.maximum(observed, 1.0), overall[:, None])

    return make_model("time_histogram", {"period": period, "bin_width": bin_width},
                      Kernel(init, update, predict))


def _bin_counts(stats_type, period: float, bin_width: float, bins: int):
    """The counting shared by the histogram models: (bin_of, init, update). bin_of(offsets) is the
    int32 bin of (offset mod period) in bins of bin_width seconds; init(F) and update(stats, obs)
    give stats_type(observed, matched), [F, bins] int32 observations and +1 states per bin."""

    def bin_of(offsets):
        # fmod is exact in floating point, so the bin of an integer-second offset is exact.
        return jnp.clip(jnp.floor(jnp.mod(offsets, period) / bin_width).astype(jnp.int32), 0,
                        bins - 1)

    def init(num_features: int):
        zeros = jnp.zeros((num_features, bins), jnp.int32)
        return stats_type(zeros, zeros)

    def update(stats, obs: Observations):
        index = bin_of(obs.feature_times)
        rows = jnp.broadcast_to(jnp.arange(index.shape[0])[:, None], index.shape)
        valid = obs.feature_mask.astype(jnp.int32)
        return stats_type(stats.observed.at[rows, index].add(valid),
                          stats.matched.at[rows, index].add(valid * (obs.states == 1)))

    return bin_of, init, update


register(ModelSpec(
    "time_histogram", time_histogram,
    options=(Option("period", number, "seconds of the period the bins divide (a week)"),
             Option("bin_width", number, "seconds per bin (period must be a multiple)")),
    examples={"time_histogram": {"bin_width": 3600.0}},
    invalid=({"period": 0.0}, {"bin_width": -1.0}, {"bin_width": 7000.0},
             {"period": 1e10, "bin_width": 1.0}, {"period": 1e39, "bin_width": 1e33})))
