"""The C++ CPU kernels equal the pure-JAX kernels they replace, and tempjax works without them."""
import os
import subprocess
import sys
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import tempjax as tj
from tempjax import _native, heading, strategies
from tempjax.models import base, sliding

from conftest import ROOT

pytestmark = pytest.mark.skipif(not _native.available(),
                                reason="the C++ kernels could not be built on this machine "
                                       "(no C++ compiler?); the pure-JAX kernels run instead")


@pytest.mark.parametrize("steps", [1, 5, 31, 32, 37, 128])
def test_weighted_by_group_equals_the_gathered_sum(steps):
    rng = np.random.default_rng(steps)
    weights = rng.random((7, steps), np.float32) * np.float32(3.0)
    # Groups in any order, with ids beyond the last map clamped as a gather clamps them.
    group = rng.integers(0, 9, 5000).astype(np.int32)
    states = rng.integers(-1, 2, (5000, steps)).astype(np.int8)
    arrays = jnp.asarray(weights), jnp.asarray(group), jnp.asarray(states)
    native = _native.weighted_by_group(*arrays)
    clamped = np.minimum(group, 6)
    expected = (weights[clamped].astype(np.float64) * states).sum(axis=1)
    np.testing.assert_allclose(np.asarray(native), expected, rtol=1e-5, atol=1e-5)
    blocks = sliding._weighted_in_blocks(*arrays)
    np.testing.assert_allclose(np.asarray(native), np.asarray(blocks), rtol=1e-5, atol=1e-5)


def _matches(rng, shape):
    dx = rng.normal(0, 90, shape).astype(np.float32)
    # Bin edges, values beyond the outer bins, and non-finite values where masked out or not.
    special = np.array([-10.0, 10.0, -30.0, 30.0, 1e9, -1e9, np.nan, np.inf, -np.inf], np.float32)
    where = rng.random(shape) < 0.1
    dx[where] = rng.choice(special, int(where.sum()))
    return dx, rng.random(shape) < 0.7


@pytest.mark.parametrize("case", ["rows", "few rows", "sorted groups", "shuffled groups",
                                  "batched groups"])
def test_vote_equals_the_xla_vote(case):
    rng = np.random.default_rng(len(case))
    settings = heading.VoteSettings(bins=41, bin_width=20.0, tolerance=30.0, min_inliers=3)
    if case == "rows":
        shape, rows = (300, 77), heading.Rows()
    elif case == "few rows":
        shape, rows = (1, 20000), heading.Rows()
    else:
        width = 20000 if case != "batched groups" else 3000
        groups = np.sort(rng.integers(0, 50, width)) if case == "sorted groups" else rng.integers(
            0, 50, width)
        shape = (1, width) if case != "batched groups" else (6, width)
        rows = heading.Rows(jnp.asarray(groups.astype(np.int32)), 50)
    dx, mask = _matches(rng, shape)
    native = heading._vote_native(jnp.asarray(dx), jnp.asarray(mask), rows, settings)
    xla = heading._vote_xla(jnp.asarray(dx), jnp.asarray(mask), rows, settings)
    for name in ("winner", "histogram", "inliers"):
        np.testing.assert_array_equal(np.asarray(getattr(native, name)),
                                      np.asarray(getattr(xla, name)), err_msg=name)
    np.testing.assert_allclose(np.asarray(native.shift), np.asarray(xla.shift), rtol=1e-5,
                               atol=1e-3)


def test_vote_with_a_map_outside_the_maps_is_an_error_not_a_stray_write():
    dx = jnp.zeros((1, 6), jnp.float32)
    groups = jnp.array([0, 0, 1, 1, 2, 7], jnp.int32)  # 7: not one of the 3 maps
    settings = heading.VoteSettings()
    with pytest.raises(Exception, match="outside"):
        vote = heading._vote_native(dx, dx == 0, heading.Rows(groups, 3), settings)
        vote.shift.block_until_ready()


