"""Temporal models: optax-style NamedTuples of pure functions `init`, `update`, `predict`."""
from .base import Kernel, ModelState, TemporalModel, fit, make_model
from .counting import static, sum, weighted_sum
from .fremen import (FremenComponents, OrderErrors, fremen, fremen_components, fremen_fit_predict,
                     fremen_order_errors, fremen_spectrum)
from .histogram import time_histogram
from .periodic import periodic
from .persistence import persistence
from .sliding import sliding_average
from . import registry  # noqa: E402 - after the models it names

__all__ = ["Kernel", "ModelState", "TemporalModel", "fit", "make_model", "static", "sum",
           "weighted_sum", "sliding_average", "persistence", "fremen", "fremen_components",
           "fremen_spectrum", "fremen_fit_predict", "fremen_order_errors", "FremenComponents",
           "OrderErrors", "periodic", "time_histogram"]
