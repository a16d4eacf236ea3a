"""Heading by histogram voting over the horizontal shifts of matches (BearNav), and match labels.

A match of a map feature has `dx = x_map - x_view` (px). Per local map, the shifts of its matches
vote in `bins` bins of `bin_width` px centred on 0: bin = floor((dx + bin_width / 2) / bin_width) +
bins // 2, clamped to [0, bins - 1] (the original C truncated toward zero, which made the centre bin
twice as wide). The winning bin is the first maximum; the inliers are the matches with
|dx - centre(winner)| < tolerance; the shift is the mean dx of the inliers, 0 with fewer than
`min_inliers`. Labels: +1 inlier (matched correctly), -1 any other match, 0 unmatched.

Two layouts, one kernel: `dx [..., K]` with one map per row, or `dx [..., F]` with `groups [F]`
giving the map of every feature (the map layout of a History: no padding to the largest map).
"""
from __future__ import annotations

from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from . import _checks, _native
from ._aligned import padded_on_device
from ._time import bucket


class Vote(NamedTuple):
    """shift: [..., B] float32 px (0 where fewer than `min_inliers` inliers); winner: [..., B] int32
    winning bin; histogram: [..., B, bins] int32; inliers: bool, the shape of `dx`. B = the rows
    of `dx` without groups, num_groups with them."""

    shift: jax.Array
    winner: jax.Array
    histogram: jax.Array
    inliers: jax.Array


class VoteSettings(NamedTuple):
    """The voting rule (BearNav defaults); static in compiled code."""

    bins: int = 41
    bin_width: float = 20.0
    tolerance: float = 30.0
    min_inliers: int = 3

    def checked(self) -> "VoteSettings":
        bins = _checks.count("bins", self.bins)
        if bins % 2 == 0:
            raise ValueError(f"bins must be odd (a bin centred on a shift of 0), got {bins}")
        return VoteSettings(bins, _checks.positive("bin_width", self.bin_width),
                            _checks.positive("tolerance", self.tolerance),
                            _checks.count("min_inliers", self.min_inliers))


def histogram_vote(dx, mask=None, bins: int = 41, bin_width: float = 20.0,
                   tolerance: float = 30.0, min_inliers: int = 3, groups=None,
                   num_groups: int | None = None) -> Vote:
    """Vote the heading shift of every map.

    dx: [..., K] px, one map per row, or [..., F] with `groups` [F] (int map ids; `num_groups`
    maps, default max + 1). mask: bool of the shape of `dx`, the entries that are matches
    (default: all); dx may be anything (NaN) where masked out, and must be a finite number
    float32 holds where not (integers up to +-2**24). Maps without matches (also K = 0) have
    shift 0 and winner 0.
    """
    settings = VoteSettings(bins, bin_width, tolerance, min_inliers).checked()
    concrete = _checks.is_concrete(dx, mask, groups)
    # On the host the kernel checks the matches' dx itself, in the pass that votes.
    on_host = concrete and _native.on_host() and np.size(dx) > 0
    dx, mask = checked_matches(dx, mask, finite=not on_host)
    if not concrete:
        return _vote_compiled(dx, mask, map_rows(dx.shape, groups, num_groups), settings)
    group_array, maps = _checks.group_ids(groups, dx.shape, num_groups, batched=False,
                                          of="matches")
    if on_host:
        return _vote_on_host(dx, mask, group_array, maps, settings)
    # Padded to shape buckets with masked-out matches (which change nothing) so that calls of
    # similar size share one compilation: one host copy, which a CPU device adopts.
    shape = dx.shape
    count, width = int(np.prod(shape[:-1], dtype=np.int64)), shape[-1]
    padded_shape = (_row_bucket(count), bucket(width))
    rows = Rows() if group_array is None else Rows(
        padded_on_device(group_array, padded_shape[1:]), maps)
    result = _vote_compiled(padded_on_device(dx.reshape(count, width), padded_shape),
                            padded_on_device(mask.reshape(count, width), padded_shape), rows,
                            settings)
    if padded_shape == shape:
        return result
    return _unpadded(result, shape, rows.maps_shape(shape))


def _vote_on_host(dx: np.ndarray, mask: np.ndarray, group_array, maps: int,
                  settings: VoteSettings) -> Vote:
    """The vote of checked host matches by the C++ kernel on the arrays as they are (no padding,
    no compilation), its results adopted by the CPU device."""
    shape = dx.shape
    rows_shape = (int(np.prod(shape[:-1], dtype=np.int64)), shape[-1])
    group = np.zeros(shape[-1], np.int32) if group_array is None else group_array
    result = _native.vote_on_host(dx.reshape(rows_shape), mask.reshape(rows_shape), group, maps,
                                  *settings)
    if isinstance(result, int):  # the flat index of the first match whose dx is not finite
        raise ValueError(f"dx{_checks._index(result, shape)} = {dx.flat[result].item()!r} is not "
                         "finite")
    maps_shape = shape[:-1] if group_array is None else shape[:-1] + (maps,)
    shift, winner, histogram, inliers = result
    return Vote(*jax.device_put((shift.reshape(maps_shape), winner.reshape(maps_shape),
                                 histogram.reshape(maps_shape + (settings.bins,)),
                                 inliers.reshape(shape))))