@pytest.mark.parametrize("listed", [True, False])
@pytest.mark.parametrize("ties", [True, False])
def test_keep_equals_the_radix_select(listed, ties):
    rng = np.random.default_rng(int(listed) * 2 + int(ties))
    num_groups = 40
    groups = rng.integers(0, num_groups, 6000)
    if listed:
        groups = np.sort(groups)
    groups[groups == 7] = 8  # an empty map
    special = np.array([np.nan, np.inf, -np.inf, 0.0, -0.0, 1e-40, -1e-40, 1e-45], np.float32)
    for values in (rng.normal(size=6000).astype(np.float32),     # distinct
                   rng.integers(0, 5, 6000).astype(np.float32),  # many ties
                   rng.choice(special, 6000)):                   # NaN, inf, zeros, subnormals
        scores = jnp.asarray(values[None])
        segments = strategies._segments(scores.shape, jnp.asarray(groups.astype(np.int32)),
                                        num_groups)
        keys = strategies._keys(scores)
        want = jnp.minimum(jnp.asarray(rng.integers(0, 300, (1, num_groups)), jnp.int32),
                           segments.sizes)
        xla = strategies._keep_xla(keys, segments, want, ties)
        # From the float scores (the kernel takes their keys) and from the keys.
        for given in (scores, keys):
            native = strategies._keep(given, segments, want, ties)
            np.testing.assert_array_equal(np.asarray(native), np.asarray(xla))


@pytest.mark.parametrize("listed", [True, False])
@pytest.mark.parametrize("key", [jax.random.key(3), jax.random.PRNGKey(5),
                                 jax.random.fold_in(jax.random.key(2**31 + 5), 11)],
                         ids=["key", "raw key", "folded key"])
def test_monte_carlo_keys_equal_the_xla_keys(listed, key):
    """Bit for bit, with rows narrower than the noise's (its bucketed width), empty maps, maps
    without a finite score, scores spanning the float32 range, and subnormal weights."""
    rng = np.random.default_rng(int(listed))
    groups = rng.integers(0, 30, 5000)
    groups = np.sort(groups) if listed else groups
    groups[groups == 4] = 5  # an empty map
    values = rng.normal(size=(3, 5000)).astype(np.float32)
    values[0, :9] = [np.inf, -np.inf, np.inf, 3.0, -np.inf, 1e30, -1e30, 0.0, -0.0]
    values[1, groups == 6] = -np.inf  # a map without a finite score
    values[1, groups == 7] = rng.choice([-3e38, 3e38, 1e-40, 2e-38, 1.0], (groups == 7).sum())
    values[2, groups == 8] = rng.normal(size=(groups == 8).sum()) * np.float32(1e-37)
    segments = strategies._segments(values.shape, jnp.asarray(groups.astype(np.int32)), 30)
    scores = jnp.asarray(values)
    native = strategies._perturbed(scores, key, segments, 1e-6)
    xla = strategies._perturbed_xla(scores.reshape(-1), key, segments, 1e-6, 8192)
    np.testing.assert_array_equal(np.asarray(native), np.asarray(xla))


def test_monte_carlo_logarithms_are_xla_logarithms():
    """Equal weights: every key is the weight over -log(u), for 2**22 uniforms u."""
    features = 1 << 22
    segments = strategies._segments((1, features), None, 1)
    scores = jnp.zeros((1, features), jnp.float32)
    key = jax.random.key(9)
    native = strategies._perturbed(scores, key, segments, 1.0)
    xla = strategies._perturbed_xla(scores.reshape(-1), key, segments, 1.0, features)
    np.testing.assert_array_equal(np.asarray(native), np.asarray(xla))


@pytest.mark.parametrize("listed", [True, False])
@pytest.mark.parametrize("count", [0, 1, 200000])
def test_segment_sizes_equal_the_xla_sizes(listed, count):
    rng = np.random.default_rng(count)
    ids = rng.integers(-1, 60, count)  # ids outside [0, 50) are not counted
    ids = jnp.asarray((np.sort(ids) if listed else ids).astype(np.int32))
    sizes, is_listed = strategies._sizes(ids, 50)
    expected = np.bincount(np.asarray(ids)[(np.asarray(ids) >= 0) & (np.asarray(ids) < 50)],
                           minlength=50)
    np.testing.assert_array_equal(np.asarray(sizes), expected)
    assert bool(is_listed) == bool(np.all(np.diff(np.asarray(ids)) >= 0))


