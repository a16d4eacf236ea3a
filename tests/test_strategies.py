"""Selection strategies: per-map semantics against plain re-statements, Monte-Carlo statistics,
batching, compilation, bad input."""
import itertools
import math
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import tempjax as tj
from helpers import compiled_functions
from tempjax import _native

S = tj.strategies

# The Monte-Carlo draw is a contract of distribution for each kind of kernels: both are tested
# here, in this process, by calling the kernel body with the kernels of one kind.
KERNELS = {"jax": S._JAX_KERNELS, "cpp": S._CPP_KERNELS}


def monte_carlo_by(kind, scores, n, key, groups=None, num_groups=None, eps=S.DEFAULT_EPS):
    """S.monte_carlo with the kernels of `kind` ('jax': pure JAX, 'cpp': the C++ kernels)."""
    if kind == "cpp" and not _native.available():
        pytest.skip("the C++ kernels are not loaded (not built, or TEMPJAX_NATIVE=0)")
    batch = S._Batch.of(scores, groups, num_groups)
    n = S._count_parameter("n", n, batch.leading).reshape(-1)
    body = partial(S._monte_carlo_with, KERNELS[kind], num_groups=batch.num_groups, eps=eps)
    return np.asarray(batch.restore(jax.jit(body)(batch.scores, n, key, batch.groups)))


# -- plain re-statements --------------------------------------------------------------------

def reference_n_best(scores, n, groups):
    keep = np.zeros(len(scores), bool)
    for group in np.unique(groups):
        members = np.flatnonzero(groups == group)
        ranked = sorted(members, key=lambda i: (-scores[i], i))
        keep[ranked[:n]] = True
    return keep


def reference_quantile(scores, p, groups):
    """score >= q with q the linear p-quantile in exact arithmetic (from -inf: -inf)."""
    keep = np.zeros(len(scores), bool)
    for group in np.unique(groups):
        members = groups == group
        ascending = sorted(scores[members])
        position = p * (len(ascending) - 1)
        low, high = math.floor(position), math.ceil(position)
        if low == high or ascending[low] == -math.inf:
            q = ascending[low]
        else:
            q = ascending[low] + (position - low) * (ascending[high] - ascending[low])
        keep[members] = scores[members] >= q
    return keep


@st.composite
def maps(draw, max_features=40, max_maps=6):
    """(scores [F] float32 with many ties and some -inf, groups [F], num_groups >= max + 1)."""
    size = draw(st.integers(1, max_features))
    num_groups = draw(st.integers(1, max_maps))
    groups = np.array(draw(st.lists(st.integers(0, num_groups - 1), min_size=size,
                                    max_size=size)))
    # Subnormal floats are excluded: XLA flushes them to 0 on the CPU (documented).
    values = st.one_of(st.integers(-3, 3).map(float),
                       st.floats(-1e3, 1e3, width=32, allow_subnormal=False),
                       st.just(-math.inf), st.just(0.0), st.just(-0.0))
    scores = np.array(draw(st.lists(values, min_size=size, max_size=size)), np.float32)
    return scores, groups, num_groups + draw(st.integers(0, 2))


@settings(max_examples=100, deadline=None)
@given(maps(), st.integers(0, 12))
def test_n_best_is_the_per_map_top_n_with_ties_to_the_lower_index(case, n):
    scores, groups, num_groups = case
    keep = np.asarray(S.n_best(scores, n, groups, num_groups))
    np.testing.assert_array_equal(keep, reference_n_best(scores, n, groups))
    # The same maps listed map after map (sorted groups, some ids unused): the layout of a route.
    order = np.argsort(groups, kind="stable")
    listed = np.asarray(S.n_best(scores[order], n, groups[order], num_groups))
    np.testing.assert_array_equal(listed, reference_n_best(scores[order], n, groups[order]))


@settings(max_examples=100, deadline=None)
@given(maps(), st.integers(0, 64))
def test_quantile_keeps_the_scores_at_or_above_the_maps_p_quantile(case, sixty_fourths):
    scores, groups, num_groups = case
    p = sixty_fourths / 64  # exact in binary: no rounding question in p (s - 1)
    keep = np.asarray(S.quantile(scores, p, groups, num_groups))
    np.testing.assert_array_equal(keep, reference_quantile(scores, p, groups))
    if np.isfinite(scores).all():
        for group in np.unique(groups):
            members = groups == group
            threshold = np.quantile(scores[members].astype(np.float64), p)
            np.testing.assert_array_equal(keep[members], scores[members] >= threshold)


