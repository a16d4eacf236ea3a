"""C++ CPU kernels, called from compiled JAX code through the XLA FFI, for the passes XLA:CPU
runs far below memory speed: the sliding average's per-map weighted sum (a gather fused into a
reduction), the histogram vote (a scatter-add), the strategies' per-map selection and sizes, the
Monte-Carlo draw (the exponential race, its keys made and selected in cache), and the
persistence filter's update (a scan).

The kernels are compiled by the package build (setup.py) into extension modules of this package,
one per instruction set: `_kernels` (the baseline: x86-64, or the plain build on other
architectures), `_kernels_v3` (x86-64-v3: AVX2, FMA) and `_kernels_v4` (x86-64-v4: AVX-512).
When they are first needed, the baseline module is imported and asked which of the others this
CPU runs; the best of those is imported (never one the CPU cannot run) and its handlers are
registered as FFI targets for the CPU. Nothing is compiled at import or trace time.

`available()` is False where `TEMPJAX_NATIVE=0` (quietly) or where the package was installed
without them (no C++ compiler at install time: one RuntimeWarning says so); the callers then run
their pure-JAX kernels, which compute the same results up to float32 rounding, slower on a CPU
(the Monte-Carlo draw: the same distribution, from other random numbers). Other platforms (GPUs)
always run the pure-JAX kernels.

Where the default device is the CPU, concrete (numpy) inputs need no XLA around a kernel:
`vote_on_host` runs the vote on the host arrays as they are, into arrays the device adopts (no
padding to a shape bucket, no copies, nothing compiled).
"""
from __future__ import annotations

import importlib
import importlib.util
import os
import struct
import threading
import warnings

import jax
import jax.numpy as jnp
import numpy as np

from jax import ffi as _ffi

from .._aligned import aligned_empty

# The extension modules, best instruction set first, by the variant names the baseline reports.
_BASELINE = "_kernels"
_VARIANTS = {"x86-64-v4": "_kernels_v4", "x86-64-v3": "_kernels_v3"}
_TARGETS = ("tempjax_weighted_by_group", "tempjax_vote", "tempjax_keep", "tempjax_keep_f32",
            "tempjax_monte_carlo_keep", "tempjax_segment_sizes", "tempjax_persistence")
_lock = threading.Lock()
_loaded: bool | None = None
_variant: str | None = None
_module = None  # the loaded extension module


def available() -> bool:
    """Whether the C++ kernels are built and registered (loads them on the first call)."""
    global _loaded
    with _lock:
        if _loaded is None:
            _loaded = _load()
    return _loaded


def variant() -> str | None:
    """The instruction set of the loaded kernels ('x86-64-v4', 'x86-64-v3', 'x86-64', or
    'plain' off x86-64), None where they are not loaded."""
    return _variant if available() else None


def on_host() -> bool:
    """Whether the kernels run on host arrays here: they are loaded and JAX's default device is a
    CPU (its arrays are host memory)."""
    if not available():
        return False
    default = jax.config.jax_default_device
    if default is None:
        return jax.default_backend() == "cpu"
    return (default if isinstance(default, str) else default.platform) == "cpu"


def vote_on_host(dx: np.ndarray, mask: np.ndarray, group: np.ndarray, maps: int, bins: int,
                 bin_width: float, tolerance: float, min_inliers: int):
    """`vote` on host arrays, without XLA: dx float32 and mask bool [R, K], group int32 [K]
    (column k of row r belongs to map r * maps + group[k], groups in [0, maps)). Returns
    (shift [R * maps] float32, winner [R * maps] int32, histogram [R * maps, bins] int32,
    inliers [R, K] bool) as numpy arrays a CPU device adopts without a copy, or, where a
    match's dx is not finite, the flat index of the first such match (checked in the pass that
    votes)."""
    _require()
    rows, width = dx.shape
    results = (aligned_empty((rows * maps,), np.float32), aligned_empty((rows * maps,), np.int32),
               aligned_empty((rows * maps, bins), np.int32), aligned_empty((rows, width), np.bool_))
    first_bad = _module.vote(
        np.ascontiguousarray(dx, np.float32), np.ascontiguousarray(mask, np.bool_),
        np.ascontiguousarray(group, np.int32), rows, width, maps, bins, float(bin_width),
        float(tolerance), min_inliers, _host_threads(), *results)
    return results if first_bad < 0 else first_bad


def _host_threads() -> int:
    """The CPUs this process may run on (as XLA sizes its pool)."""
    try:
        return max(len(os.sched_getaffinity(0)), 1)
    except AttributeError:  # no affinity outside Linux
        return os.cpu_count() or 1