@partial(jax.jit, static_argnums=(1, 2))
def _unpadded(vote: Vote, shape: tuple, maps_shape: tuple) -> Vote:
    """The vote of padded matches [R', K'] as that of the matches of `shape` [..., K] (per-map
    values of `maps_shape`): one compiled call."""
    count = int(np.prod(shape[:-1], dtype=np.int64))
    return Vote(vote.shift[:count].reshape(maps_shape), vote.winner[:count].reshape(maps_shape),
                vote.histogram[:count].reshape(maps_shape + vote.histogram.shape[-1:]),
                vote.inliers[:count, : shape[-1]].reshape(shape))


def label_matches(dx, mask, vote: Vote | None = None, expected=None, tolerance: float = 30.0,
                  groups=None, num_groups: int | None = None) -> jax.Array:
    """int8 labels of the shape of `dx`: +1 matched correctly, -1 another match, 0 unmatched.

    Correct means an inlier of `vote` (the result of `histogram_vote` on the same matches), or,
    given `expected` (the dx of a correct match per map, i.e. the true shift; [..., B] like a
    vote's shift), |dx - expected| < tolerance. Give exactly one of the two.
    """
    if (vote is None) == (expected is None):
        raise ValueError("label_matches needs exactly one of vote= (label against the vote) and "
                         "expected= (against a known shift)")
    dx, mask = checked_matches(dx, mask)
    if vote is not None:
        if tuple(vote.inliers.shape) != tuple(dx.shape):
            raise ValueError(f"vote.inliers has shape {tuple(vote.inliers.shape)} but dx has "
                             f"{tuple(dx.shape)}; vote on the same matches")
        return match_states(mask, vote.inliers)
    tolerance = _checks.positive("tolerance", tolerance)
    rows = map_rows(dx.shape, groups, num_groups)
    expected = _expected(expected, rows, dx.shape)
    return match_states(mask, correct_matches(dx, mask, expected, rows, tolerance))


# -- array-level functions (jit-able, no host checks) --------------------------------------------

@jax.tree_util.register_pytree_node_class
class Rows:
    """Which map every match belongs to. groups None: every row of dx [..., K] is one map; else
    groups [F] int32 gives one of `count` maps (static) to every column of dx [..., F]."""

    def __init__(self, groups: jax.Array | None = None, count: int = 1):
        self.groups = groups
        self.count = count

    def tree_flatten(self):
        return (self.groups,), self.count

    @classmethod
    def tree_unflatten(cls, count, children):
        return cls(children[0], count)

    def maps_shape(self, shape) -> tuple:
        """Shape of per-map values for matches of `shape`."""
        return tuple(shape[:-1]) if self.groups is None else tuple(shape[:-1]) + (self.count,)

    def ids(self, shape) -> jax.Array:
        """int32 of `shape`: the flat index of every match's map in `maps_shape(shape)`."""
        leading = tuple(shape[:-1])
        batch = jnp.arange(int(np.prod(leading, dtype=np.int64)), dtype=jnp.int32)
        batch = batch.reshape(leading + (1,))
        if self.groups is None:
            return jnp.broadcast_to(batch, tuple(shape))
        return batch * self.count + self.groups

    def broadcast(self, values: jax.Array) -> jax.Array:
        """[..., B] per-map values -> per match (the shape of dx)."""
        if self.groups is None:
            return values[..., None]
        return jnp.take(values, self.groups, axis=-1)

    def sum(self, values: jax.Array) -> jax.Array:
        """Per-match values -> [..., B] sums per map."""
        if self.groups is None:
            return jnp.sum(values, axis=-1)
        shape = self.maps_shape(values.shape)
        sums = jax.ops.segment_sum(values.reshape(-1), self.ids(values.shape).reshape(-1),
                                   int(np.prod(shape, dtype=np.int64)))
        return sums.reshape(shape)


def vote(dx: jax.Array, mask: jax.Array, rows: Rows, settings: VoteSettings) -> Vote:
    """`histogram_vote` on device arrays (dx float32, mask bool, both [..., K] or [..., F])."""
    if not _native.available():
        return _vote_xla(dx, mask, rows, settings)
    return lax.platform_dependent(dx, mask, rows, cpu=partial(_vote_native, settings=settings),
                                  default=partial(_vote_xla, settings=settings))


def _vote_native(dx, mask, rows: Rows, settings: VoteSettings) -> Vote:
    """The vote by the C++ kernel: one pass for the histograms, one for the inliers and the
    mean. XLA:CPU runs the scatter-add of `_vote_xla` one element at a time, with bounds checks."""
    shape, maps_shape = dx.shape, rows.maps_shape(dx.shape)
    width = shape[-1]
    groups = jnp.zeros(width, jnp.int32) if rows.groups is None else rows.groups
    rows_shape = (int(np.prod(shape[:-1], dtype=np.int64)), width)
    shift, winner, histogram, inliers = _native.vote(
        dx.reshape(rows_shape), mask.reshape(rows_shape), groups, rows.count, *settings)
    return Vote(shift.reshape(maps_shape), winner.reshape(maps_shape),
                histogram.reshape(maps_shape + (settings.bins,)), inliers.reshape(shape))