def test_quantile_uses_exact_arithmetic_for_decimal_p():
    # 0.7 x 10 is 7.000000000000001 in float64: exactly, the 0.7-quantile of 0..10 is 7.
    scores = np.arange(11, dtype=np.float32)
    np.testing.assert_array_equal(np.asarray(S.quantile(scores, 0.7)), scores >= 7)
    np.testing.assert_array_equal(np.asarray(S.quantile(scores, 0.75)), scores >= 7.5)


def test_quantile_edges():
    scores = np.array([3.0, 1.0, 2.0, 2.0, 5.0], np.float32)
    assert np.asarray(S.quantile(scores, 0.0)).all()
    np.testing.assert_array_equal(np.asarray(S.quantile(scores, 1.0)), scores == 5.0)
    np.testing.assert_array_equal(np.asarray(S.quantile(scores, 0.5)), scores >= 2.0)
    constant = np.full(6, 4.0, np.float32)
    assert np.asarray(S.quantile(constant, 0.75)).all()  # ties are kept


def test_n_best_on_tiny_empty_and_constant_maps():
    groups = np.array([3, 0, 0, 3, 3, 3, 0])
    constant = np.ones(7, np.float32)
    # Map 0 has 3 features, map 3 has 4, maps 1, 2 and 4 are empty.
    keep = np.asarray(S.n_best(constant, 2, groups, num_groups=5))
    np.testing.assert_array_equal(keep, [True, True, True, True, False, False, False])
    assert np.asarray(S.n_best(constant, 10, groups)).all()
    assert not np.asarray(S.n_best(constant, 0, groups)).any()
    minus_infinity = np.full(7, -np.inf, np.float32)
    np.testing.assert_array_equal(np.asarray(S.n_best(minus_infinity, 1, groups)),
                                  [True, True, False, False, False, False, False])
    single = np.asarray(S.n_best(np.array([2.0], np.float32), 3))
    np.testing.assert_array_equal(single, [True])


def test_many_maps_and_features_against_the_reference():
    rng = np.random.default_rng(0)
    groups = rng.integers(0, 40, 3000)
    continuous = rng.normal(size=3000).astype(np.float32)
    tied = rng.integers(0, 5, 3000).astype(np.float32)
    for scores in (continuous, tied, -tied):
        for n in (1, 17, 60):
            np.testing.assert_array_equal(np.asarray(S.n_best(scores, n, groups)),
                                          reference_n_best(scores, n, groups))
    # Maps stored feature after feature (the layout of a route): ties by a prefix count.
    contiguous = np.sort(groups)
    for scores in (tied, continuous, np.zeros(3000, np.float32)):
        for n in (1, 17, 200):
            np.testing.assert_array_equal(np.asarray(S.n_best(scores, n, contiguous)),
                                          reference_n_best(scores, n, contiguous))
            rows = np.stack([scores, scores[::-1]])
            np.testing.assert_array_equal(np.asarray(S.n_best(rows, n, contiguous))[1],
                                          reference_n_best(scores[::-1], n, contiguous))
    # One feature per map: the histograms shrink to few bins per digit.
    own = np.arange(300)
    assert np.asarray(S.n_best(continuous[:300], 1, own)).all()
    np.testing.assert_array_equal(np.asarray(S.quantile(continuous[:300], 0.5, own)),
                                  np.ones(300, bool))


def test_integer_and_boolean_scores():
    scores = np.array([5, -7, 5, 2**31 - 1, -2**31, 0])
    groups = np.array([0, 0, 0, 1, 1, 1])
    np.testing.assert_array_equal(np.asarray(S.n_best(scores, 2, groups)),
                                  reference_n_best(scores, 2, groups))
    flags = np.array([False, True, False, True])
    np.testing.assert_array_equal(np.asarray(S.n_best(flags, 1)), [False, True, False, False])


