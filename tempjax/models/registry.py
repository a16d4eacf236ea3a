"""Temporal models by name: one `ModelSpec` per model, declared by the model's own module.

Every module of this package (except `base`, this one and private `_` modules) is a model module:
it ends with `register(ModelSpec(...))` for each model it defines, and `discover` imports every
such module. `tempjax.models` (the modules' `__all__`), the command line (`tempjax predict/select
--model NAME` and its options) and the shared contract suite (tests/test_model_contract.py,
`examples()`) are all derived from these specs, so a new model is one new file.

`build("fremen", order=2)` is `tj.models.fremen(order=2)`.
"""
from __future__ import annotations

import importlib
import inspect
import math
import pkgutil
from types import ModuleType
from typing import Any, Callable, Mapping, NamedTuple

from .base import TemporalModel

# Modules of the package that are not models.
_NOT_MODELS = frozenset({"base", "registry"})


class Option(NamedTuple):
    """A command-line option of a model: `--name VALUE` (underscores as dashes), VALUE read by
    `parse` (text -> the constructor's value; a ValueError says what was expected)."""

    name: str
    parse: Callable[[str], Any]
    help: str


class ModelSpec(NamedTuple):
    """Everything the library, the command line and the contract suite need to know of a model.

    name: the registry and `--model` name. build: the constructor (keyword parameters with
    defaults -> TemporalModel). options: one `Option` per constructor parameter the command line
    sets. examples: {variant name: keyword parameters} the contract suite tests (default: the
    defaults, under `name`); variant names are unique across the registry. invalid: keyword
    parameter sets (added to each example's) that the constructor must refuse with ValueError.
    tolerance: absolute tolerance of the contract's agreement checks (batch against incremental,
    layouts, padding, clocks).
    """

    name: str
    build: Callable[..., TemporalModel]
    options: tuple = ()
    examples: Mapping[str, dict] | None = None
    invalid: tuple = ()
    tolerance: float = 1e-5


class Example(NamedTuple):
    """A variant of a model for the contract suite."""

    name: str
    spec: ModelSpec
    params: dict

    def build(self, **overrides) -> TemporalModel:
        return self.spec.build(**{**self.params, **overrides})

    @property
    def invalid(self) -> tuple:
        return self.spec.invalid

    @property
    def tolerance(self) -> float:
        return self.spec.tolerance


_SPECS: dict[str, ModelSpec] = {}
_DISCOVERED: list[ModuleType] = []
_discovering = False


def register(spec: ModelSpec) -> ModelSpec:
    """Add `spec` to the registry (checked: its options and parameter sets name constructor
    parameters, its names are free); returns it with its examples filled in."""
    if not isinstance(spec, ModelSpec):
        raise TypeError(f"spec must be a ModelSpec, got {type(spec).__name__}")
    if not isinstance(spec.name, str) or not spec.name.isidentifier():
        raise ValueError(f"spec.name must be an identifier, got {spec.name!r}")
    if not callable(spec.build):
        raise TypeError(f"spec.build of {spec.name!r} must be callable, got {spec.build!r}")
    accepted = _keywords(spec.build)
    where = f"model {spec.name!r}"
    options = tuple(spec.options)
    for option in options:
        if not isinstance(option, Option):
            raise TypeError(f"spec.options of {where} must hold Options, got {option!r}")
        if option.name not in accepted:
            raise ValueError(f"option {option.name!r} of {where} is not a parameter of its "
                             f"constructor ({', '.join(accepted) or 'none'})")
        if not callable(option.parse):
            raise TypeError(f"option {option.name!r} of {where}: parse must be callable")
    names = [option.name for option in options]
    if len(set(names)) < len(names):
        raise ValueError(f"spec.options of {where} repeat an option: {names}")
    examples = {spec.name: {}} if spec.examples is None else dict(spec.examples)
    if not examples:
        raise ValueError(f"spec.examples of {where} is empty: the contract suite needs one")
    for variant, params in examples.items():
        _check_params(f"spec.examples[{variant!r}] of {where}", params, accepted)
    for index, params in enumerate(spec.invalid):
        _check_params(f"spec.invalid[{index}] of {where}", params, accepted)
    if not (isinstance(spec.tolerance, (int, float)) and math.isfinite(spec.tolerance)
            and spec.tolerance > 0):
        raise ValueError(f"spec.tolerance of {where} must be finite and > 0, got "
                         f"{spec.tolerance!r}")
    spec = spec._replace(options=options, examples=examples, invalid=tuple(spec.invalid))
    previous = _SPECS.get(spec.name)
    if previous is not None and not _same_definition(previous.build, spec.build):
        raise ValueError(f"a model named {spec.name!r} is already registered (by "
                         f"{previous.build.__module__})")
    taken = {variant: other.name for other in _SPECS.values() if other.name != spec.name
             for variant in other.examples}
    for variant in examples:
        if variant in taken:
            raise ValueError(f"example {variant!r} of {where} is already an example of model "
                             f"{taken[variant]!r}")
    _SPECS[spec.name] = spec
    return spec