def _vote_xla(dx, mask, rows: Rows, settings: VoteSettings) -> Vote:
    bins, width = settings.bins, np.float32(settings.bin_width)
    centre_bin = bins // 2
    index = jnp.floor((dx + width / np.float32(2.0)) / width) + centre_bin
    index = jnp.clip(jnp.where(mask, index, 0.0), 0, bins - 1).astype(jnp.int32)
    maps_shape = rows.maps_shape(dx.shape)
    num_maps = int(np.prod(maps_shape, dtype=np.int64))
    slots = jnp.where(mask, rows.ids(dx.shape) * bins + index, num_maps * bins)
    histogram = jnp.zeros(num_maps * bins, jnp.int32).at[slots.reshape(-1)].add(1, mode="drop")
    histogram = histogram.reshape(maps_shape + (bins,))
    winner = jnp.argmax(histogram, axis=-1).astype(jnp.int32)
    centre = (winner - centre_bin).astype(jnp.float32) * width
    inliers = mask & (jnp.abs(dx - rows.broadcast(centre)) < np.float32(settings.tolerance))
    count = rows.sum(inliers.astype(jnp.int32))
    total = rows.sum(jnp.where(inliers, dx, 0.0))
    shift = jnp.where(count >= max(settings.min_inliers, 1), total / jnp.maximum(count, 1), 0.0)
    return Vote(shift.astype(jnp.float32), winner, histogram, inliers)


_vote_compiled = jax.jit(vote, static_argnums=3)


def _row_bucket(rows: int) -> int:
    """Padded number of maps: a power of two up to 1024, then a multiple of 1024 (under 10% of
    padding where the data is large)."""
    return bucket(rows, minimum=1) if rows <= 1024 else -(-rows // 1024) * 1024


def correct_matches(dx, mask, expected, rows: Rows, tolerance: float) -> jax.Array:
    """bool: matches with |dx - expected of their map| < tolerance."""
    return mask & (jnp.abs(dx - rows.broadcast(expected)) < np.float32(tolerance))


def match_states(mask, correct) -> jax.Array:
    """int8: +1 where correct, -1 other matches, 0 unmatched."""
    return jnp.where(mask, jnp.where(correct, 1, -1), 0).astype(jnp.int8)


# -- validation ---------------------------------------------------------------------------------

def checked_matches(dx, mask, finite: bool = True):
    """(dx float32, mask bool) checked on the host where concrete (then numpy arrays), for their
    shapes where traced. Only the matches (mask) of dx must be finite numbers float32 holds
    (`finite`: checked here; else the caller checks that they are finite)."""
    concrete = _checks.is_concrete(dx)
    if concrete:
        dx = _checks.as_numeric("dx", dx)
    if dx.ndim == 0:
        raise ValueError("dx must have at least 1 dimension (matches last), got a scalar")
    if mask is None:
        mask = (np.ones if concrete else jnp.ones)(dx.shape, bool)
    elif _checks.is_concrete(mask):
        mask = _checks.as_mask("mask", mask, tuple(dx.shape))
    elif tuple(mask.shape) != tuple(dx.shape):
        raise ValueError(f"mask must have shape {tuple(dx.shape)}, got {tuple(mask.shape)}")
    if concrete:
        # The kernels take dx as float32: beyond, matches would become infinite or be rounded.
        matches = mask if _checks.is_concrete(mask) else None
        dx = _checks.as_float32_values("dx", dx, where=matches)
        if matches is not None:
            if finite:
                _checks.check_finite("dx", dx, where=matches)
            with np.errstate(over="ignore"):  # only entries that are not matches can overflow
                return np.asarray(dx, np.float32), mask
    return jnp.asarray(dx, jnp.float32), jnp.asarray(mask).astype(bool)


def map_rows(shape, groups, num_groups) -> Rows:
    """The maps of matches of `shape`: one per row without groups, else groups [F] of
    num_groups maps (default: the largest id + 1; required inside compiled code)."""
    groups, count = _checks.group_ids(groups, shape, num_groups, batched=False, of="matches")
    return Rows() if groups is None else Rows(jnp.asarray(groups, jnp.int32), count)


def _expected(expected, rows: Rows, shape):
    """The true shift per map, broadcast to the per-map shape of matches of `shape`."""
    if _checks.is_concrete(expected):
        expected = _checks.as_float32_values("expected", expected)
        _checks.check_finite("expected", expected)
    per_map = rows.maps_shape(shape)
    try:
        return jnp.broadcast_to(jnp.asarray(expected, jnp.float32), per_map)
    except ValueError:
        raise ValueError(f"expected has shape {tuple(np.shape(expected))}; it must broadcast to "
                         f"the per-map shape {per_map} (one true shift per map)") from None