def weighted_by_group(weights: jax.Array, group: jax.Array, states: jax.Array) -> jax.Array:
    """sum_t weights[group[f], t] * states[f, t]: [F] float32. weights [M, T] float32, group [F]
    int32 in [0, M), states [F, T] int8."""
    _require()
    result = jax.ShapeDtypeStruct(group.shape, jnp.float32)
    return _ffi.ffi_call("tempjax_weighted_by_group", result, vmap_method="sequential")(
        weights.astype(jnp.float32), group.astype(jnp.int32), states.astype(jnp.int8))


def vote(dx: jax.Array, mask: jax.Array, group: jax.Array, maps: int, bins: int,
         bin_width: float, tolerance: float, min_inliers: int):
    """The histogram vote of `tempjax.heading.vote` on dx, mask [R, K]; column k of row r belongs
    to map r * maps + group[k]. Returns (shift [R * maps] float32, winner [R * maps] int32,
    histogram [R * maps, bins] int32, inliers [R, K] bool)."""
    _require()
    rows, width = dx.shape
    results = (jax.ShapeDtypeStruct((rows * maps,), jnp.float32),
               jax.ShapeDtypeStruct((rows * maps,), jnp.int32),
               jax.ShapeDtypeStruct((rows * maps, bins), jnp.int32),
               jax.ShapeDtypeStruct((rows, width), jnp.bool_))
    call = _ffi.ffi_call("tempjax_vote", results, vmap_method="sequential")
    return call(dx.astype(jnp.float32), mask.astype(jnp.bool_), group.astype(jnp.int32),
                maps=np.int64(maps), bins=np.int64(bins), bin_width=np.float32(bin_width),
                tolerance=np.float32(tolerance), min_inliers=np.int64(min_inliers))


def keep(keys: jax.Array, segment: jax.Array, want: jax.Array, sizes: jax.Array,
         listed: jax.Array, ties: jax.Array) -> jax.Array:
    """[N] bool: the want[s] largest `keys` [N] of every segment s (uint32 keys, or float32
    values ordered as `tempjax.strategies._keys` orders them), for `segment` [N] int32 in [0, S),
    want and sizes [S] int32 (sizes: the features of each segment) and listed (a bool scalar:
    the segment ids never decrease); the lower index first among keys equal to a segment's
    threshold, or all of those where `ties` (a bool scalar)."""
    _require()
    if keys.dtype not in (jnp.uint32, jnp.float32):
        raise TypeError(f"keep takes uint32 keys or float32 values, got {keys.dtype}")
    target = "tempjax_keep" if keys.dtype == jnp.uint32 else "tempjax_keep_f32"
    result = jax.ShapeDtypeStruct(keys.shape, jnp.bool_)
    return _ffi.ffi_call(target, result, vmap_method="sequential")(
        keys, segment.astype(jnp.int32), want.astype(jnp.int32), sizes.astype(jnp.int32),
        jnp.asarray(listed, jnp.bool_), jnp.asarray(ties, jnp.bool_))


def monte_carlo_keep(values: jax.Array, segment: jax.Array, want: jax.Array, sizes: jax.Array,
                     listed: jax.Array, key_data: jax.Array, width: int, noise_width: int,
                     eps: float) -> jax.Array:
    """[N] bool: the Monte-Carlo draw of `tempjax.strategies._monte_carlo_with`, `keep` of the
    keys of the exponential race (those of `tempjax.strategies._perturbed_jax`) made in cache a
    segment at a time and never stored, for values [N] in rows of `width` whose noise is drawn
    for rows of `noise_width`, with the noise of the random key whose data
    (`jax.random.key_data`, any number of uint32 words) is `key_data`, and segment, want, sizes
    and listed as for `keep`. The noise is the C++ kernels' own (SplitMix64 of the key and the
    element's place; kernels.cc documents it): the same key draws the same features here, not
    those of the pure-JAX kernel."""
    _require()
    result = jax.ShapeDtypeStruct(values.shape, jnp.bool_)
    return _ffi.ffi_call("tempjax_monte_carlo_keep", result, vmap_method="sequential")(
        values.astype(jnp.float32), segment.astype(jnp.int32), want.astype(jnp.int32),
        sizes.astype(jnp.int32), jnp.asarray(listed, jnp.bool_),
        key_data.reshape(-1).astype(jnp.uint32), width=np.int64(width),
        noise_width=np.int64(noise_width), eps=np.float32(eps))


def segment_sizes(segment: jax.Array, count: int):
    """(sizes [count] int32: the features of every segment, ids outside [0, count) not counted;
    listed: a bool scalar, whether the ids never decrease) of segment ids [N] int32."""
    _require()
    results = (jax.ShapeDtypeStruct((count,), jnp.int32), jax.ShapeDtypeStruct((), jnp.bool_))
    return _ffi.ffi_call("tempjax_segment_sizes", results, vmap_method="sequential")(
        segment.astype(jnp.int32))