def test_batches_are_independent_with_a_parameter_per_batch():
    rng = np.random.default_rng(1)
    scores = rng.integers(0, 4, (3, 2, 30)).astype(np.float32)
    groups = rng.integers(0, 4, 30)
    n = np.array([[0, 3], [5, 1], [2, 30]])
    keep = np.asarray(S.n_best(scores, n, groups))
    for index in np.ndindex(3, 2):
        np.testing.assert_array_equal(keep[index],
                                      reference_n_best(scores[index], n[index], groups))
    per_row_groups = rng.integers(0, 3, (3, 2, 30))
    keep = np.asarray(S.quantile(scores, 0.5, per_row_groups))
    for index in np.ndindex(3, 2):
        np.testing.assert_array_equal(keep[index], reference_quantile(
            scores[index], 0.5, per_row_groups[index]))
    assert np.asarray(S.all(scores, groups)).all()


# -- Monte-Carlo ----------------------------------------------------------------------------------

def test_monte_carlo_draws_exactly_n_distinct_features_per_map_deterministically():
    rng = np.random.default_rng(2)
    scores = rng.normal(size=200).astype(np.float32)
    groups = rng.integers(0, 7, 200)
    sizes = np.bincount(groups, minlength=7)
    for seed in range(5):
        key = jax.random.key(seed)
        keep = np.asarray(S.monte_carlo(scores, 20, key, groups))
        np.testing.assert_array_equal(np.bincount(groups[keep], minlength=7),
                                      np.minimum(sizes, 20))
        np.testing.assert_array_equal(keep, np.asarray(S.monte_carlo(scores, 20, key, groups)))
    first = np.asarray(S.monte_carlo(scores, 20, jax.random.key(0), groups))
    second = np.asarray(S.monte_carlo(scores, 20, jax.random.key(1), groups))
    assert (first != second).any()
    assert np.asarray(S.monte_carlo(scores, 500, jax.random.key(0), groups)).all()
    assert not np.asarray(S.monte_carlo(scores, 0, jax.random.key(0), groups)).any()


def test_monte_carlo_single_draws_follow_the_roulette_wheel():
    """n = 1: feature i of a map is drawn with probability (s_i - min + eps) / sum over the map."""
    scores = np.array([1.0, 2.0, 3.0, 6.0, 0.0, 0.0, 5.0, -np.inf, 4.0], np.float32)
    groups = np.array([0, 0, 0, 0, 1, 1, 1, 1, 2])
    keys = jax.random.split(jax.random.key(42), 20_000)
    draws = jax.jit(jax.vmap(lambda key: S.monte_carlo(scores, 1, key, groups, 3)))(keys)
    frequency = np.asarray(draws).mean(axis=0)
    eps = S.DEFAULT_EPS
    weights = np.array([eps, 1 + eps, 2 + eps, 5 + eps, eps, eps, 5 + eps, 0.0, eps])
    expected = weights / np.bincount(groups, weights=weights)[groups]
    np.testing.assert_allclose(frequency, expected, atol=0.015)
    np.testing.assert_array_equal(np.asarray(draws).sum(axis=1), 3)  # one per map, every key


def inclusion_probabilities(weights, n):
    """P(feature i is among n drawn one after the other without replacement, each with
    probability proportional to its weight among those left): every ordered draw enumerated."""
    probabilities = np.zeros(len(weights))
    for order in itertools.permutations(range(len(weights)), n):
        probability, left = 1.0, float(np.sum(weights))
        for i in order:
            probability *= weights[i] / left
            left -= weights[i]
        probabilities[list(order)] += probability
    return probabilities


