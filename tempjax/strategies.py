"""Selection strategies: scores -> a boolean mask of the features worth matching now.

Every strategy takes `scores [..., F]` and optional `groups` ([F] or [..., F]: the local map of each
feature; selection happens inside each map) and returns a bool mask of the shape of `scores`.
Leading axes are independent batches (e.g. visits or configurations); `n` may differ per batch.

Per-map selection is a segmented radix select, not a sort: scores become order-preserving unsigned
keys and every map's threshold key is fixed digit by digit from the top, with one histogram
(a scatter-add over all features) per digit, until every map needs all or none of the keys that
share the digits found so far. That is O(F) per digit with no padding to the largest map; ties at a
map's threshold are then broken by the index with the same select on index keys, only when some
map needs it. On the CPU C++ kernels (`tempjax._native`) make the same selection one map at a
time, in cache, and give the same masks; the Monte-Carlo draw there uses the kernels' own random
numbers (the same distribution; the same key gives the same draw on the same platform and
kernels). Which kernels run is decided once per call (`_dispatch`).

On the host (concrete inputs) NaN scores, scores the kernels cannot hold (floats beyond float32's
range, integers beyond int32's), negative `n`, `p` outside [0, 1] and group ids outside
[0, num_groups) (or, without num_groups, beyond 2**24) raise ValueError naming the entry. Inside
compiled code nothing can be checked: a NaN score then counts as the lowest score. Scores with no
features ([..., 0]) give an empty mask of their shape. Subnormal float32 scores (below 1.2e-38 in magnitude) count as 0, as
XLA flushes them on the CPU.
"""
from __future__ import annotations

import numbers
from functools import partial
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from . import _checks, _native, _sharding
from ._aligned import aligned_empty
from ._time import bucket

KINDS = ("all", "n_best", "quantile", "monte_carlo")

# Monte-Carlo weight of a map's lowest score, so that every feature can be drawn.
DEFAULT_EPS = 1e-6
# Strategy parameters are float32; n beyond this (more than any map holds) means "all".
_LARGEST_COUNT = 1 << 24


# -- the strategies -------------------------------------------------------------------------------

def all(scores, groups=None, num_groups=None) -> jax.Array:  # noqa: A001 - the strategy's name
    """Every feature (the unfiltered baseline)."""
    batch = _Batch.of(scores, groups, num_groups)
    return jnp.ones(batch.shape, bool)


def n_best(scores, n, groups=None, num_groups=None) -> jax.Array:
    """The `n` highest scores of every map (ties: the lower index first); a map with at most `n`
    features keeps them all. `n`: an int, or ints of the leading shape of `scores`."""
    batch = _Batch.of(scores, groups, num_groups)
    n = _count_parameter("n", n, batch.leading)
    return batch.restore(_n_best(batch.scores, n.reshape(-1), batch.groups, batch.num_groups))


def quantile(scores, p, groups=None, num_groups=None, ties: str = "keep", response=None
             ) -> jax.Array:
    """The features of every map at or above its p-quantile (p = the fraction discarded).

    ties='keep' (the thesis' rule): every score >= the p-quantile of its map's scores, ties kept,
    so a map whose scores mostly tie keeps almost all of them. The p-quantile is numpy's default
    ('linear'): with the map's s scores in ascending order x_0.., h = p (s - 1) and
    q = x_floor(h) + (h - floor(h)) (x_ceil(h) - x_floor(h)). As q > x_floor(h) whenever
    x_ceil(h) > x_floor(h), `score >= q` is exactly `score >= x_ceil(h)`, which is what is
    computed (no interpolation rounding). h within a relative 1e-6 of an integer counts as that
    integer (so p = 0.7 of 11 scores is x_7 as in exact arithmetic, not x_8 as float rounding of
    0.7 x 10 would give). Interpolating from x_floor(h) = -inf gives q = -inf (numpy gives NaN or
    -inf there).

    ties='break': exactly ceil((1 - p) s) features of a map of s (the product within a relative
    1e-6 of an integer counts as that integer), the highest scores; equal scores are ordered by
    `response` (higher first; e.g. the detector response of each keypoint, [F] or the shape of
    `scores`), then by the index (lower first).

    `p`: a float in [0, 1], or floats of the leading shape of `scores`.
    """
    if ties not in QUANTILE_TIES:
        raise ValueError(f"ties must be one of {QUANTILE_TIES}, got {ties!r}")
    if ties == "keep" and response is not None:
        raise ValueError("response orders ties only with ties='break'")
    batch = _Batch.of(scores, groups, num_groups)
    p = _probability_parameter("p", p, batch.leading)
    if ties == "keep":
        return batch.restore(_quantile(batch.scores, p.reshape(-1), batch.groups,
                                       batch.num_groups))
    if response is not None:
        batch = _Batch.of(_tie_keys(scores, response), groups, num_groups)
    return batch.restore(_quantile_count(batch.scores, p.reshape(-1), batch.groups,
                                         batch.num_groups))


