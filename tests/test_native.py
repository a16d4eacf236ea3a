"""The C++ CPU kernels: built into the package at install time and loaded without a compiler, in
the variant this CPU runs; equal to the pure-JAX kernels they replace (the Monte-Carlo draw: of
their own documented noise); and tempjax works without them."""
import importlib
import importlib.util
import os
import platform
import shutil
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import tempjax as tj
from tempjax import _native, heading, strategies
from tempjax.models import base, sliding

from test_strategies import cpp_uniforms

needs_kernels = pytest.mark.skipif(not _native.available(),
                                   reason="the C++ kernels are not loaded (TEMPJAX_NATIVE=0, or "
                                          "not built)")
# Where a C++ compiler is on PATH the install must have built the kernels: these tests then fail
# on a build that silently left them out. Without one, tempjax runs without them by design.
_INSTALLED_WITHOUT_COMPILER = (
    importlib.util.find_spec("tempjax._native._kernels") is None
    and not any(map(shutil.which, (os.environ.get("CXX") or "c++", "g++", "clang++"))))
needs_build = pytest.mark.skipif(
    _native.switched_off() or _INSTALLED_WITHOUT_COMPILER,
    reason="TEMPJAX_NATIVE=0" if _native.switched_off() else
    "tempjax was installed without a C++ compiler on PATH (no kernels built)")


def _run(code: str, **environment):
    """`code` in a fresh interpreter that imports the tempjax this process imported (run beside
    its package)."""
    env = {**os.environ, "JAX_PLATFORMS": "cpu", "TEMPJAX_NATIVE": "", **environment}
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env,
                          cwd=Path(tj.__file__).parents[1], timeout=600)


# -- built by the install, loaded in the variant this CPU runs -------------------------------------

@needs_build
def test_the_extension_is_built_into_the_package_and_loaded():
    assert _native.available(), "the C++ kernels were not built when tempjax was installed"
    package = Path(_native.__file__).parent
    baseline = importlib.import_module("tempjax._native._kernels")
    assert Path(baseline.__file__).parent == package
    assert Path(baseline.__file__).suffix in (".so", ".pyd")
    assert set(baseline.targets) == set(_native._TARGETS)
    assert _native.variant() in ("x86-64", "plain", *baseline.cpu_variants())
    assert not list(package.glob("*.cc.so")) and not (package / "kernels.so").exists()


# Code that fails if any process is started (a compiler, or anything else).
_NO_PROCESSES = """
import os, subprocess
def refuse(*args, **kwargs):
    raise AssertionError(f"a process was started: {args!r}")
subprocess.Popen = refuse
for name in ("system", "posix_spawn", "posix_spawnp", "fork", "execv", "execve", "execvp"):
    if hasattr(os, name):
        setattr(os, name, refuse)
"""


@needs_build
def test_the_kernels_load_without_a_compiler_and_start_no_process():
    code = _NO_PROCESSES + (
        "import numpy as np, jax, tempjax as tj\n"
        "from tempjax import _native\n"
        "assert _native.available()\n"
        "keep = tj.strategies.n_best(np.array([3.0, 1.0, 2.0, 5.0]), 1, groups=[0, 0, 1, 1])\n"
        "assert keep.tolist() == [True, False, False, True], keep\n"
        "lowered = jax.jit(lambda s: tj.strategies._n_best(s, np.array([1]), None, 1)).lower(\n"
        "    np.zeros((1, 8), np.float32)).as_text()\n"
        "assert 'tempjax_keep' in lowered\n"
        "print(_native.variant())\n")
    result = _run(code, PATH="", CXX="false", CC="false")
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == _native.variant()


# x86-64 micro-architecture levels by the flags of /proc/cpuinfo (the Linux kernel's names).
_LEVEL_FLAGS = {
    "x86-64-v3": {"avx", "avx2", "bmi1", "bmi2", "f16c", "fma", "abm", "movbe", "xsave",
                  "popcnt", "sse4_2", "ssse3", "cx16"},
    "x86-64-v4": {"avx512f", "avx512bw", "avx512cd", "avx512dq", "avx512vl"},
}