def persistence(times: jax.Array, mask: jax.Array, states: jax.Array, group: jax.Array | None,
                stats: tuple) -> tuple:
    """The persistence filter's update (`tempjax.models.persistence`): times float32 and mask
    bool [G, T], states int8 [F, T], group int32 [F] (the row of every feature) or None (G = F,
    row f is feature f), and `stats` the 11 [F] float32 arrays of a PersistenceStats in its field
    order. Returns the updated (start, latest, log_survival, log_ratio), [F] float32 each."""
    _require()
    features = states.shape[0]
    group = jnp.zeros((0,), jnp.int32) if group is None else group.astype(jnp.int32)
    result = jax.ShapeDtypeStruct((features,), jnp.float32)
    return tuple(_ffi.ffi_call("tempjax_persistence", (result,) * 4, vmap_method="sequential")(
        times.astype(jnp.float32), mask.astype(jnp.bool_), states.astype(jnp.int8), group,
        *(value.astype(jnp.float32) for value in stats)))


def _require() -> None:
    if not available():
        raise RuntimeError("the tempjax C++ kernels are not available (not built, or "
                           "TEMPJAX_NATIVE=0); call tempjax._native.available() first")


def switched_off() -> bool:
    """Whether TEMPJAX_NATIVE selects the pure-JAX kernels (0, false, no or off)."""
    return os.environ.get("TEMPJAX_NATIVE", "").strip().lower() in ("0", "false", "no", "off")


def _load() -> bool:
    global _variant, _module
    if switched_off():
        return False
    try:
        baseline = _import(_BASELINE)
    except ImportError as error:
        warnings.warn(f"tempjax's C++ kernels are not built ({error}; the package was installed "
                      "without a C++ compiler?): the pure-JAX kernels run, slower on a CPU. "
                      "Reinstall tempjax where a C++ compiler is found to build them, or set "
                      "TEMPJAX_NATIVE=0 to select the pure-JAX kernels without this warning.",
                      RuntimeWarning, stacklevel=3)
        return False
    module = baseline
    # Best first; a variant the build could not compile is skipped. The CPU check runs in the
    # baseline module: a variant is imported only where this CPU runs its instructions.
    for name in baseline.cpu_variants():
        if name not in _VARIANTS:
            continue
        try:
            module = _import(_VARIANTS[name])
            break
        except ImportError as error:
            if "damaged" in str(error):
                warnings.warn(f"tempjax's {name} C++ kernels are not loaded ({error}); the "
                              "baseline kernels run", RuntimeWarning, stacklevel=3)
            continue
    for target in _TARGETS:
        _ffi.register_ffi_target(target, module.targets[target], platform="cpu")
    _variant = module.variant
    _module = module
    return True


def _import(name: str):
    """The extension module `name` of this package, imported only where its library file is
    whole: a truncated shared library would be mapped past its end and kill the process
    (SIGBUS) on first use, so a damaged one is an ImportError instead."""
    spec = importlib.util.find_spec(f"{__name__}.{name}")
    if spec is None or spec.origin is None:
        raise ImportError(f"No module named {__name__}.{name}")
    problem = _elf_damage(spec.origin)
    if problem:
        raise ImportError(f"{spec.origin} is damaged ({problem}); reinstall tempjax")
    return importlib.import_module(f"{__name__}.{name}")


def _elf_damage(path: str) -> str | None:
    """Why the ELF library at `path` cannot be whole (its headers reach past its end), or None
    (also for a file that is not a 64-bit little-endian ELF file, left to the loader)."""
    with open(path, "rb") as file:
        header = file.read(64)
        size = os.fstat(file.fileno()).st_size
        if len(header) >= 4 and header[:4] != b"\x7fELF":
            return None
        if len(header) < 64:
            return f"{size} bytes, shorter than an ELF header"
        if header[4:6] != b"\x02\x01":
            return None
        phoff, shoff = struct.unpack_from("<QQ", header, 32)
        phentsize, phnum, shentsize, shnum = struct.unpack_from("<HHHH", header, 54)
        if phoff + phnum * phentsize > size or shoff + shnum * shentsize > size:
            return f"{size} bytes, less than its headers declare"
        file.seek(phoff)
        table = file.read(phnum * phentsize)
        for index in range(phnum):
            kind, _, offset, _, _, filesz = struct.unpack_from("<IIQQQQ", table,
                                                               index * phentsize)
            if kind == 1 and offset + filesz > size:  # PT_LOAD
                return f"{size} bytes, less than its segment {index} needs ({offset + filesz})"
    return None