QUANTILE_TIES = ("keep", "break")


def _tie_keys(scores, response) -> jax.Array:
    """float32 [..., F] keys of the order (score, response, -index) within each row: the rank of
    every feature among its row (exact below 2**24 features). scores: checked by `_Batch.of`."""
    # Ordered as the kernels hold them (integers as int32, exactly), not rounded to float32.
    array = jnp.asarray(scores)
    width = array.shape[-1]
    if _checks.is_concrete(response):
        response = _checks.as_float32_values("response", response, int32=True)
        _checks.check_finite("response", response)
    try:
        response = jnp.broadcast_to(jnp.asarray(response), array.shape)
    except ValueError:
        raise ValueError(f"response must have shape [F] = ({width},) or the shape of scores "
                         f"{tuple(array.shape)}, got {tuple(np.shape(response))}") from None
    rows = array.reshape(int(np.prod(array.shape[:-1], dtype=np.int64)), width)
    later = jnp.broadcast_to(-jnp.arange(width), rows.shape)
    order = jnp.lexsort((later, response.reshape(rows.shape), rows), axis=-1)
    return jnp.argsort(order, axis=-1).astype(jnp.float32).reshape(array.shape)


def monte_carlo(scores, n, key, groups=None, num_groups=None, eps: float = DEFAULT_EPS
                ) -> jax.Array:
    """`n` distinct features of every map drawn without replacement with probability proportional
    to `score - min(score of the map) + eps` (roulette wheel), by Gumbel-top-k: the `n` best of
    `log(weight) + Gumbel noise`, ordered by its exponential, `weight / E` with E ~ Exp(1)
    (the exponential race). E = -log(u) for uniforms u drawn from `key` (a jax.random key): by
    `jax.random.uniform` in the pure-JAX kernel, by the C++ kernels' own generator on the CPU
    (`tempjax._native`). Deterministic for a key, the shape of `scores` and the kernels that
    run. Maps with at most `n` features keep them all. -inf scores have weight 0 (drawn only
    when nothing else is left); +inf scores are drawn first.
    """
    batch = _Batch.of(scores, groups, num_groups)
    n = _count_parameter("n", n, batch.leading)
    eps = _checks.positive("eps", eps)
    return batch.restore(_monte_carlo(batch.scores, n.reshape(-1), _random_key(key),
                                      batch.groups, batch.num_groups, eps))


# -- kernels on [R, F] rows (jit-able; groups None: one map per row) ---------------------------

class _Kernels(NamedTuple):
    """The passes of a selection that have a C++ kernel on the CPU, all of one kind.

    sizes(ids [N] int32, count) -> (features of every segment [count] int32, whether the ids
    never decrease); monte_carlo(scores [R, F], key, segments, eps, want [R, G]) -> the draw
    [R F] bool; keep(values [R F], segments, want [R, G], ties) -> [R F] bool."""

    sizes: Callable
    monte_carlo: Callable
    keep: Callable


def _dispatch(body, *operands):
    """body(kernels, *operands) with the C++ kernels on the CPU where they are built, else (and
    on other platforms) the pure-JAX kernels: the one choice of kernels of a call."""
    if not _native.available():
        return body(_JAX_KERNELS, *operands)
    return lax.platform_dependent(*operands, cpu=partial(body, _CPP_KERNELS),
                                  default=partial(body, _JAX_KERNELS))


@partial(jax.jit, static_argnums=3)
def _n_best(scores, n, groups, num_groups):
    return _dispatch(partial(_n_best_with, num_groups=num_groups), scores, n, groups)


@partial(jax.jit, static_argnums=3)
def _quantile(scores, p, groups, num_groups):
    return _dispatch(partial(_quantile_with, num_groups=num_groups), scores, p, groups)


@partial(jax.jit, static_argnums=3)
def _quantile_count(scores, p, groups, num_groups):
    return _dispatch(partial(_quantile_count_with, num_groups=num_groups), scores, p, groups)


@partial(jax.jit, static_argnums=(4, 5))
def _monte_carlo(scores, n, key, groups, num_groups, eps):
    return _dispatch(partial(_monte_carlo_with, num_groups=num_groups, eps=eps), scores, n, key,
                     groups)


def _any(code, parameter, key, scores, groups, num_groups: int, eps: float):
    """Any strategy with its kind as data (`KINDS.index(kind)`, may be traced): one compiled
    function serves them all, and a batch of strategies vmaps. scores [R, F], groups as above."""
    return _dispatch(partial(_any_with, num_groups=num_groups, eps=eps), code, parameter, key,
                     scores, groups)


def _n_best_with(kernels: _Kernels, scores, n, groups, num_groups):
    segments = _segments(kernels, scores.shape, groups, num_groups)
    want = jnp.minimum(n[:, None], segments.sizes)
    return kernels.keep(scores, segments, want, False).reshape(scores.shape)


