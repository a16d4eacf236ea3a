"""Temporal models: optax-style NamedTuples of pure functions `init`, `update`, `predict`."""
from .base import Kernel, ModelState, TemporalModel, fit, make_model
from .counting import static, sum, weighted_sum
from .persistence import persistence
from .sliding import sliding_average

__all__ = ["Kernel", "ModelState", "TemporalModel", "fit", "make_model", "static", "sum",
           "weighted_sum", "sliding_average", "persistence"]