@pytest.mark.parametrize("kind", ["jax", "cpp"])
@pytest.mark.parametrize("layout", ["rows", "shuffled groups"])
@pytest.mark.parametrize("n", [2, 3])
def test_monte_carlo_inclusion_follows_successive_sampling(kind, layout, n):
    """Over 4000 draws (one per row of one call), every feature's selection frequency is its
    inclusion probability under successive sampling without replacement proportional to
    score - min + eps, within 4.5 binomial standard deviations."""
    draws, eps = 4000, 0.7
    scores = np.array([0.0, 0.5, 1.3, 2.0, 3.1, 4.4], np.float32)
    weights = scores.astype(np.float64) - scores.min() + eps
    expected = inclusion_probabilities(weights, n)
    np.testing.assert_allclose(expected.sum(), n)
    if layout == "rows":  # one map per row
        keep = monte_carlo_by(kind, np.tile(scores, (draws, 1)), n, jax.random.key(11), eps=eps)
        chosen = keep
    else:  # two maps in every row, their features interleaved (the maps are not listed)
        order = np.array([0, 6, 1, 7, 2, 8, 3, 9, 4, 10, 5, 11])
        row = np.concatenate([scores, scores[::-1] + np.float32(5.0)])[order]
        groups = np.array([0] * 6 + [1] * 6)[order]
        keep = monte_carlo_by(kind, np.tile(row, (draws, 1)), n, jax.random.key(12), groups,
                              eps=eps)
        np.testing.assert_array_equal(keep[:, groups == 1].sum(axis=1), n)
        position = np.argsort(order)  # where feature i of the concatenation is in a row
        chosen = keep[:, position[:6]]  # map 0 in the order of `scores`
        np.testing.assert_allclose(
            keep[:, position[6:]].mean(axis=0), inclusion_probabilities(weights[::-1], n),
            atol=4.5 * np.sqrt(0.25 / draws))
    np.testing.assert_array_equal(chosen.sum(axis=1), n)
    frequency = chosen.mean(axis=0)
    sigma = np.sqrt(expected * (1 - expected) / draws)
    assert np.all(np.abs(frequency - expected) <= 4.5 * sigma), (frequency, expected, sigma)


@pytest.mark.parametrize("kind", ["jax", "cpp"])
def test_monte_carlo_is_deterministic_for_a_key_and_differs_between_keys(kind):
    rng = np.random.default_rng(6)
    scores = rng.normal(size=(3, 500)).astype(np.float32)
    groups = rng.integers(0, 9, 500)
    draws = [monte_carlo_by(kind, scores, 10, key, groups)
             for key in (jax.random.key(1), jax.random.key(1), jax.random.PRNGKey(1),
                         jax.random.key(2), jax.random.fold_in(jax.random.key(1), 1))]
    np.testing.assert_array_equal(draws[0], draws[1])
    np.testing.assert_array_equal(draws[0], draws[2])  # the same key as a raw key
    for other in draws[3:]:
        assert (draws[0] != other).any()
    # The noise is drawn for rows of the bucketed width (512): features added within it (or
    # the padding up to it) change no feature's draw.
    wide = np.concatenate([scores, np.full((3, 10), -np.inf, np.float32)], axis=1)
    wide_groups = np.concatenate([groups, np.full(10, 9)])
    padded = monte_carlo_by(kind, wide, 10, jax.random.key(1), wide_groups)
    np.testing.assert_array_equal(padded[:, :500], draws[0])


MIX_GAMMA = np.uint64(0x9E3779B97F4A7C15)


def mix64(z):
    z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
    z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
    return z ^ (z >> np.uint64(31))


def cpp_uniforms(key, noise_width, width):
    """The C++ kernels' uniforms of one row, as kernels.cc documents them: SplitMix64 seeded
    by the key's words, element c is (2k + 1) / 2**24, k the top 23 bits of output c + 1."""
    words = np.asarray(jax.random.key_data(key)).astype(np.uint64).reshape(-1)
    seed = np.uint64(0)
    with np.errstate(over="ignore"):
        for i in range(0, len(words), 2):
            chunk = words[i] << np.uint64(32) | words[i + 1] if i + 1 < len(words) else words[i]
            seed = mix64((seed ^ chunk) + MIX_GAMMA)
        counters = np.arange(width, dtype=np.uint64)
        bits = mix64(seed + (counters + np.uint64(1)) * MIX_GAMMA)
    assert noise_width >= width
    return ((bits >> np.uint64(40)) | np.uint64(1)).astype(np.float64) * 2.0 ** -24