@needs_build
@pytest.mark.skipif(platform.machine().lower() not in ("x86_64", "amd64")
                    or not Path("/proc/cpuinfo").is_file(),
                    reason="checks x86-64 levels against Linux's /proc/cpuinfo")
def test_the_variant_chosen_is_the_best_this_cpu_runs():
    flags = set()
    for line in Path("/proc/cpuinfo").read_text().splitlines():
        if line.startswith("flags"):
            flags = set(line.partition(":")[2].split())
            break
    runs = {"x86-64"}
    if _LEVEL_FLAGS["x86-64-v3"] <= flags:
        runs.add("x86-64-v3")
        if _LEVEL_FLAGS["x86-64-v4"] <= flags:
            runs.add("x86-64-v4")
    assert set(importlib.import_module("tempjax._native._kernels").cpu_variants()) == (
        runs - {"x86-64"})
    built = {"x86-64"} | {name for name, module in _native._VARIANTS.items()
                          if importlib.util.find_spec(f"tempjax._native.{module}")}
    best = next(name for name in ("x86-64-v4", "x86-64-v3", "x86-64") if name in runs & built)
    assert _native.variant() == best


# Blocks the import of the extension modules: tempjax as installed without a compiler.
_WITHOUT_EXTENSION = """
import sys
class WithoutKernels:
    def find_spec(self, name, path=None, target=None):
        if name.startswith("tempjax._native._kernels"):
            raise ModuleNotFoundError(f"No module named {name!r}", name=name)
        return None
sys.meta_path.insert(0, WithoutKernels())
"""

# Every caller of the kernels, twice, with results checked (the warnings recorded).
_CALLERS = """
import warnings
with warnings.catch_warnings(record=True) as caught:
    warnings.simplefilter("always")
    import numpy as np, jax, tempjax as tj
    from tempjax import _native
    for _ in range(2):
        keep = tj.strategies.n_best(np.array([3.0, 1.0, 2.0, 5.0]), 1, groups=[0, 0, 1, 1])
        assert keep.tolist() == [True, False, False, True], keep
        above = tj.strategies.quantile(np.arange(11.0), 0.7)
        assert np.asarray(above).tolist() == [False] * 7 + [True] * 4, above
        drawn = tj.strategies.monte_carlo(np.arange(12.0), 3, jax.random.key(0), np.arange(12) % 2)
        assert np.bincount(np.arange(12)[np.asarray(drawn)] % 2).tolist() == [3, 3], drawn
        vote = tj.heading.histogram_vote(np.array([[0.0, 1.0, 2.0, 90.0]], np.float32))
        assert np.asarray(vote.shift).tolist() == [1.0], vote
        history = tj.History.from_maps(np.arange(3.0)[None], np.ones((4, 3), np.int8), np.zeros(4))
        model = tj.models.sliding_average(3600.0)
        assert np.allclose(np.asarray(model.predict(tj.fit(model, history), 3.0)), 1.0)
    assert not _native.available()
runtime = [str(w.message) for w in caught if issubclass(w.category, RuntimeWarning)]
print(len(runtime))
for message in runtime:
    print(message)
"""


def test_without_the_extension_one_warning_and_the_pure_jax_kernels():
    result = _run(_WITHOUT_EXTENSION + _CALLERS)
    assert result.returncode == 0, result.stderr
    count, *messages = result.stdout.strip().splitlines()
    assert count == "1", result.stdout
    assert "C++ kernels are not built" in messages[0] and "pure-JAX kernels run" in messages[0]
    assert "TEMPJAX_NATIVE=0" in messages[0]


def test_switched_off_the_pure_jax_kernels_run_without_a_warning():
    result = _run(_CALLERS, TEMPJAX_NATIVE="0")
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "0", result.stdout
    # Switched off even where the extension is absent: still no warning.
    result = _run(_WITHOUT_EXTENSION + _CALLERS, TEMPJAX_NATIVE="0")
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "0", result.stdout


