"""The model and the strategy from ROS parameters: stroll_bearnav's names, or tempjax's own.

stroll_bearnav's map preprocessor takes `stc_model_type` / `stc_model_param` and
`stc_strategy_type` / `stc_strategy_param`. Its names map onto tempjax's models and strategies:

    Sum (param unused)      -> sum             W_Sum  (param: w)   -> weighted_sum(w)
    Mov_Avg (param: tau s)  -> sliding_average Fremen (param: order) -> fremen(order)
    Dummy (param unused)    -> static
    Best (param: n)         -> n_best(n)       Quantile (param: p, the fraction dropped) -> quantile(p)
    Monte_Carlo (param: n)  -> monte_carlo(n)

An unknown name is an error (stroll_bearnav silently fell back to Sum and Best). tempjax's own
parameters reach every registered model: `model` (a registry name such as persistence or
periodic), `model_params` (a dictionary of its parameters; text values are read as the model's
command-line options read them) and `strategy` ('n_best:500', 'quantile:0.5', 'monte_carlo:250',
'all'); where given they take precedence over the stc_ ones.
"""
from __future__ import annotations

from typing import Any, Mapping, NamedTuple

from .. import strategies
from ..models import TemporalModel, registry

STC_MODELS = {"Sum": ("sum", None), "W_Sum": ("weighted_sum", "w"),
              "Mov_Avg": ("sliding_average", "tau"), "Fremen": ("fremen", "order"),
              "Dummy": ("static", None)}
STC_STRATEGIES = {"Best": "n_best", "Quantile": "quantile", "Monte_Carlo": "monte_carlo"}
# stroll_bearnav's defaults (its map preprocessor: Sum, Best 100).
DEFAULTS = {"stc_model_type": "Sum", "stc_model_param": 0.0, "stc_strategy_type": "Best",
            "stc_strategy_param": 100.0}


class Configuration(NamedTuple):
    """The model and the strategy of the node, and a description of both for its log."""

    model: TemporalModel
    strategy: strategies.Strategy
    description: str


def configuration(params: Mapping[str, Any]) -> Configuration:
    """The model and strategy that `params` (parameter name -> value) describe; ValueError
    naming the parameter for anything unusable."""
    params = {**DEFAULTS, **{k: v for k, v in params.items() if v is not None}}
    if params.get("model"):
        model, model_text = _own_model(params["model"], params.get("model_params") or {})
    else:
        model, model_text = _stc_model(params["stc_model_type"], params["stc_model_param"])
    if params.get("strategy"):
        try:
            strategy = strategies.parse(params["strategy"])
        except ValueError as error:
            raise ValueError(f"parameter strategy: {error}") from None
        strategy_text = str(params["strategy"])
    else:
        strategy, strategy_text = _stc_strategy(params["stc_strategy_type"],
                                                params["stc_strategy_param"])
    return Configuration(model, strategy, f"{model_text}, {strategy_text}")


def _stc_model(kind, param) -> tuple[TemporalModel, str]:
    if kind not in STC_MODELS:
        raise ValueError(f"parameter stc_model_type = {kind!r}: expected one of "
                         f"{', '.join(STC_MODELS)} (or parameter model with a tempjax model: "
                         f"{', '.join(registry.names())})")
    name, parameter = STC_MODELS[kind]
    if parameter is None:
        return registry.build(name), name
    value = _number("stc_model_param", param)
    if parameter == "order":
        if value != int(value):
            raise ValueError(f"parameter stc_model_param = {param!r}: the order of Fremen is an "
                             "integer")
        value = int(value)
    try:
        return registry.build(name, **{parameter: value}), f"{name}({parameter}={value:g})"
    except ValueError as error:
        raise ValueError(f"parameter stc_model_param = {param!r}: {error}") from None


def _own_model(name, given) -> tuple[TemporalModel, str]:
    if not isinstance(given, Mapping):
        raise ValueError(f"parameter model_params must be a dictionary, got {given!r}")
    try:
        spec = registry.spec(str(name))
    except ValueError as error:
        raise ValueError(f"parameter model: {error}") from None
    readers = {option.name: option.parse for option in spec.options}
    values = {}
    for key, value in given.items():
        if key not in registry.parameters(spec.name):
            raise ValueError(f"parameter model_params: model {spec.name!r} has no parameter "
                             f"{key!r} (its parameters: "
                             f"{', '.join(registry.parameters(spec.name)) or 'none'})")
        if isinstance(value, str) and key in readers:
            try:
                value = readers[key](value)
            except ValueError as error:
                raise ValueError(f"parameter model_params.{key} = {value!r}: {error}") from None
        values[key] = value
    try:
        model = registry.build(spec.name, **values)
    except (ValueError, TypeError) as error:
        raise ValueError(f"parameter model_params: {error}") from None
    text = ", ".join(f"{key}={value}" for key, value in values.items())
    return model, f"{spec.name}({text})"


def _stc_strategy(kind, param) -> tuple[strategies.Strategy, str]:
    if kind not in STC_STRATEGIES:
        raise ValueError(f"parameter stc_strategy_type = {kind!r}: expected one of "
                         f"{', '.join(STC_STRATEGIES)} (or parameter strategy, e.g. n_best:500)")
    name = STC_STRATEGIES[kind]
    value = _number("stc_strategy_param", param)
    if name != "quantile":
        if value != int(value):
            raise ValueError(f"parameter stc_strategy_param = {param!r}: {kind} takes a whole "
                             "number of features")
        value = int(value)
    try:
        return strategies.strategy(name, value), f"{name}:{value:g}"
    except ValueError as error:
        raise ValueError(f"parameter stc_strategy_param = {param!r}: {error}") from None


def _number(name: str, value) -> float:
    try:
        number = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"parameter {name} = {value!r} is not a number") from None
    if number != number or number in (float("inf"), float("-inf")):
        raise ValueError(f"parameter {name} = {value!r} is not finite")
    return number