def _quantile_with(kernels: _Kernels, scores, p, groups, num_groups):
    segments = _segments(kernels, scores.shape, groups, num_groups)
    want = _quantile_want(scores, p, segments)
    return kernels.keep(scores, segments, want, True).reshape(scores.shape)


def _quantile_count_with(kernels: _Kernels, scores, p, groups, num_groups):
    segments = _segments(kernels, scores.shape, groups, num_groups)
    kept = (1.0 - p[:, None]) * segments.sizes.astype(jnp.float32)
    nearest = jnp.round(kept)
    snapped = jnp.abs(kept - nearest) <= 1e-6 * jnp.maximum(nearest, 1.0)
    want = jnp.minimum(jnp.where(snapped, nearest, jnp.ceil(kept)).astype(jnp.int32),
                       segments.sizes)
    return kernels.keep(scores, segments, want, False).reshape(scores.shape)


def _monte_carlo_with(kernels: _Kernels, scores, n, key, groups, num_groups, eps):
    segments = _segments(kernels, scores.shape, groups, num_groups)
    want = jnp.minimum(n[:, None], segments.sizes)
    return kernels.monte_carlo(scores, key, segments, eps, want).reshape(scores.shape)


def _any_with(kernels: _Kernels, code, parameter, key, scores, groups, num_groups, eps):
    segments = _segments(kernels, scores.shape, groups, num_groups)
    is_quantile, is_monte_carlo = code == KINDS.index("quantile"), code == KINDS.index(
        "monte_carlo")
    count = jnp.clip(jnp.round(parameter), 0, _LARGEST_COUNT).astype(jnp.int32)
    want = jnp.where(code == KINDS.index("all"), segments.sizes,
                     jnp.where(is_quantile, _quantile_want(scores, parameter[None], segments),
                               jnp.minimum(count, segments.sizes)))
    ties = (code == KINDS.index("all")) | is_quantile
    keep = lax.cond(is_monte_carlo, lambda: kernels.monte_carlo(scores, key, segments, eps, want),
                    lambda: kernels.keep(scores.reshape(-1).astype(jnp.float32), segments, want,
                                         ties))
    return keep.reshape(scores.shape)


def _quantile_want(scores, p, segments: _Segments):
    """[R, G] how many of each map's scores are >= its p-quantile's order statistic x_ceil(h)
    (see `quantile`); p: [R]."""
    sizes = segments.sizes
    position = p[:, None] * jnp.maximum(sizes - 1, 0).astype(jnp.float32)
    nearest = jnp.round(position)
    snapped = jnp.abs(position - nearest) <= 1e-6 * jnp.maximum(nearest, 1.0)
    # Interpolating from x_floor(h) = -inf gives q = -inf: every score is kept.
    lowest = jnp.floor(position)
    is_minus_infinite = (scores == -jnp.inf).reshape(-1)
    minus_infinite = lax.cond(
        jnp.any(is_minus_infinite),
        lambda: jax.ops.segment_sum(is_minus_infinite.astype(jnp.int32), segments.ids,
                                    segments.count).reshape(sizes.shape),
        lambda: jnp.zeros(sizes.shape, jnp.int32))
    rank = jnp.where(snapped, nearest,
                     jnp.where(minus_infinite > lowest, lowest, jnp.ceil(position)))
    return jnp.where(sizes > 0, sizes - rank.astype(jnp.int32), 0)


def _noise_width(scores) -> int:
    """The width of the rows the Monte-Carlo noise is drawn for: the bucketed width of `scores`
    [R, F], so that padding (or its absence in compiled callers) never changes the draw of a
    feature."""
    return bucket(scores.shape[1])


def _perturbed_jax(scores, key, segments: _Segments, eps: float):
    """[R F] float32 Monte-Carlo keys whose top n are a roulette-wheel draw without replacement:
    Gumbel-top-k in its exponential form (the exponential race), weight x scale / E with
    E = -log(u) for u = `jax.random.uniform(key, minval=tiny)` drawn for rows of
    `_noise_width`. That orders the features as log(weight) + g orders them, with g = -log(E)
    the noise of `jax.random.gumbel` (the key is the exponential of that one, scaled), at a
    third of the logarithms. scale: per map, the power of two that brings its largest weight
    into [1, 2), so that no key overflows; a weight below about 2**-119 of its map's largest can
    count as 0 (its key below float32's smallest normal number)."""
    flat = scores.reshape(-1).astype(jnp.float32)
    eps = np.float32(eps)
    finite = jnp.isfinite(flat)
    lowest = jax.ops.segment_min(jnp.where(finite, flat, jnp.inf), segments.ids, segments.count)
    highest = jax.ops.segment_max(jnp.where(finite, flat, -jnp.inf), segments.ids,
                                  segments.count)
    weights = jnp.where(finite, flat - _per_feature(lowest, segments) + eps,
                        jnp.where(flat == jnp.inf, jnp.inf, 0.0))
    exponent = (lax.bitcast_convert_type(highest - lowest + eps, jnp.uint32) >> 23) & 0xFF
    scale = lax.bitcast_convert_type((254 - jnp.clip(exponent, 1, 253)) << 23, jnp.float32)
    rows = scores.shape[0]
    uniform = jax.random.uniform(key, (rows, _noise_width(scores)), jnp.float32,
                                 minval=np.finfo(np.float32).tiny, maxval=1.0)
    return weights * _per_feature(scale, segments) / -jnp.log(
        uniform[:, :segments.width].reshape(-1))


