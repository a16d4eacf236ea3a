"""Navigation metrics of a selection: how many of the selected features matched, how many of those
correctly, and how far the voted heading is from the truth.

Per case (a local map at a traversal, for one configuration): `n_matched` selected features that were
matched, `n_correct` of them within the tolerance of the true shift, `n_incorrect` the others;
`r_c/a = n_correct / n_matched` (0 without matches), `r_c/i = n_correct / (n_incorrect + 1)`; the
heading deviation `|expected - shift|` (px) between the true shift (the dx of a correct match) and
the voted one. Everything is per case and batches over leading axes (configurations, traversals);
`summary` gives the columns of the thesis tables.
"""
from __future__ import annotations

from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import _checks, heading


class NavigationMetrics(NamedTuple):
    """Per case, all of the per-map shape: n_matched, n_correct, n_incorrect: int32;
    shift: float32 voted dx (px); deviation: float32 |expected - shift| (px; NaN where the
    expected shift is NaN, i.e. unknown)."""

    n_matched: jax.Array
    n_correct: jax.Array
    n_incorrect: jax.Array
    shift: jax.Array
    deviation: jax.Array


def evaluate(dx, mask, expected, tolerance: float = 30.0, groups=None,
             num_groups: int | None = None, **vote_settings) -> NavigationMetrics:
    """Vote with the matches in `mask` and compare with the true shift.

    dx, mask: [..., K] (one map per row) or [..., F] with `groups` [F], as
    `tempjax.heading.histogram_vote`; `mask` marks the selected features that were matched.
    expected: the dx of a correct match (the true shift) per map, broadcastable to the per-map
    shape ([...], or [..., num_groups] with groups). tolerance: px, also the vote's.
    vote_settings: bins, bin_width, min_inliers of the vote.
    """
    tolerance = _checks.positive("tolerance", tolerance)
    settings = heading.VoteSettings(tolerance=tolerance, **vote_settings).checked()
    dx, mask = heading.checked_matches(dx, mask)
    rows = heading.map_rows(dx.shape, groups, num_groups)
    expected = jnp.asarray(_checks.as_numeric("expected", expected), jnp.float32)
    per_map = rows.maps_shape(dx.shape)
    try:
        expected = jnp.broadcast_to(expected, per_map)
    except ValueError:
        raise ValueError(f"expected has shape {tuple(expected.shape)}; it must broadcast to the "
                         f"per-map shape {per_map} (one true shift per map; NaN: unknown)"
                         ) from None
    return _evaluate(dx, mask, expected, rows, settings)


@partial(jax.jit, static_argnums=4)
def _evaluate(dx, mask, expected, rows, settings) -> NavigationMetrics:
    vote = heading.vote(dx, mask, rows, settings)
    correct = heading.correct_matches(dx, mask, expected, rows, settings.tolerance)
    return metrics(vote.shift, mask, correct, expected, rows)


def metrics(shift, mask, correct, expected, rows: heading.Rows) -> NavigationMetrics:
    """Array-level metrics (jit-able): `mask` the selected matches, `correct` those of them that
    are correct, `shift` the voted and `expected` the true shift per map."""
    n_matched = rows.sum(mask.astype(jnp.int32))
    n_correct = rows.sum((mask & correct).astype(jnp.int32))
    return NavigationMetrics(n_matched, n_correct, n_matched - n_correct, shift,
                             deviation(expected, shift))


def deviation(expected, shift):
    """|expected - shift| (px), the heading deviation."""
    return jnp.abs(jnp.asarray(expected, jnp.float32) - jnp.asarray(shift, jnp.float32))


def r_ca(n_correct, n_matched):
    """n_correct / n_matched, the share of the selected matches that are correct; 0 where nothing
    was matched (no correct match: the map gave the heading no information)."""
    n_correct = jnp.asarray(n_correct, jnp.float32)
    n_matched = jnp.asarray(n_matched, jnp.float32)
    return jnp.where(n_matched > 0, n_correct / jnp.maximum(n_matched, 1.0), 0.0)


def r_ci(n_correct, n_incorrect):
    """n_correct / (n_incorrect + 1)."""
    return jnp.asarray(n_correct, jnp.float32) / (jnp.asarray(n_incorrect, jnp.float32) + 1.0)


SUMMARY_COLUMNS = ("n_correct", "n_matched", "n_incorrect", "r_ci", "r_ca", "mean_deviation",
                   "median_deviation", "cases")


def summary(result: NavigationMetrics, valid=None) -> dict:
    """The thesis-table columns over the cases where `valid` (default: every case with a known
    deviation): means per case of n_correct, n_matched, n_incorrect, r_c/i and r_c/a; mean and
    median heading deviation; the number of cases."""
    arrays = [np.asarray(value) for value in result]
    shape = arrays[0].shape
    known = np.isfinite(arrays[4])
    valid = known if valid is None else _checks.as_mask("valid", valid, shape) & known
    n_matched, n_correct, n_incorrect, _, deviations = (array[valid] for array in arrays)
    if not valid.any():
        return {column: float("nan") for column in SUMMARY_COLUMNS[:-1]} | {"cases": 0}
    return {
        "n_correct": float(n_correct.mean()),
        "n_matched": float(n_matched.mean()),
        "n_incorrect": float(n_incorrect.mean()),
        "r_ci": float(np.mean(np.asarray(r_ci(n_correct, n_incorrect)))),
        "r_ca": float(np.mean(np.asarray(r_ca(n_correct, n_matched)))),
        "mean_deviation": float(deviations.mean()),
        "median_deviation": float(np.median(deviations)),
        "cases": int(valid.sum()),
    }
