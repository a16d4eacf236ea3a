"""C++ CPU kernels, called from compiled JAX code through the XLA FFI, for the passes XLA:CPU
runs far below memory speed: the sliding average's per-map weighted sum (a gather fused into a
reduction), the histogram vote (a scatter-add), the strategies' per-map selection and sizes, and
the Monte-Carlo keys (jax.random's threefry bits, a loop of 20 rounds, and their logarithms).

The kernels are compiled on first use with the machine's C++ compiler (`$CXX`, else c++, g++ or
clang++), for its CPU, against the FFI headers of the installed jaxlib, into
`<tempjax cache>/native/`, and reused while the source, jaxlib, the compiler and the CPU stay the
same. Where that fails (a warning says why) or `TEMPJAX_NATIVE=0`, `available()` is False and the
callers run their pure-JAX kernels instead: the same results up to float32 rounding, slower on a
CPU. Other platforms (GPUs) always run the pure-JAX kernels.
"""
from __future__ import annotations

import ctypes
import hashlib
import os
import platform
import shutil
import subprocess
import tempfile
import threading
import warnings
from importlib import resources
from pathlib import Path

import jax
import jax.numpy as jnp
import jaxlib
import numpy as np

from .._cache import default_cache_folder

_SOURCE = "kernels.cc"
_TARGETS = ("tempjax_weighted_by_group", "tempjax_vote", "tempjax_keep", "tempjax_keep_f32",
            "tempjax_monte_carlo_keys", "tempjax_segment_sizes")
_COMPILERS = ("c++", "g++", "clang++")
_lock = threading.Lock()
_loaded: bool | None = None


def available() -> bool:
    """Whether the C++ kernels are compiled and registered (compiles them on the first call)."""
    global _loaded
    with _lock:
        if _loaded is None:
            _loaded = _load()
    return _loaded


def weighted_by_group(weights: jax.Array, group: jax.Array, states: jax.Array) -> jax.Array:
    """sum_t weights[group[f], t] * states[f, t]: [F] float32. weights [M, T] float32, group [F]
    int32 in [0, M), states [F, T] int8."""
    _require()
    result = jax.ShapeDtypeStruct(group.shape, jnp.float32)
    return jax.ffi.ffi_call("tempjax_weighted_by_group", result, vmap_method="sequential")(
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
    call = jax.ffi.ffi_call("tempjax_vote", results, vmap_method="sequential")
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
    return jax.ffi.ffi_call(target, result, vmap_method="sequential")(
        keys, segment.astype(jnp.int32), want.astype(jnp.int32), sizes.astype(jnp.int32),
        jnp.asarray(listed, jnp.bool_), jnp.asarray(ties, jnp.bool_))


def monte_carlo_keys(values: jax.Array, segment: jax.Array, sizes: jax.Array,
                     listed: jax.Array, key_data: jax.Array, width: int, noise_width: int,
                     eps: float) -> jax.Array:
    """[N] float32 Monte-Carlo keys of `tempjax.strategies._perturbed`, bit for bit, for values [N]
    in rows of `width` whose noise is drawn for rows of `noise_width`, a threefry2x32 key given as
    its two uint32 words `key_data` (jax_threefry_partitionable on, JAX's default), and segment,
    sizes and listed as for `keep`."""
    _require()
    result = jax.ShapeDtypeStruct(values.shape, jnp.float32)
    return jax.ffi.ffi_call("tempjax_monte_carlo_keys", result, vmap_method="sequential")(
        values.astype(jnp.float32), segment.astype(jnp.int32), sizes.astype(jnp.int32),
        jnp.asarray(listed, jnp.bool_), key_data.astype(jnp.uint32), width=np.int64(width),
        noise_width=np.int64(noise_width), eps=np.float32(eps))


def segment_sizes(segment: jax.Array, count: int):
    """(sizes [count] int32: the features of every segment, ids outside [0, count) not counted;
    listed: a bool scalar, whether the ids never decrease) of segment ids [N] int32."""
    _require()
    results = (jax.ShapeDtypeStruct((count,), jnp.int32), jax.ShapeDtypeStruct((), jnp.bool_))
    return jax.ffi.ffi_call("tempjax_segment_sizes", results, vmap_method="sequential")(
        segment.astype(jnp.int32))


def _require() -> None:
    if not available():
        raise RuntimeError("the tempjax C++ kernels are not available on this machine (see the "
                           "warning above); call tempjax._native.available() first")


def _load() -> bool:
    if os.environ.get("TEMPJAX_NATIVE", "").strip().lower() in ("0", "false", "no", "off"):
        return False
    try:
        library = ctypes.cdll.LoadLibrary(str(_compiled()))
        for name in _TARGETS:
            jax.ffi.register_ffi_target(name, jax.ffi.pycapsule(getattr(library, name)),
                                        platform="cpu")
    except (OSError, RuntimeError, ValueError, AttributeError, subprocess.SubprocessError) as error:
        warnings.warn(f"tempjax runs its pure-JAX kernels, slower on a CPU, because its C++ "
                      f"kernels could not be built: {error} (TEMPJAX_NATIVE=0 silences this)",
                      RuntimeWarning, stacklevel=3)
        return False
    return True


def _compiled() -> Path:
    """The shared library for this machine, compiled if it is not in the cache yet."""
    source = resources.files(__package__).joinpath(_SOURCE).read_bytes()
    compiler = os.environ.get("CXX") or next(filter(None, map(shutil.which, _COMPILERS)), None)
    if not compiler:
        raise OSError(f"no C++ compiler found (tried {', '.join(_COMPILERS)}; set CXX)")
    version = subprocess.run([compiler, "--version"], capture_output=True, text=True,
                             timeout=60).stdout
    # No floating-point traps: lets the compiler vectorise conditional float code.
    flags = ["-O3", "-fno-trapping-math", "-std=c++17", "-shared", "-fPIC", "-w", "-I",
             jax.ffi.include_dir()]
    digest = hashlib.sha256()
    for part in (source, jaxlib.__version__, compiler, version, " ".join(flags),
                 _cpu_identity()):
        digest.update(part if isinstance(part, bytes) else part.encode())
    folder = default_cache_folder() / "native"
    library = folder / f"kernels-{digest.hexdigest()[:16]}.so"
    if library.exists():
        return library
    folder.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=folder) as scratch:
        source_path = Path(scratch) / _SOURCE
        source_path.write_bytes(source)
        output = Path(scratch) / library.name
        errors = ""
        # Tuned for this CPU where the compiler can (with full-width vectors where it has
        # AVX-512: the Monte-Carlo keys take a fifth less time); else for the architecture's
        # baseline.
        for tuning in (["-march=native", "-mprefer-vector-width=512"], ["-march=native"], []):
            built = subprocess.run([compiler, *tuning, *flags, str(source_path), "-o", str(output)],
                                   capture_output=True, text=True, timeout=600)
            if built.returncode == 0:
                os.replace(output, library)
                return library
            errors = built.stderr.strip()[-2000:]
        raise RuntimeError(f"{compiler} failed on {_SOURCE}: {errors}")


def _cpu_identity() -> str:
    """What -march=native compiles for: the CPU's model and feature flags."""
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return platform.machine() + platform.processor()
    lines = [line for line in text.splitlines() if line.startswith(("model name", "flags",
                                                                     "Features", "CPU part"))]
    return platform.machine() + "\n".join(sorted(set(lines)))