def _monte_carlo_jax(scores, key, segments: _Segments, eps: float, want) -> jax.Array:
    """[R F] bool: the `want` [R, G] best Monte-Carlo keys (`_perturbed_jax`) of every map."""
    return _keep_jax(_perturbed_jax(scores, key, segments, eps), segments, want, False)


def _monte_carlo_cpp(scores, key, segments: _Segments, eps: float, want) -> jax.Array:
    """`_monte_carlo_jax` by one C++ kernel that makes `_perturbed_jax`'s keys (the same weights
    and scales) one map at a time, in cache, and selects among them as `_keep_cpp` does, never
    storing them; its noise is its own: E = -log(u) with u from a counter-based generator
    (SplitMix64) seeded by the key's data (`jax.random.key_data`) at the feature's place in its
    row of `_noise_width`, and its own logarithm. XLA:CPU draws `jax.random`'s bits far below
    memory speed. Maps that keep all or none of their features draw no noise."""
    width = scores.shape[1]
    return _native.monte_carlo_keep(scores.reshape(-1), segments.ids, want.reshape(-1),
                                    segments.sizes.reshape(-1), segments.listed, _key_data(key),
                                    width, _noise_width(scores), eps)


def _key_data(key) -> jax.Array:
    """The uint32 words of a jax.random key: a typed key's data, or a raw key (as
    `jax.random.PRNGKey` gives) as it is."""
    if jax.dtypes.issubdtype(key.dtype, jax.dtypes.prng_key):
        return jax.random.key_data(key)
    return key


# -- strategies as values ---------------------------------------------------------------------------

@jax.tree_util.register_pytree_node_class
class Strategy:
    """A strategy as data, for compiled code: `code` (its kind's index in `KINDS`) and `parameter`
    (n or p, float32) are arrays, so one compiled function serves every strategy, and strategies
    stacked with `stack` vmap. Build one with `strategy(kind, parameter)` or `parse(text)`.

    `select(scores, groups, num_groups, key)` applies it; `key` is used by 'monte_carlo' only.
    """

    def __init__(self, code, parameter, eps: float = DEFAULT_EPS):
        self.code = code
        self.parameter = parameter
        self.eps = eps

    def tree_flatten(self):
        return (self.code, self.parameter), self.eps

    @classmethod
    def tree_unflatten(cls, eps, children):
        return cls(*children, eps)

    @property
    def kind(self) -> str:
        """The kind's name (of a concrete, single strategy)."""
        return KINDS[int(np.asarray(self.code))]

    def select(self, scores, groups=None, num_groups=None, key=None) -> jax.Array:
        """The mask of the shape of `scores` [..., F] (groups and num_groups as in `n_best`)."""
        if key is None:
            if not _checks.is_concrete(self.code) or np.asarray(self.code).ndim or self.kind == (
                    "monte_carlo"):
                raise ValueError("the monte_carlo strategy needs a random key")
            key = jax.random.key(0)  # drawn from only by monte_carlo
        batch = _Batch.of(scores, groups, num_groups)
        mask = _any_compiled(jnp.asarray(self.code, jnp.int32),
                             jnp.asarray(self.parameter, jnp.float32), _random_key(key),
                             batch.scores, batch.groups, batch.num_groups, self.eps)
        return batch.restore(mask)

    @property
    def label(self) -> str:
        """'all', 'n_best(n=500)', 'quantile(p=0.5)', 'monte_carlo(n=500)'."""
        kind = self.kind
        if kind == "all":
            return "all"
        value = float(np.asarray(self.parameter))
        return f"{kind}(p={value:g})" if kind == "quantile" else f"{kind}(n={value:.0f})"

    def __repr__(self) -> str:
        if np.ndim(self.code) or not _checks.is_concrete(self.code):
            return f"Strategy(code={self.code!r}, parameter={self.parameter!r})"
        return f"Strategy({self.label})"

    def __eq__(self, other) -> bool:
        if not isinstance(other, Strategy):
            return NotImplemented
        return (self.eps == other.eps
                and np.array_equal(np.asarray(self.code), np.asarray(other.code))
                and np.array_equal(np.asarray(self.parameter), np.asarray(other.parameter)))

    __hash__ = None


_any_compiled = jax.jit(_any, static_argnums=(5, 6))


