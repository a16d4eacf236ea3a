"""Temporal models: optax-style NamedTuples of pure functions `init`, `update`, `predict`.

Every model module of this package declares itself (`registry.register(ModelSpec(...))`) and lists
its public names in `__all__`; the registry finds the modules, and their names are exported here
(`tj.models.fremen`, `tj.models.fremen_components`, ...).
"""
from . import registry
from .base import Clock, Kernel, ModelState, TemporalModel, fit, make_model

_MODEL_EXPORTS = registry.exports()
globals().update(_MODEL_EXPORTS)

__all__ = ["Clock", "Kernel", "ModelState", "TemporalModel", "fit", "make_model", "registry",
           *_MODEL_EXPORTS]
