"""JAX's persistent compilation cache in tempjax's cache folder: a later process loads the
programs an earlier one compiled (the same shapes, jax, jaxlib and flags) instead of compiling
them again.

Turned on by `import tempjax` unless JAX's cache is configured already (the user's folder then
serves) or $TEMPJAX_COMPILATION_CACHE is 0 or empty. A cache holds executables that are loaded
into the process, so it is used only in a folder no other user can write.
"""
from __future__ import annotations

import os
import sys
import warnings
from pathlib import Path

from ._cache import check_private, default_cache_folder

ENVIRONMENT = "TEMPJAX_COMPILATION_CACHE"
# Every program is kept: most of tempjax's compile in well under JAX's default second, and many
# small ones (a model's fit, its predict, the eager slicing of scores) add up on a first call.
MIN_COMPILE_SECONDS = 0.0
MIN_ENTRY_BYTES = -1  # any size (0 would leave the floor to JAX's platform default)

_decided = False
_folder: Path | None = None


def folder() -> Path:
    """The folder tempjax keeps JAX's compiled programs in: <cache folder>/xla."""
    return default_cache_folder() / "xla"


def enable() -> Path | None:
    """Point JAX's persistent compilation cache at `folder()`, once per process; the folder, or
    None where tempjax leaves the cache alone (configured by the user, opted out) or cannot use
    it (a folder that cannot be made, or that another user can write: a warning says why)."""
    global _decided, _folder
    if _decided:
        return _folder
    _decided = True
    if os.environ.get(ENVIRONMENT, "1").strip() in ("", "0"):
        return None
    if _configured():
        return None
    target = folder()
    try:
        # The folders above tempjax's (~/.cache on a fresh install) are made as `mkdir -p`
        # makes them; tempjax's own are the user's alone.
        target.parent.mkdir(mode=0o700, parents=True, exist_ok=True)
        target.mkdir(mode=0o700, exist_ok=True)
        check_private(target)
    except (OSError, ValueError) as error:
        warnings.warn(f"tempjax runs without JAX's persistent compilation cache: {error} (set "
                      f"{ENVIRONMENT}=0 to run without it and without this warning)",
                      RuntimeWarning, stacklevel=2)
        return None
    _set({"jax_compilation_cache_dir": str(target),
          "jax_persistent_cache_min_compile_time_secs": MIN_COMPILE_SECONDS,
          "jax_persistent_cache_min_entry_size_bytes": MIN_ENTRY_BYTES})
    _folder = target
    return target


# `import tempjax` loads no JAX (the command line parses without it): before JAX is loaded, its
# settings are read from the environment, where JAX reads them when it is.


def _configured() -> bool:
    """Whether JAX's cache is configured already (a folder, or turned off)."""
    if "jax" in sys.modules:
        import jax

        return bool(jax.config.jax_compilation_cache_dir
                    or not jax.config.jax_enable_compilation_cache)
    return bool(os.environ.get("JAX_COMPILATION_CACHE_DIR")) or os.environ.get(
        "JAX_ENABLE_COMPILATION_CACHE", "true").strip().lower() in ("0", "false", "no", "off")


def _set(settings: dict) -> None:
    if "jax" in sys.modules:
        import jax

        for name, value in settings.items():
            jax.config.update(name, value)
    else:
        os.environ.update({name.upper(): str(value) for name, value in settings.items()})
