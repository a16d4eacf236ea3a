"""tempjax: temporally local maps for teach-and-repeat navigation, as JAX kernels.

Every part is imported on first use: the core (histories and their files, models, strategies,
heading, the repeat loop and its navigation metrics: `tempjax.History`, `tempjax.models`, ...)
and the harness (`vision`, `datasets`, `evaluation`, `plot`, ...), which needs OpenCV and the
optional extras. `import tempjax` itself loads no JAX, so that the command line answers `--help`
at once.
"""
import importlib

from . import _compilation_cache

_compilation_cache.enable()  # before the first compilation, so that every program is kept

__version__ = "0.1.0"

_CORE = ("heading", "models", "navigation", "repeat", "strategies")
# {name: the core module that defines it}
_NAMES = {"History": "history", "Observations": "history", "KEYPOINT_FIELDS": "history",
          "read_history": "io", "write_history": "io", "ModelState": "models",
          "TemporalModel": "models", "fit": "models", "Visits": "repeat", "replay": "repeat",
          "repeat_step": "repeat"}
_HARNESS = ("datasets", "distributed", "evaluation", "features", "plot", "store", "vision")

__all__ = ["History", "Observations", "KEYPOINT_FIELDS", "ModelState", "TemporalModel", "fit",
           "heading", "models", "navigation", "strategies", "read_history", "write_history",
           "repeat", "Visits", "repeat_step", "replay", "__version__", *_HARNESS]


def __getattr__(name: str):
    if name in _NAMES:
        value = getattr(importlib.import_module(f"{__name__}.{_NAMES[name]}"), name)
        globals()[name] = value
        return value
    if name in _CORE or name in _HARNESS:
        return importlib.import_module(f"{__name__}.{name}")
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__():
    return sorted(set(globals()) | set(_NAMES) | set(_CORE) | set(_HARNESS))