def discover() -> list[ModuleType]:
    """Import every model module of the package (once); returns them in name order, the same
    in every process."""
    global _discovering
    if not _DISCOVERED and not _discovering:
        _discovering = True  # a model module that asks the registry while loading sees no loop
        try:
            package = importlib.import_module(__package__)
            found = sorted(info.name for info in pkgutil.iter_modules(package.__path__)
                           if info.name not in _NOT_MODELS and not info.name.startswith("_"))
            modules = [importlib.import_module(f"{__package__}.{name}") for name in found]
        finally:
            _discovering = False
        _DISCOVERED.extend(modules)
    return list(_DISCOVERED)


def exports() -> dict:
    """{name: object} of the public names (`__all__`) of every model module."""
    public: dict = {}
    for module in discover():
        for name in getattr(module, "__all__", ()):
            value = getattr(module, name)
            if name in public and public[name] is not value:
                raise ImportError(f"{module.__name__} and another model module both export "
                                  f"{name!r}")
            public[name] = value
    return public


def specs() -> list[ModelSpec]:
    """Every registered model, by module name, then in its module's order."""
    discover()
    return list(_SPECS.values())


def names() -> list[str]:
    """The registered model names."""
    return [spec.name for spec in specs()]


def spec(name: str) -> ModelSpec:
    """The ModelSpec of the model `name`."""
    discover()
    try:
        return _SPECS[name]
    except KeyError:
        raise ValueError(f"unknown model {name!r}; choose from {', '.join(_SPECS)}") from None


def examples() -> list[Example]:
    """Every variant of every model, for the contract suite."""
    return [Example(variant, entry, dict(params)) for entry in specs()
            for variant, params in entry.examples.items()]


def parameters(name: str) -> dict:
    """{parameter: default} of the model `name`."""
    return _keywords(spec(name).build)


def build(name: str, **params) -> TemporalModel:
    """The model `name` with `params` (the constructor validates their values)."""
    accepted = parameters(name)
    unknown = sorted(set(params) - set(accepted))
    if unknown:
        raise TypeError(f"model {name!r} has no parameter {unknown[0]!r} (its parameters: "
                        f"{', '.join(accepted) or 'none'})")
    return spec(name).build(**params)


# -- readers of option values (text -> value; a ValueError says what was expected) -------------


def integer(text: str) -> int:
    try:
        return int(text.strip())
    except ValueError:
        raise ValueError("expected a number (an integer)") from None


def number(text: str) -> float:
    try:
        return float(text.strip())
    except ValueError:
        raise ValueError("expected a number") from None


def numbers(text: str) -> tuple:
    """Comma-separated numbers (one number is a list of one)."""
    try:
        return tuple(float(part.strip()) for part in text.split(","))
    except ValueError:
        raise ValueError("expected comma-separated numbers") from None


def number_or_numbers(text: str):
    """A number, or comma-separated numbers (e.g. one per feature)."""
    if "," in text:
        return numbers(text)
    try:
        return number(text)
    except ValueError:
        raise ValueError("expected a number or comma-separated numbers") from None


def flag(text: str) -> bool:
    """true/false, yes/no, on/off or 1/0, in any case."""
    value = text.strip().lower()
    if value in ("true", "yes", "on", "1"):
        return True
    if value in ("false", "no", "off", "0"):
        return False
    raise ValueError("expected true/false, yes/no, on/off or 1/0")


def or_none(parse: Callable[[str], Any]) -> Callable[[str], Any]:
    """`parse`, or None for the text 'none'."""
    def parse_or_none(text: str):
        if text.strip().lower() == "none":
            return None
        try:
            return parse(text)
        except ValueError as error:
            raise ValueError(f"{error} or 'none'") from None
    parse_or_none.__name__ = f"or_none({getattr(parse, '__name__', 'parse')})"
    return parse_or_none


# -- helpers -----------------------------------------------------------------------------------


def _keywords(function) -> dict:
    signature = inspect.signature(function)
    return {parameter.name: parameter.default for parameter in signature.parameters.values()
            if parameter.kind in (parameter.POSITIONAL_OR_KEYWORD, parameter.KEYWORD_ONLY)}


def _check_params(where: str, params, accepted: dict) -> None:
    if not isinstance(params, Mapping):
        raise TypeError(f"{where} must be a dict of keyword parameters, got {params!r}")
    unknown = sorted(set(params) - set(accepted))
    if unknown:
        raise ValueError(f"{where} sets {unknown[0]!r}, which is not a parameter of the "
                         f"constructor ({', '.join(accepted) or 'none'})")


def _same_definition(first, second) -> bool:
    # A module imported again (importlib.reload) registers new objects for the same definition.
    return first is second or (
        getattr(first, "__module__", None) == getattr(second, "__module__", None)
        and getattr(first, "__qualname__", None) == getattr(second, "__qualname__", None))