# -- the C++ kernels equal the pure-JAX kernels ----------------------------------------------------

@needs_kernels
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


@needs_kernels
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


@needs_kernels
@pytest.mark.parametrize("case", ["rows", "batched rows", "groups", "batched groups"])
def test_the_vote_on_host_arrays_equals_the_compiled_vote(case):
    """histogram_vote on numpy input runs the kernel on the arrays as they are (no padding, no
    XLA); its results equal the compiled kernel's, on the device, of the shapes of the API."""
    assert _native.on_host()
    rng = np.random.default_rng(len(case) + 10)
    shape = {"rows": (37, 101), "batched rows": (3, 5, 999), "groups": (20001,),
             "batched groups": (4, 3001)}[case]
    dx, mask = _matches(rng, shape)
    dx[~mask & ~np.isfinite(dx)] = np.nan
    dx[mask & ~np.isfinite(dx)] = 1.0  # a match's dx must be finite
    groups = None if "rows" in case else rng.integers(0, 50, shape[-1]).astype(np.int32)
    rows = heading.Rows() if groups is None else heading.Rows(jnp.asarray(groups), 50)
    settings = heading.VoteSettings(bins=41, bin_width=20.0, tolerance=30.0, min_inliers=3)
    vote = heading.histogram_vote(dx, mask, *settings, groups=groups)
    compiled = jax.jit(heading._vote_native, static_argnums=3)(jnp.asarray(dx), jnp.asarray(mask),
                                                               rows, settings)
    for name in ("shift", "winner", "histogram", "inliers"):
        ours = getattr(vote, name)
        assert isinstance(ours, jax.Array), name
        np.testing.assert_array_equal(np.asarray(ours), np.asarray(getattr(compiled, name)),
                                      err_msg=name)
    mask.reshape(-1)[-1] = True
    dx.reshape(-1)[-1] = np.inf
    where = ", ".join(str(n - 1) for n in shape)
    with pytest.raises(ValueError, match=rf"dx\[{where}\] = inf is not finite"):
        heading.histogram_vote(dx, mask, groups=groups)


@needs_kernels
def test_vote_with_a_map_outside_the_maps_is_an_error_not_a_stray_write():
    dx = jnp.zeros((1, 6), jnp.float32)
    groups = jnp.array([0, 0, 1, 1, 2, 7], jnp.int32)  # 7: not one of the 3 maps
    settings = heading.VoteSettings()
    with pytest.raises(Exception, match="outside"):
        vote = heading._vote_native(dx, dx == 0, heading.Rows(groups, 3), settings)
        vote.shift.block_until_ready()


@needs_kernels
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
        segments = strategies._segments(strategies._JAX_KERNELS, scores.shape,
                                        jnp.asarray(groups.astype(np.int32)), num_groups)
        keys = strategies._keys(scores)
        want = jnp.minimum(jnp.asarray(rng.integers(0, 300, (1, num_groups)), jnp.int32),
                           segments.sizes)
        xla = strategies._keep_radix(keys, segments, want, ties)
        # From the float scores (the kernel takes their keys) and from the keys.
        for given in (scores, keys):
            native = strategies._keep_cpp(given, segments, want, ties)
            np.testing.assert_array_equal(np.asarray(native), np.asarray(xla))


@needs_kernels
@pytest.mark.parametrize("listed", [True, False])
@pytest.mark.parametrize("count", [0, 1, 200000])
def test_segment_sizes_equal_the_xla_sizes(listed, count):
    rng = np.random.default_rng(count)
    ids = rng.integers(-1, 60, count)  # ids outside [0, 50) are not counted
    ids = jnp.asarray((np.sort(ids) if listed else ids).astype(np.int32))
    sizes, is_listed = _native.segment_sizes(ids, 50)
    inside = np.asarray(ids)[(np.asarray(ids) >= 0) & (np.asarray(ids) < 50)]
    np.testing.assert_array_equal(np.asarray(sizes), np.bincount(inside, minlength=50))
    assert bool(is_listed) == bool(np.all(np.diff(np.asarray(ids)) >= 0))
    if listed or count < 2:  # the pure-JAX sizes count ids outside [0, 50) into no segment too
        jax_sizes, jax_listed = strategies._sizes_jax(ids, 50)
        np.testing.assert_array_equal(np.asarray(jax_sizes), np.asarray(sizes))
        assert bool(jax_listed) == bool(is_listed)