def strategy(kind: str, parameter=None, eps: float = DEFAULT_EPS) -> Strategy:
    """A validated Strategy: strategy('all'), strategy('n_best', 500), strategy('quantile', 0.5),
    strategy('monte_carlo', 500)."""
    if kind not in KINDS:
        raise ValueError(f"strategy must be one of {KINDS}, got {kind!r}")
    code = np.int32(KINDS.index(kind))
    if kind == "all":
        if parameter is not None:
            raise ValueError(f"the 'all' strategy takes no parameter, got {parameter!r}")
        return Strategy(code, np.float32(0.0))
    if parameter is None:
        raise ValueError(f"the {kind!r} strategy needs its parameter "
                         f"({'p' if kind == 'quantile' else 'n'})")
    if np.ndim(parameter):
        raise ValueError(f"the parameter of one strategy is a number, got {parameter!r}; "
                         "combine strategies with stack()")
    if kind == "quantile":
        value = np.float32(_probability_parameter("p", parameter, None))
        return Strategy(code, value)
    eps = _checks.positive("eps", eps)
    value = int(np.asarray(_count_parameter("n", parameter, None)))
    return Strategy(code, np.float32(min(value, _LARGEST_COUNT)), eps)


def stack(items) -> Strategy:
    """Strategies [C] as one Strategy with arrays [C], e.g. to `jax.vmap` over configurations."""
    items = list(items)
    if not items or any(not isinstance(item, Strategy) for item in items):
        raise TypeError("stack takes a non-empty sequence of Strategy values")
    if len({item.eps for item in items}) > 1:
        raise ValueError("stacked strategies must share eps")
    return Strategy(np.array([item.code for item in items], np.int32),
                    np.array([item.parameter for item in items], np.float32), items[0].eps)


def parse(text: str) -> Strategy:
    """A Strategy from 'all', 'n_best:500', 'quantile:0.5' or 'monte_carlo:500' (command lines)."""
    kind, _, value = str(text).partition(":")
    kind = kind.strip()
    if kind not in KINDS:
        raise ValueError(f"strategy {text!r}: the kind must be one of {KINDS} "
                         "(e.g. n_best:500, quantile:0.5, monte_carlo:500, all)")
    if kind == "all":
        if value:
            raise ValueError(f"strategy {text!r}: 'all' takes no parameter")
        return strategy("all")
    if not value:
        raise ValueError(f"strategy {text!r} needs its parameter, e.g. {kind}:"
                         f"{'0.5' if kind == 'quantile' else '500'}")
    try:
        number = float(value) if kind == "quantile" else int(value)
    except ValueError:
        raise ValueError(f"strategy {text!r}: {value!r} is not "
                         f"{'a number' if kind == 'quantile' else 'an integer'}") from None
    return strategy(kind, number)


# -- segments -------------------------------------------------------------------------------------

class _Segments(NamedTuple):
    """Row x map as one segment id per feature. ids: [R F] int32; count: R x G segments (static);
    sizes: [R, G] int32 features of every segment; width: F (static); listed: bool scalar, the
    segments are listed one after the other (ids never decrease, as a route lists its maps)."""

    ids: jax.Array
    count: int
    sizes: jax.Array
    width: int
    listed: jax.Array


def _segments(kernels: _Kernels, shape, groups, num_groups: int) -> _Segments:
    rows, width = shape
    row = jnp.arange(rows, dtype=jnp.int32)[:, None]
    if groups is None:
        ids = jnp.broadcast_to(row, shape).reshape(-1)
        return _Segments(ids, rows, jnp.full((rows, 1), width, jnp.int32), width, jnp.bool_(True))
    # One row's ids are its groups (no pass to add row x G).
    ids = groups.reshape(-1) if rows == 1 else (row * num_groups + groups).reshape(-1)
    if groups.ndim == 1:
        # Every row's ids are its groups plus row x G: listed exactly where the groups are sorted.
        sizes, listed = kernels.sizes(groups, num_groups)
        sizes = jnp.broadcast_to(sizes, (rows, num_groups))
    else:
        sizes, listed = kernels.sizes(ids, rows * num_groups)
        sizes = sizes.reshape(rows, num_groups)
    return _Segments(ids, rows * num_groups, sizes, width, listed)


def _sizes_jax(ids: jax.Array, count: int):
    """(features of every segment [count] int32, whether the ids [N] never decrease)."""
    listed = jnp.all(ids[1:] >= ids[:-1])

    def searched():  # binary search, where the segments are listed in order
        bounds = jnp.searchsorted(ids, jnp.arange(count + 1, dtype=ids.dtype))
        return jnp.diff(bounds).astype(jnp.int32)

    def counted():
        return jax.ops.segment_sum(jnp.ones(ids.shape, jnp.int32), ids, count)

    return lax.cond(listed, searched, counted), listed


def _per_feature(values: jax.Array, segments: _Segments) -> jax.Array:
    """[R, G] (or [R G]) per-segment values -> [R F] per feature."""
    return values.reshape(-1)[segments.ids]


# -- the radix select ---------------------------------------------------------------------------

