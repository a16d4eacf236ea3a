"""tempjax: temporally local maps for teach-and-repeat navigation, as JAX kernels.

The core (histories and their files, models, strategies, heading, the repeat loop and its navigation
metrics) is imported here; the harness (`vision`, `datasets`, `evaluation`, `plot`), which needs OpenCV
and the optional extras, is imported on first use, e.g. `tempjax.evaluation`.
"""
import importlib

from . import _compilation_cache

_compilation_cache.enable()  # before the first compilation, so that every program is kept

from . import heading, models, navigation, repeat, strategies
from .history import KEYPOINT_FIELDS, History, Observations
from .io import read_history, write_history
from .models import ModelState, TemporalModel, fit
from .repeat import Visits, replay, repeat_step

__version__ = "0.1.0"

_HARNESS = ("datasets", "distributed", "evaluation", "features", "plot", "store", "vision")

__all__ = ["History", "Observations", "KEYPOINT_FIELDS", "ModelState", "TemporalModel", "fit",
           "heading", "models", "navigation", "strategies", "read_history", "write_history",
           "repeat", "Visits", "repeat_step", "replay", "__version__", *_HARNESS]


def __getattr__(name: str):
    if name in _HARNESS:
        return importlib.import_module(f"{__name__}.{name}")
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__():
    return sorted(set(globals()) | set(_HARNESS))