@needs_kernels
@pytest.mark.parametrize("listed", [True, False])
@pytest.mark.parametrize("key", [jax.random.key(3), jax.random.PRNGKey(5),
                                 jax.random.fold_in(jax.random.key(2**31 + 5), 11)],
                         ids=["key", "raw key", "folded key"])
def test_monte_carlo_draw_is_the_best_weights_over_their_exponential_noise(listed, key):
    """Every map draws its n largest (score - lowest + eps) x scale / -log(u), for u the
    documented uniforms of the C++ kernels (keys recomputed in float64, float32's subnormals as
    0, ties by the lower index), wherever float32 can tell the n-th key from the next: with rows
    narrower than the noise's (its bucketed width), empty maps, maps without a finite score,
    scores spanning the float32 range, and tiny weights."""
    rng = np.random.default_rng(int(listed))
    width, num_groups, eps, n = 5000, 30, np.float32(1e-6), 7
    groups = rng.integers(0, num_groups, width)
    groups = np.sort(groups) if listed else groups
    groups[groups == 4] = 5  # an empty map
    values = rng.normal(size=(3, width)).astype(np.float32)
    values[0, :9] = [np.inf, -np.inf, np.inf, 3.0, -np.inf, 1e30, -1e30, 0.0, -0.0]
    values[1, groups == 6] = -np.inf  # a map without a finite score
    values[1, groups == 7] = rng.choice([-3e38, 3e38, 1e-40, 2e-38, 1.0], (groups == 7).sum())
    values[2, groups == 8] = rng.normal(size=(groups == 8).sum()) * np.float32(1e-37)
    scores = jnp.asarray(values)
    segments = strategies._segments(strategies._CPP_KERNELS, scores.shape,
                                    jnp.asarray(groups.astype(np.int32)), num_groups)
    want = jnp.minimum(n, segments.sizes)
    keep = np.asarray(strategies._monte_carlo_cpp(scores, key, segments, float(eps), want))
    keep = keep.reshape(values.shape)
    noise_width = strategies._noise_width(scores)
    data = key if key.dtype == jnp.uint32 else jax.random.key_data(key)
    uniform = cpp_uniforms(jax.random.wrap_key_data(data), 3 * noise_width, 3 * noise_width)
    tiny = np.finfo(np.float32).tiny
    ambiguous = 0
    for row in range(3):
        exponential = -np.log(uniform[row * noise_width:row * noise_width + width])
        for group in range(num_groups):
            members = np.flatnonzero(groups == group)
            value = values[row, members]
            finite = np.isfinite(value)
            if len(members) <= n:
                assert keep[row, members].all()
                continue
            lowest = value[finite].min() if finite.any() else np.float32(0.0)
            with np.errstate(over="ignore", invalid="ignore"):  # weights beyond float32: +inf
                weight = np.where(finite, (value - lowest) + eps,
                                  np.where(value == np.inf, np.inf, 0.0))
                largest = np.float32((value[finite].max() - lowest) + eps) if finite.any() else (
                    np.float32(np.nan))
            exponent = largest.view(np.uint32) >> 23
            scale = np.float64(2.0) ** (127 - int(np.clip(exponent & 0xFF, 1, 253)))
            keys = weight.astype(np.float64) * scale / exponential[members]
            keys = np.where(keys < tiny, 0.0, keys)  # float32's subnormals count as 0
            order = np.lexsort((np.arange(len(members)), -keys))
            last, following = keys[order[n - 1]], keys[order[n]]
            if last != following and (last - following <= 1e-5 * last
                                      or tiny / 2 <= following <= 2 * tiny):
                ambiguous += 1
                continue
            np.testing.assert_array_equal(np.flatnonzero(keep[row, members]), np.sort(order[:n]),
                                          err_msg=f"row {row}, map {group}")
    assert ambiguous <= 3