def _keys(values: jax.Array) -> jax.Array:
    """Unsigned keys [R F] ordered as `values` (NaN lowest, -0.0 equal to 0.0)."""
    values = values.reshape(-1)
    if jnp.issubdtype(values.dtype, jnp.bool_):
        values = values.astype(jnp.int32)
    if jnp.issubdtype(values.dtype, jnp.integer):
        if jnp.issubdtype(values.dtype, jnp.unsignedinteger):
            return values.astype(jnp.uint64 if values.dtype.itemsize == 8 else jnp.uint32)
        wide = values.dtype.itemsize == 8
        signed, unsigned = (jnp.int64, jnp.uint64) if wide else (jnp.int32, jnp.uint32)
        sign = jnp.array(1 << (63 if wide else 31), unsigned)
        return lax.bitcast_convert_type(values.astype(signed), unsigned) ^ sign
    wide = values.dtype.itemsize == 8
    floats, unsigned = (jnp.float64, jnp.uint64) if wide else (jnp.float32, jnp.uint32)
    values = values.astype(floats)
    values = jnp.where(values == 0, jnp.zeros((), floats), values)
    bits = lax.bitcast_convert_type(values, unsigned)
    top = jnp.array(1 << (63 if wide else 31), unsigned)
    keys = jnp.where((bits & top) != 0, ~bits, bits | top)
    return jnp.where(jnp.isnan(values), jnp.zeros((), unsigned), keys)


def _digit_bits(elements: int, segments: int) -> int:
    """Bits per radix digit (a divisor of 32): 8 where the histograms [segments, 256] stay about
    the size of the data, else 4 (many tiny segments)."""
    return 8 if segments * 256 <= 4 * max(elements, 1) else 4


