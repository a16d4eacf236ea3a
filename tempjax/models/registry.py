"""Temporal models by name, for the command line and configuration files.

`build("fremen", order=2)` is `tj.models.fremen(order=2)`. A new model joins with one `register`
line below (or a `register(name, factory)` call from its own code).
"""
from __future__ import annotations

import inspect
from typing import Callable

from .base import TemporalModel
from .counting import static, sum, weighted_sum
from .fremen import fremen
from .histogram import time_histogram
from .periodic import periodic
from .persistence import persistence
from .sliding import sliding_average

_FACTORIES: dict[str, Callable[..., TemporalModel]] = {}


def register(name: str, factory: Callable[..., TemporalModel]) -> None:
    """Make `factory` (keyword parameters with defaults -> TemporalModel) buildable as `name`."""
    if name in _FACTORIES and _FACTORIES[name] is not factory:
        raise ValueError(f"a model named {name!r} is already registered")
    _FACTORIES[name] = factory


def names() -> list[str]:
    """The registered model names, in registration order."""
    return list(_FACTORIES)


def parameters(name: str) -> dict:
    """{parameter: default} of the model `name`."""
    signature = inspect.signature(_factory(name))
    return {parameter.name: parameter.default for parameter in signature.parameters.values()
            if parameter.kind in (parameter.POSITIONAL_OR_KEYWORD, parameter.KEYWORD_ONLY)}


def build(name: str, **params) -> TemporalModel:
    """The model `name` with `params` (the factory validates their values)."""
    accepted = parameters(name)
    unknown = sorted(set(params) - set(accepted))
    if unknown:
        raise TypeError(f"model {name!r} has no parameter {unknown[0]!r} (its parameters: "
                        f"{', '.join(accepted) or 'none'})")
    return _factory(name)(**params)


def _factory(name: str):
    try:
        return _FACTORIES[name]
    except KeyError:
        raise ValueError(f"unknown model {name!r}; choose from {', '.join(_FACTORIES)}") from None


register("static", static)
register("sum", sum)
register("weighted_sum", weighted_sum)
register("sliding_average", sliding_average)
register("persistence", persistence)
register("fremen", fremen)
register("periodic", periodic)
register("time_histogram", time_histogram)