@needs_kernels
def test_kernels_run_under_vmap():
    rng = np.random.default_rng(3)
    scores = jnp.asarray(rng.normal(size=(4, 500)).astype(np.float32))
    groups = jnp.asarray(np.sort(rng.integers(0, 9, 500)).astype(np.int32))
    batched = jax.vmap(lambda s: strategies.n_best(s, 5, groups, num_groups=9))(scores)
    one_by_one = [strategies.n_best(scores[i], 5, groups, num_groups=9) for i in range(4)]
    np.testing.assert_array_equal(np.asarray(batched), np.asarray(one_by_one))
    keys = jax.random.split(jax.random.key(0), 4)
    drawn = jax.vmap(lambda s, k: strategies.monte_carlo(s, 5, k, groups, num_groups=9))(scores,
                                                                                         keys)
    one_by_one = [strategies.monte_carlo(scores[i], 5, keys[i], groups, num_groups=9)
                  for i in range(4)]
    np.testing.assert_array_equal(np.asarray(drawn), np.asarray(one_by_one))


@needs_kernels
def test_one_call_chooses_its_kernels_once():
    """A strategy's code compiled for the CPU runs the C++ kernels only, each once: no radix-select
    loop, no pure-JAX noise."""
    scores = jnp.zeros((2, 1000), jnp.float32)
    groups = jnp.zeros(1000, jnp.int32)
    code = jax.jit(lambda s, g: strategies.monte_carlo(s, 5, jax.random.key(0), g, num_groups=10)
                   ).lower(scores, groups).compile().as_text()
    for target in ("tempjax_segment_sizes", "tempjax_monte_carlo_keep"):
        assert code.count(f'"{target}"') == 1, target
    assert '"tempjax_keep_f32"' not in code  # the draw selects among its keys itself
    assert "threefry" not in code and " while(" not in code


def test_code_lowered_for_a_gpu_has_no_cpu_kernel():
    """The C++ kernels exist only for the CPU: lowered for CUDA, the same functions are pure JAX."""
    scores = jnp.zeros((2, 1000), jnp.float32)
    groups = jnp.zeros(1000, jnp.int32)
    model = tj.models.sliding_average(3600.0)
    history = tj.History.from_maps(np.zeros((3, 4)), np.ones((30, 4), np.int8),
                                   np.arange(30) % 3)
    observations = base.device_observations(history, 32, 0)
    persistence = tj.models.persistence()
    persistence_stats = persistence.init(30).stats
    n_best = strategies.parse("n_best:3")
    functions = {
        "monte_carlo": (lambda s, g: strategies.monte_carlo(s, 5, jax.random.key(0), g,
                                                            num_groups=10), (scores, groups)),
        "quantile": (lambda s, g: strategies.quantile(s, 0.5, g, num_groups=10), (scores, groups)),
        "strategy": (lambda s, g: n_best.select(s, g, 10), (scores, groups)),
        "vote": (lambda dx, mask: heading.vote(dx, mask, heading.Rows(), heading.VoteSettings()),
                 (scores, scores > 0)),
        "sliding_average": (lambda obs: model.kernel.update(model.kernel.init(32), obs),
                            (observations,)),
        "persistence": (persistence.kernel.update, (persistence_stats, observations)),
    }
    for name, (function, arguments) in functions.items():
        for platform_name, expected in (("cuda", False), ("cpu", _native.available())):
            lowered = jax.jit(function).trace(*arguments).lower(
                lowering_platforms=(platform_name,))
            assert ("tempjax_" in lowered.as_text()) == expected, (name, platform_name)