def _threshold(keys, segments: _Segments, active, want, key_bits: int | None = None):
    """Per segment the want-th largest key among its `active` features (radix select, top digit
    first, one pass of a loop per digit), to the precision needed: the loop stops once every
    segment needs either all or none of its active keys that share the digits found so far.

    Returns (threshold [S], remaining [S], equal [S], low): the keys' bits from `low` up are
    fixed, and among the active features whose key agrees with `threshold` on them (`equal` of
    them), `remaining` are needed to make `want` (all of them or none where low > 0). want [R, G]
    must not exceed the active features of its segment; want 0 gives remaining 0. key_bits: the
    keys are below 2**key_bits (default: all bits of their type)."""
    total_bits = keys.dtype.itemsize * 8
    digit = _digit_bits(keys.shape[0], segments.count)
    key_bits = total_bits if key_bits is None else key_bits
    passes = -(-key_bits // digit)
    radix = 1 << digit
    outside = segments.count * radix
    ones = jnp.asarray(np.iinfo(keys.dtype).max, keys.dtype)

    def one_digit(carry):
        index, prefix, remaining, _, _ = carry
        low = (passes - 1 - index) * digit
        high = low + digit
        # Only keys whose bits above this digit equal the prefix found so far take part.
        settled = jnp.where(high >= total_bits, jnp.zeros((), keys.dtype),
                            ones << jnp.minimum(high, total_bits - 1).astype(keys.dtype))
        match = active & ((keys & settled) == (prefix[segments.ids] & settled))
        digits = ((keys >> low.astype(keys.dtype)) & (radix - 1)).astype(jnp.int32)
        bins = jnp.where(match, segments.ids * radix + digits, outside)
        histogram = jnp.zeros(outside, jnp.int32).at[bins].add(1, mode="drop")
        chosen, above, equal = _choose_digit(histogram.reshape(segments.count, radix),
                                             remaining, digit)
        prefix = prefix | (chosen.astype(keys.dtype) << low.astype(keys.dtype))
        remaining = remaining - above
        settled = jnp.all((equal == remaining) | (remaining == 0))
        return index + 1, prefix, remaining, equal, settled

    start = (jnp.int32(0), jnp.zeros(segments.count, keys.dtype),
             want.reshape(-1).astype(jnp.int32), jnp.zeros(segments.count, jnp.int32),
             jnp.bool_(False))
    done, prefix, remaining, equal, _ = lax.while_loop(
        lambda carry: (carry[0] < passes) & ~carry[4], one_digit, start)
    return prefix, remaining, equal, (passes - done) * digit


def _choose_digit(histogram, remaining, width: int):
    """The largest digit d of every row of `histogram` [S, 2**width] with at least `remaining`
    counts at digits >= d; returns (d, counts above d, counts at d). Two levels of sqrt(radix)
    bins: a cumulative sum over all 2**width bins costs far more than the histogram itself."""
    low = width // 2
    blocks = histogram.reshape(len(histogram), 1 << (width - low), 1 << low)
    block, block_above, _ = _choose_bin(blocks.sum(axis=2), remaining)
    inside = jnp.take_along_axis(blocks, block[:, None, None], axis=1)[:, 0]
    digit, digit_above, equal = _choose_bin(inside, remaining - block_above)
    return (block << low) + digit, block_above + digit_above, equal


def _choose_bin(counts, remaining):
    at_least = jnp.cumsum(counts[:, ::-1], axis=1)[:, ::-1]
    chosen = jnp.sum(at_least >= remaining[:, None], axis=1, dtype=jnp.int32) - 1
    equal = jnp.take_along_axis(counts, chosen[:, None], axis=1)[:, 0]
    above = jnp.take_along_axis(at_least, chosen[:, None], axis=1)[:, 0] - equal
    return chosen, above, equal


def _keep_jax(values, segments: _Segments, want, ties) -> jax.Array:
    """[R F] bool: the `want` [R, G] largest `values` [R, F] (ordered by `_keys`) of every
    segment; values equal to a segment's threshold are all kept where `ties` (a bool, may be
    traced), else the lower indices first. By the radix select of this module."""
    return _keep_radix(_keys(values), segments, want, ties)


def _keep_cpp(values, segments: _Segments, want, ties) -> jax.Array:
    """`_keep_jax` by the C++ kernel, which does the same per segment, in cache, one bit at a
    time. It takes float32 values (it orders them itself: no array of keys) or 32-bit keys;
    64-bit values go to the radix select."""
    values = values.reshape(-1)
    keys = values if values.dtype == jnp.float32 else _keys(values)
    if keys.dtype not in (jnp.float32, jnp.uint32):
        return _keep_radix(_keys(values), segments, want, ties)
    return _native.keep(keys, segments.ids, want.reshape(-1), segments.sizes.reshape(-1),
                        segments.listed, ties)


def _keep_radix(keys, segments: _Segments, want, ties) -> jax.Array:
    """`_keep_jax` of the keys [R F] of the values."""
    threshold, remaining, equal, low = _threshold(keys, segments, jnp.ones(keys.shape, bool), want)
    above, at_threshold = _compared(keys, threshold, low, segments)
    needed = _per_feature(remaining, segments)
    tie = at_threshold & (needed > 0)

    def lower_indices_first():
        # Among the ties of a segment, the `remaining` smallest positions in the row.
        position = jnp.arange(keys.shape[0], dtype=jnp.int32) % segments.width
        index_bits = max(int(segments.width - 1).bit_length(), 1)
        index_keys = (segments.width - 1 - position).astype(jnp.uint32)
        cut, cut_remaining, _, cut_low = _threshold(index_keys, segments, tie, remaining,
                                                    index_bits)
        later, at_cut = _compared(index_keys, cut, cut_low, segments)
        return tie & (later | (at_cut & (_per_feature(cut_remaining, segments) > 0)))

    def lower_indices_first_contiguous():
        # Maps stored feature after feature (as routes are): a tie's rank is the number of ties
        # before it in its map, a prefix count.
        before = jnp.cumsum(tie, dtype=jnp.int32) - tie
        index = jnp.arange(keys.shape[0], dtype=jnp.int32)
        first = jnp.concatenate([jnp.ones(1, bool), segments.ids[1:] != segments.ids[:-1]])
        start = lax.cummax(jnp.where(first, index, 0))
        return tie & (before - before[start] < needed)

    partial = jnp.any((equal > remaining) & (remaining > 0)) & ~jnp.asarray(ties)
    broken = lax.cond(partial, lambda: lax.cond(segments.listed, lower_indices_first_contiguous,
                                                lower_indices_first), lambda: tie)
    # With every bit fixed (low 0), ties keeps all keys equal to the threshold; a threshold fixed
    # to fewer bits needs all of its keys or none (`tie`).
    return above | jnp.where(jnp.asarray(ties) & (low == 0), at_threshold, broken)


def _compared(keys, threshold, low, segments: _Segments):
    """(above, at) [R F]: keys above their segment's threshold, and equal to it, on the bits from
    `low` up."""
    shift = low.astype(keys.dtype)
    truncated, per_feature = keys >> shift, _per_feature(threshold, segments) >> shift
    return truncated > per_feature, truncated == per_feature


# The two kinds of kernels (`_dispatch` picks one per call).
_JAX_KERNELS = _Kernels(_sizes_jax, _monte_carlo_jax, _keep_jax)
_CPP_KERNELS = _Kernels(_native.segment_sizes, _monte_carlo_cpp, _keep_cpp)


# -- validation ---------------------------------------------------------------------------------

class _Batch(NamedTuple):
    """Scores as rows [R, F'] for the kernels, with their groups [F'] or [R, F'] (None: one map per
    row) and static num_groups. Concrete inputs are checked and padded to shape buckets (padding
    features in a map of their own) so that calls of similar size share one compilation; traced
    ones are checked for their shapes (`tempjax._checks` serves both)."""

    scores: jax.Array
    groups: jax.Array | None
    num_groups: int
    shape: tuple

    @property
    def leading(self) -> tuple:
        return self.shape[:-1]

    def restore(self, mask: jax.Array) -> jax.Array:
        if tuple(mask.shape) == (int(np.prod(self.leading, dtype=np.int64)), self.shape[-1]):
            return mask.reshape(self.shape)
        return _unpadded(mask, self.shape)

    @classmethod
    def of(cls, scores, groups, num_groups) -> "_Batch":
        array = _checks.features_last("scores", scores)
        shape = tuple(array.shape)
        width = shape[-1]
        # Explicit: a reshape to (-1, 0) of no scores is ambiguous.
        rows_shape = (int(np.prod(shape[:-1], dtype=np.int64)), width)
        # Inside compiled code the largest id is unknown: every feature could be its own map.
        group_array, count = _checks.group_ids(groups, shape, num_groups, batched=True,
                                               of="scores", traced_count=width)
        if not _checks.is_concrete(array, group_array):
            rows = jnp.asarray(array).reshape(rows_shape)
            if group_array is not None:
                group_array = jnp.asarray(group_array)
                if group_array.ndim > 1:
                    group_array = group_array.reshape(rows_shape)
            return cls(rows, group_array, count, shape)
        _checks.check_not_nan("scores", array, "; a score must be a number (-inf is allowed: "
                                               "the lowest score)")
        rows = array.reshape(rows_shape)
        padded = bucket(width)
        if group_array is None and padded == width:
            return cls(_sharding.place_features(rows, axis=-1), None, 1, shape)
        # One more map for the padding features; the map count is bucketed too.
        total = bucket(count + 1)
        if group_array is None:
            group_array = np.zeros(width, np.int32)
        # One copy of each into the buffers the device adopts, already of the dtype it holds.
        dtype = jax.dtypes.canonicalize_dtype(rows.dtype)
        padded_rows = aligned_empty((len(rows), padded), dtype)
        padded_rows[:, :width] = rows
        # Distinct scores in the padding map: ties there would cost a pass breaking them by index.
        padded_rows[:, width:] = np.arange(padded - width).astype(dtype)
        if group_array.ndim > 1:
            group_array = group_array.reshape(rows_shape)
        padded_groups = aligned_empty(group_array.shape[:-1] + (padded,), np.int32)
        padded_groups[..., :width] = group_array
        padded_groups[..., width:] = total - 1
        return cls(_sharding.place_features(padded_rows, axis=-1),
                   _sharding.place_features(padded_groups, axis=-1), total, shape)


@partial(jax.jit, static_argnums=1)
def _unpadded(mask, shape):
    """The mask [R, F'] of padded rows as the mask of the scores of `shape` [..., F]."""
    return mask[:, : shape[-1]].reshape(shape)


def _count_parameter(name: str, value, leading) -> jax.Array:
    if _checks.is_concrete(value):
        array = np.asarray(value)
        if array.dtype == np.bool_ or not (np.issubdtype(array.dtype, np.integer) or (
                np.issubdtype(array.dtype, np.floating) and np.all(array == np.round(array)))):
            raise TypeError(f"{name} must be an integer (or integers), got {value!r}")
        if (array < 0).any():
            flat = int(np.flatnonzero(array < 0)[0])
            where = f"[{flat}]" if array.ndim else ""
            raise ValueError(f"{name}{where} must be >= 0, got {array.reshape(-1)[flat].item()!r}")
        return _broadcast_parameter(name, np.asarray(np.minimum(array, np.iinfo(np.int32).max),
                                                     np.int32), leading)
    return _broadcast_parameter(name, jnp.asarray(value).astype(jnp.int32), leading)


def _probability_parameter(name: str, value, leading) -> jax.Array:
    if _checks.is_concrete(value):
        if isinstance(value, numbers.Real):
            value = _checks.probability(name, value)
        array = _checks.as_numeric(name, value).astype(np.float64)
        bad = ~((array >= 0.0) & (array <= 1.0))
        if bad.any():
            flat = int(np.flatnonzero(bad)[0])
            where = f"[{flat}]" if array.ndim else ""
            raise ValueError(f"{name}{where} must be in [0, 1], got "
                             f"{array.reshape(-1)[flat].item()!r}")
        return _broadcast_parameter(name, array.astype(np.float32), leading)
    return _broadcast_parameter(name, jnp.asarray(value).astype(jnp.float32), leading)


def _broadcast_parameter(name: str, value, leading):
    """`value` broadcast to the leading shape: numpy where concrete (no device round trips before
    the kernel's call), else traced."""
    if leading is None:
        return value
    try:
        return (np if isinstance(value, np.ndarray) else jnp).broadcast_to(value, leading)
    except ValueError:
        raise ValueError(f"{name} must be a scalar or of the leading shape {tuple(leading)} of "
                         f"the scores, got shape {value.shape}") from None


def _random_key(key):
    if _checks.is_concrete(key) and not isinstance(key, jax.Array):
        raise TypeError(f"key must be a jax.random key (jax.random.key(seed)), got {key!r}")
    return key
