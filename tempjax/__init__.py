"""tempjax: temporally local maps for teach-and-repeat navigation, as JAX kernels."""
from . import datasets, evaluation, heading, models, repeat, strategies, vision
from .history import KEYPOINT_FIELDS, History, Observations
from .io import read_history, write_history
from .models import ModelState, TemporalModel, fit
from .repeat import Visits, replay, repeat_step

__version__ = "0.1.0"

__all__ = ["History", "Observations", "KEYPOINT_FIELDS", "ModelState", "TemporalModel", "fit",
           "datasets", "evaluation", "heading", "models", "strategies", "vision", "read_history",
           "write_history", "repeat", "Visits", "repeat_step", "replay",
           "__version__"]