@pytest.mark.parametrize("kind", ["jax", "cpp"])
def test_monte_carlo_is_gumbel_top_k_of_its_noise(kind):
    """Every map's draw is its n best log(weight) + g, with g = -log(-log(u)) the Gumbel noise
    of the kernels' uniforms u (jax.random.uniform's for the pure-JAX kernels, the C++ kernels'
    own generator for those; recomputed here in float64), wherever float32 can tell the n-th
    of those keys from the next: also for weights spanning the whole float32 range."""
    rng = np.random.default_rng(8)
    features, size, n = 100_000, 200, 20
    groups = np.arange(features) // size
    scores = rng.normal(size=features).astype(np.float32)
    scores[groups == 3] = rng.uniform(-1.5e38, 1.5e38, size).astype(np.float32)
    key = jax.random.key(4)
    keep = monte_carlo_by(kind, scores, n, key, groups)
    # The noise of the features of a row: its first F of the row's bucketed width.
    noise_width = tj._time.bucket(features)
    if kind == "jax":
        uniform = np.asarray(jax.random.uniform(key, (1, noise_width), jnp.float32,
                                                minval=np.finfo(np.float32).tiny, maxval=1.0))
        uniform = uniform[0, :features].astype(np.float64)
    else:
        uniform = cpp_uniforms(key, noise_width, features)
    gumbel = -np.log(-np.log(uniform))
    ambiguous = 0
    for group in range(features // size):
        members = np.flatnonzero(groups == group)
        lowest = scores[members].min()
        weights = (scores[members] - lowest) + np.float32(S.DEFAULT_EPS)
        keys = np.log(weights.astype(np.float64)) + gumbel[members]
        order = np.argsort(-keys)
        if keys[order[n - 1]] - keys[order[n]] < 1e-5:
            ambiguous += 1
            continue
        np.testing.assert_array_equal(np.flatnonzero(keep[members]), np.sort(order[:n]),
                                      err_msg=f"map {group}")
    assert ambiguous <= 5


def test_monte_carlo_takes_minus_infinity_only_when_nothing_else_is_left():
    scores = np.array([-np.inf, 1.0, -np.inf, 2.0], np.float32)
    keep = np.asarray(S.monte_carlo(scores, 2, jax.random.key(3)))
    np.testing.assert_array_equal(keep, [False, True, False, True])
    keep = np.asarray(S.monte_carlo(scores, 3, jax.random.key(3)))
    assert keep[[1, 3]].all() and keep.sum() == 3


# -- compiled use, Strategy values, bad input ---------------------------------------------------

def test_jit_with_traced_parameters_compiles_once():
    rng = np.random.default_rng(4)
    scores = jnp.asarray(rng.normal(size=64).astype(np.float32))
    groups = jnp.asarray(rng.integers(0, 5, 64), jnp.int32)
    select = jax.jit(lambda s, n, g: S.n_best(s, n, g, num_groups=5))
    select(scores, 3, groups)
    with compiled_functions() as compiled:
        for n in (1, 4, 9):
            np.testing.assert_array_equal(np.asarray(select(scores, n, groups)),
                                          reference_n_best(np.asarray(scores), n,
                                                           np.asarray(groups)))
    assert compiled == []
    # Traced groups without num_groups: every feature may be its own map; still exact.
    loose = jax.jit(lambda s, g: S.quantile(s, 0.5, g))
    np.testing.assert_array_equal(np.asarray(loose(scores, groups)), reference_quantile(
        np.asarray(scores), 0.5, np.asarray(groups)))


def test_strategy_values_are_the_strategies_and_share_one_compilation():
    rng = np.random.default_rng(5)
    scores = jnp.asarray(rng.integers(0, 4, 50).astype(np.float32))  # many ties
    groups = jnp.asarray(np.arange(50) % 4, jnp.int32)
    key = jax.random.key(3)
    specs = {"all": S.all(scores, groups, 4), "n_best:3": S.n_best(scores, 3, groups, 4),
             "quantile:0.25": S.quantile(scores, 0.25, groups, 4),
             "monte_carlo:5": S.monte_carlo(scores, 5, key, groups, 4)}
    run = jax.jit(lambda strategy, s: strategy.select(s, groups, 4, key))
    run(S.strategy("n_best", 2), scores)
    with compiled_functions() as compiled:
        for spec, expected in specs.items():
            np.testing.assert_array_equal(np.asarray(run(S.parse(spec), scores)),
                                          np.asarray(expected))
    assert compiled == []  # every kind and parameter: the one compiled function
    batch = S.stack([S.parse(spec) for spec in specs])
    masks = jax.vmap(lambda strategy: strategy.select(scores, groups, 4, key))(batch)
    for mask, expected in zip(np.asarray(masks), specs.values()):
        np.testing.assert_array_equal(mask, np.asarray(expected))
    assert S.parse("n_best:500") == S.strategy("n_best", 500)
    assert S.parse("quantile:0.25").label == "quantile(p=0.25)"
    assert S.parse("monte_carlo:7").label == "monte_carlo(n=7)"
    assert np.asarray(S.parse("all").select(scores)).all()
    with pytest.raises(ValueError, match="random key"):
        S.strategy("monte_carlo", 3).select(scores)


@pytest.mark.parametrize("text, message", [
    ("best:3", "must be one of"), ("n_best", "needs its parameter"), ("n_best:x", "not an integer"),
    ("quantile:1.5", r"in \[0, 1\]"), ("n_best:-2", ">= 0"), ("all:3", "no parameter")])
def test_bad_strategy_specs(text, message):
    with pytest.raises(ValueError, match=message):
        S.parse(text)


def test_bad_input_is_a_clear_error():
    scores = np.array([0.5, np.nan, 1.0], np.float32)
    with pytest.raises(ValueError, match=r"scores\[1\] is NaN"):
        S.n_best(scores, 1)
    with pytest.raises(ValueError, match=r"scores\[0, 1\] is NaN"):
        S.quantile(scores[None], 0.5)
    good = np.array([0.5, 0.2, 1.0], np.float32)
    with pytest.raises(ValueError, match="n must be >= 0"):
        S.n_best(good, -1)
    with pytest.raises(ValueError, match=r"n\[1\] must be >= 0"):
        S.n_best(np.stack([good, good]), [1, -3])
    with pytest.raises(TypeError, match="n must be an integer"):
        S.n_best(good, 1.5)
    with pytest.raises(ValueError, match=r"p must be in \[0, 1\]"):
        S.quantile(good, 1.01)
    with pytest.raises(ValueError, match=r"p must be in \[0, 1\]"):
        S.quantile(good, -0.1)
    with pytest.raises(ValueError, match=r"groups\[2\] = 5 is outside \[0, 3\)"):
        S.n_best(good, 1, [0, 1, 5], num_groups=3)
    with pytest.raises(ValueError, match=r"groups\[0\] = -1"):
        S.n_best(good, 1, [-1, 0, 0])
    with pytest.raises(ValueError, match="groups must have shape"):
        S.n_best(good, 1, [0, 1])
    with pytest.raises(TypeError, match="key must be a jax.random key"):
        S.monte_carlo(good, 1, 0)
    with pytest.raises(ValueError, match="leading shape"):
        S.n_best(np.stack([good, good]), [1, 2, 3])


EVERY_STRATEGY = {
    "n_best": lambda scores, **k: S.n_best(scores, 1, **k),
    "quantile": lambda scores, **k: S.quantile(scores, 0.5, **k),
    "quantile, ties broken": lambda scores, **k: S.quantile(scores, 0.5, ties="break", **k),
    "monte_carlo": lambda scores, **k: S.monte_carlo(scores, 1, jax.random.key(0), **k),
    "Strategy.select": lambda scores, **k: S.strategy("n_best", 1).select(scores, **k),
    "all": lambda scores, **k: S.all(scores, **k),
}


@pytest.mark.parametrize("name", EVERY_STRATEGY)
def test_scores_the_kernels_cannot_hold_are_refused_naming_the_entry(name):
    select = EVERY_STRATEGY[name]
    with pytest.raises(ValueError, match=r"scores\[1\] = 1e\+39 is beyond \+-3.4e38"):
        select(np.array([1.0, 1e39, 1e40]))
    with pytest.raises(ValueError, match=r"scores\[0, 2\] = -1e\+40 is beyond"):
        select(np.array([[1.0, 2.0, -1e40]]), groups=[0, 0, 1])
    with pytest.raises(ValueError, match=r"scores\[0\] = 3000000000 is beyond \[-2\*\*31"):
        select(np.array([3_000_000_000, 1, 2]))
    with pytest.raises(ValueError, match=r"scores\[2\] = -2147483649 is beyond"):
        select(np.array([0, 1, -(2**31) - 1], np.int64))
    # What float32 and int32 hold is taken as it is: infinities, the largest float32, the int32
    # range, integers float32 would round.
    edges = np.array([np.inf, -np.inf, np.finfo(np.float32).max, 1.0])
    assert select(edges).shape == (4,)
    assert select(np.array([2**31 - 1, -(2**31), 2**24 + 1, 2**24])).shape == (4,)


def test_integer_scores_beyond_float32s_exact_range_are_exact():
    scores = np.array([2**24 + 1, 2**24, 2, 2**30 + 1, 2**30], np.int64)
    groups = np.array([0, 0, 0, 1, 1])
    assert S.n_best(scores, 1, groups).tolist() == [True, False, False, True, False]
    for ties in S.QUANTILE_TIES:
        assert S.quantile(scores, 0.5, groups, ties=ties).tolist() == [
            True, True, False, True, False], ties
    # The response orders only equal scores: 2**24 + 1 and 2**24 are not equal.
    assert S.quantile(scores, 0.5, groups, ties="break", response=[0, 9, 0, 0, 9]).tolist() == [
        True, True, False, True, False]
    assert S.quantile(scores[:2], 0.5, ties="break", response=[0, 9]).tolist() == [True, False]


def test_responses_float32_cannot_hold_are_refused():
    scores = np.array([1.0, 1.0, 2.0])
    with pytest.raises(ValueError, match=r"response\[1\] = 1e\+40 is beyond \+-3.4e38"):
        S.quantile(scores, 0.5, ties="break", response=np.array([0.0, 1e40, 1.0]))
    with pytest.raises(ValueError, match=r"response\[0\] = 3000000000 is beyond"):
        S.quantile(scores, 0.5, ties="break", response=np.array([3_000_000_000, 1, 2]))
    with pytest.raises(ValueError, match=r"response\[2\] = nan is not finite"):
        S.quantile(scores, 0.5, ties="break", response=np.array([0.0, 1.0, np.nan]))
    # Integer responses beyond float32's exact integers still order exactly.
    assert S.quantile(scores[:2], 0.5, ties="break",
                      response=np.array([2**24, 2**24 + 1])).tolist() == [False, True]


@pytest.mark.parametrize("name", EVERY_STRATEGY)
@pytest.mark.parametrize("shape", [(0,), (3, 0), (0, 5), (2, 3, 0)])
def test_no_features_give_an_empty_mask(name, shape):
    select = EVERY_STRATEGY[name]
    for scores in (np.zeros(shape, np.float32), []) if shape == (0,) else (
            np.zeros(shape, np.float32),):
        mask = select(scores)
        assert mask.shape == shape and mask.dtype == jnp.bool_
    assert select(np.zeros(shape), groups=np.zeros(shape[-1], np.int32)).shape == shape
    compiled = jax.jit(lambda s: select(s))(jnp.zeros(shape, jnp.float32))
    assert compiled.shape == shape and compiled.dtype == jnp.bool_


@pytest.mark.parametrize("groups, message", [
    ([0, np.nan, 1], r"groups\[1\] = nan is not finite"),
    ([0, 1, np.inf], r"groups\[2\] = inf is not finite"),
    ([0, 2.5, 1], r"groups\[1\] = 2.5 is not an integer"),
    ([0, 3_000_000_000, 1], r"groups\[1\] = 3000000000 is outside \[0, 16777216\)"),
    ([2**24, 0, 1], r"groups\[0\] = 16777216 is outside \[0, 16777216\)"),
])
def test_group_ids_that_cannot_number_maps_are_refused_without_num_groups(groups, message):
    with pytest.raises(ValueError, match=message):
        S.n_best(np.array([1.0, 2.0, 3.0]), 1, np.array(groups))


def test_padding_is_invisible_to_every_strategy():
    """Calls of sizes that are and are not shape buckets, with and without groups, select as the
    reference does (the padding features are a map of their own, never part of the mask)."""
    rng = np.random.default_rng(11)
    for width in (8, 9, 1000, 1024, 65536 + 3):
        scores = rng.standard_normal((2, width)).astype(np.float32)
        groups = np.sort(rng.integers(0, 5, width)).astype(np.int32)
        for row in range(2):
            np.testing.assert_array_equal(np.asarray(S.n_best(scores, 3, groups))[row],
                                          reference_n_best(scores[row], 3, groups),
                                          err_msg=str(width))
        flat = np.asarray(S.n_best(scores[0], 3))
        np.testing.assert_array_equal(flat, reference_n_best(scores[0], 3,
                                                             np.zeros(width, int)))


def test_traced_input_is_checked_for_its_shapes():
    """Inside compiled code the same checks as on the host, as far as shapes tell."""
    good = jnp.array([0.5, 0.2, 1.0], jnp.float32)
    with pytest.raises(ValueError, match=r"groups must have shape \(3,\)"):
        jax.jit(lambda s, g: S.n_best(s, 1, g))(good, jnp.zeros(2, jnp.int32))
    with pytest.raises(ValueError, match="at least 1 dimension"):
        jax.jit(lambda s: S.quantile(s, 0.5))(jnp.float32(1.0))
    with pytest.raises(ValueError, match="num_groups must be None or 1 without groups"):
        jax.jit(lambda s: S.n_best(s, 1, num_groups=3))(good)
    # Concrete groups of traced scores are checked in full.
    with pytest.raises(ValueError, match=r"groups\[2\] = 5 is outside \[0, 3\)"):
        jax.jit(lambda s: S.n_best(s, 1, np.array([0, 1, 5]), num_groups=3))(good)


# -- quantile with ties broken ----------------------------------------------------------------

def reference_quantile_count(scores, p, groups, response):
    """ceil((1 - p) s) features per map of s: by score, then response, then the lower index."""
    keep = np.zeros(len(scores), bool)
    for group in np.unique(groups):
        members = np.flatnonzero(groups == group)
        count = math.ceil(round((1 - p) * len(members), 6))
        ranked = sorted(members, key=lambda i: (-scores[i], -response[i], i))
        keep[ranked[:count]] = True
    return keep


@pytest.mark.parametrize("kind", ["jax", "cpp"])
def test_quantile_with_ties_broken_keeps_exactly_its_share(kind):
    if kind == "cpp" and not _native.available():
        pytest.skip("the C++ kernels are not loaded (not built, or TEMPJAX_NATIVE=0)")
    rng = np.random.default_rng(5)
    groups = rng.integers(0, 7, 400).astype(np.int32)
    # Mostly tied scores (features never seen score alike), a few distinct ones.
    scores = np.where(rng.random(400) < 0.8, 0.5, rng.random(400)).astype(np.float32)
    response = rng.integers(0, 4, 400).astype(np.float32)  # ties in the response too
    for p in (0.25, 0.5, 0.7, 0.75, 0.0, 1.0):
        batch = S._Batch.of(S._tie_keys(scores, response), groups, 7)
        body = partial(S._quantile_count_with, KERNELS[kind], num_groups=batch.num_groups)
        keep = np.asarray(batch.restore(jax.jit(body)(batch.scores, jnp.float32([p]),
                                                      batch.groups)))
        np.testing.assert_array_equal(keep, reference_quantile_count(scores, p, groups,
                                                                     response), err_msg=str(p))
        np.testing.assert_array_equal(np.asarray(S.quantile(scores, p, groups, 7, ties="break",
                                                            response=response)), keep)
        assert np.bincount(groups[keep], minlength=7).tolist() == [
            math.ceil(round((1 - p) * n, 6)) for n in np.bincount(groups, minlength=7)]


def test_quantile_ties_broken_by_response_then_index_and_the_thesis_rule_unchanged():
    scores = np.array([1, 1, 1, 1, 2, 1, 1, 1], np.float32)
    # Without a response the lower index wins: 2 is kept, then indices 0, 1, 2.
    np.testing.assert_array_equal(np.asarray(S.quantile(scores, 0.5, ties="break")),
                                  [1, 1, 1, 0, 1, 0, 0, 0])
    response = np.array([0, 5, 0, 5, 0, 9, 0, 0], np.float32)
    np.testing.assert_array_equal(np.asarray(S.quantile(scores, 0.5, ties="break",
                                                        response=response)),
                                  [0, 1, 0, 1, 1, 1, 0, 0])
    # (1 - 0.7) x 10 is 3 (not 4, as float rounding would give).
    assert int(np.asarray(S.quantile(np.ones(10), 0.7, ties="break")).sum()) == 3
    # The thesis' rule keeps every tie: the default, and ties='keep'.
    np.testing.assert_array_equal(np.asarray(S.quantile(scores, 0.5)), np.ones(8, bool))
    np.testing.assert_array_equal(np.asarray(S.quantile(scores, 0.5, ties="keep")),
                                  np.ones(8, bool))
    with pytest.raises(ValueError, match="ties must be one of"):
        S.quantile(scores, 0.5, ties="random")
    with pytest.raises(ValueError, match="response"):
        S.quantile(scores, 0.5, ties="break", response=np.ones(3))
    with pytest.raises(ValueError, match="response"):
        S.quantile(scores, 0.5, ties="break", response=np.r_[np.ones(7), np.nan])