def test_kernels_run_under_vmap():
    rng = np.random.default_rng(3)
    scores = jnp.asarray(rng.normal(size=(4, 500)).astype(np.float32))
    groups = jnp.asarray(np.sort(rng.integers(0, 9, 500)).astype(np.int32))
    batched = jax.vmap(lambda s: strategies.n_best(s, 5, groups, num_groups=9))(scores)
    one_by_one = [strategies.n_best(scores[i], 5, groups, num_groups=9) for i in range(4)]
    np.testing.assert_array_equal(np.asarray(batched), np.asarray(one_by_one))


def test_code_lowered_for_a_gpu_has_no_cpu_kernel():
    """The C++ kernels exist only for the CPU: lowered for CUDA, the same functions are pure JAX."""
    scores = jnp.zeros((2, 1000), jnp.float32)
    groups = jnp.zeros(1000, jnp.int32)
    model = tj.models.sliding_average(3600.0)
    history = tj.History.from_maps(np.zeros((3, 4)), np.ones((30, 4), np.int8),
                                   np.arange(30) % 3)
    observations = base.device_observations(history, 32, 0)
    functions = {
        "monte_carlo": (lambda s, g: strategies.monte_carlo(s, 5, jax.random.key(0), g,
                                                            num_groups=10), (scores, groups)),
        "quantile": (lambda s, g: strategies.quantile(s, 0.5, g, num_groups=10), (scores, groups)),
        "vote": (lambda dx, mask: heading.vote(dx, mask, heading.Rows(), heading.VoteSettings()),
                 (scores, scores > 0)),
        "sliding_average": (lambda obs: model.kernel.update(model.kernel.init(32), obs),
                            (observations,)),
    }
    for name, (function, arguments) in functions.items():
        for platform, expected in (("cuda", False), ("cpu", True)):
            lowered = jax.jit(function).trace(*arguments).lower(lowering_platforms=(platform,))
            assert ("tempjax_" in lowered.as_text()) == expected, (name, platform)


def _run(code: str, **environment):
    env = {**os.environ, "JAX_PLATFORMS": "cpu", **environment}
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env,
                          cwd=ROOT, timeout=600)


def test_a_failing_compiler_falls_back_to_the_jax_kernels_with_a_warning(tmp_path):
    code = ("import warnings, numpy as np, tempjax as tj\n"
            "from tempjax import _native\n"
            "with warnings.catch_warnings(record=True) as caught:\n"
            "    warnings.simplefilter('always')\n"
            "    assert not _native.available()\n"
            "assert any('could not be built' in str(w.message) for w in caught), caught\n"
            "keep = tj.strategies.n_best(np.array([3.0, 1.0, 2.0, 5.0]), 1, groups=[0, 0, 1, 1])\n"
            "assert keep.tolist() == [True, False, False, True], keep\n")
    result = _run(code, CXX="false", TEMPJAX_CACHE=str(tmp_path), TEMPJAX_NATIVE="")
    assert result.returncode == 0, result.stderr


def test_the_library_is_built_once_into_the_cache(tmp_path):
    code = "from tempjax import _native; assert _native.available()"
    first = _run(code, TEMPJAX_CACHE=str(tmp_path), TEMPJAX_NATIVE="")
    assert first.returncode == 0, first.stderr
    built = list((tmp_path / "native").glob("kernels-*.so"))
    assert len(built) == 1
    stamp = built[0].stat().st_mtime_ns
    second = _run(code, TEMPJAX_CACHE=str(tmp_path), TEMPJAX_NATIVE="")
    assert second.returncode == 0, second.stderr
    assert list((tmp_path / "native").glob("kernels-*.so")) == built
    assert built[0].stat().st_mtime_ns == stamp  # loaded, not rebuilt


def test_the_pure_jax_kernels_pass_the_tests_of_their_callers():
    """The strategy, heading and sliding-average tests, with the C++ kernels switched off."""
    result = subprocess.run(
        [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider",
         "tests/test_strategies.py", "tests/test_heading.py", "tests/test_counting_sliding.py"],
        capture_output=True, text=True, cwd=ROOT, timeout=900,
        env={**os.environ, "TEMPJAX_NATIVE": "0"})
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    assert " passed" in result.stdout


def test_switched_off_it_is_not_used():
    result = _run("from tempjax import _native; assert not _native.available()",
                  TEMPJAX_NATIVE="0")
    assert result.returncode == 0, result.stderr
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert _native.available()  # in this process, already built: no warning
