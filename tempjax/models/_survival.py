"""Survival priors of the emergence / mixture filters and Perpetua: exponential, log-normal, Weibull.

A prior is a mixture of K components of one family, P(T - t0 > u) = S_k(u) for component k with
weight pi_k. Its parameters are scalars (one component), [K] (K components shared by all
features) or [F, K] (per feature). `log_survival` is the clipped log S of Saavedra-Ruiz et al.'s
Perpetua, so that the filters built on it reproduce theirs: log S is kept in
[ln 1e-10, ln 0.999999], hence S(0) = 0.999999 and no probability reaches 0 or 1.
"""
from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
import numpy as np
from jax.scipy.stats import norm

from .. import _checks

__all__ = ["SurvivalPrior", "exponential_prior", "lognormal_prior", "weibull_prior"]

LOG_LOW = np.float32(np.log(np.float32(1e-10)))   # the clip bounds of log S and of probabilities
LOG_HIGH = np.float32(np.log(np.float32(0.999999)))
P_LOW = np.float32(np.exp(LOG_LOW))
P_HIGH = np.float32(0.999999)
_LOG_FLOAT32_MAX = np.float32(np.log(np.finfo(np.float32).max))

# family -> the names of its two parameters (exponential has one; its second is unused).
FAMILIES = {"exponential": ("rate", None), "lognormal": ("log_mean", "log_std"),
            "weibull": ("shape", "scale")}


class SurvivalPrior(NamedTuple):
    """A K-component survival prior: `family`, its parameters `first`, `second` and the mixing
    `weights`, float64 arrays of one shape, [K] or [F, K] (validated by the constructors).

    exponential: first = rate (1/s). lognormal: first = mean, second = standard deviation of
    ln(lifetime / 1 s). weibull: first = shape k, second = scale (s).
    """

    family: str
    first: np.ndarray
    second: np.ndarray
    weights: np.ndarray

    @property
    def num_components(self) -> int:
        return self.first.shape[-1]

    @property
    def num_features(self) -> int | None:
        """F for per-feature parameters, else None."""
        return self.first.shape[0] if self.first.ndim == 2 else None

    def arrays(self, num_features: int, padded: int) -> tuple[np.ndarray, ...]:
        """(first, second, weights) as float32 [padded, K]; padded features copy feature 0."""
        if self.num_features is not None:
            _checks.check_same("num_features", num_features, "the prior's number of features",
                               self.num_features)
        arrays = []
        for values in (self.first, self.second, self.weights):
            values = np.broadcast_to(values, (num_features, self.num_components))
            padding = np.broadcast_to(values[:1], (padded - num_features, self.num_components))
            arrays.append(np.concatenate([values, padding]).astype(np.float32))
        return tuple(arrays)


def exponential_prior(rate, weights=None) -> SurvivalPrior:
    """S(u) = exp(-rate u); rate (1/s) > 0: a scalar, [K] components or [F, K]."""
    return _prior("exponential", {"rate": (rate, _positive)}, weights)


def lognormal_prior(log_mean, log_std, weights=None) -> SurvivalPrior:
    """S(u) = 1 - Phi((ln u - log_mean) / log_std); log_std > 0."""
    return _prior("lognormal", {"log_mean": (log_mean, _finite), "log_std": (log_std, _positive)},
                  weights)


def weibull_prior(shape, scale, weights=None) -> SurvivalPrior:
    """S(u) = exp(-(u / scale) ** shape); shape > 0, scale (s) > 0."""
    return _prior("weibull", {"shape": (shape, _positive), "scale": (scale, _positive)}, weights)


def log_survival(family: str, elapsed, first, second):
    """Clipped log S(elapsed) (float32, broadcast); `family` is static."""
    if family == "exponential":
        value = -first * elapsed
    elif family == "lognormal":
        value = norm.logsf((jnp.log(elapsed) - first) / second)
    else:
        tiny = jnp.float32(1e-10)
        log_ratio = jnp.log(elapsed + tiny) - jnp.log(second + tiny)
        value = -jnp.exp(jnp.clip(first * log_ratio, -_LOG_FLOAT32_MAX, _LOG_FLOAT32_MAX))
    return jnp.clip(value, LOG_LOW, LOG_HIGH)


def check_family(family) -> str:
    if family not in FAMILIES:
        raise ValueError(f"prior family = {family!r} must be one of {', '.join(FAMILIES)}")
    return family


def as_prior(name: str, prior) -> SurvivalPrior:
    if not isinstance(prior, SurvivalPrior):
        raise TypeError(f"{name} must be a SurvivalPrior (tj.models.exponential_prior, "
                        f"lognormal_prior or weibull_prior), got {type(prior).__name__}")
    return prior


def _finite(values: np.ndarray) -> np.ndarray:
    return np.isfinite(values)


def _positive(values: np.ndarray) -> np.ndarray:
    return np.isfinite(values) & (values > 0)


def _probability(values: np.ndarray) -> np.ndarray:
    return (values >= 0) & (values <= 1)


_RULES = {_finite: "finite", _positive: "finite and > 0", _probability: "in [0, 1]"}


def _array(name: str, value, valid) -> np.ndarray:
    array = _checks.as_numeric(name, value).astype(np.float64)
    if array.ndim > 2:
        raise ValueError(f"{name} must be a scalar, [components] or [features, components], got "
                         f"shape {array.shape}")
    bad = ~valid(array)
    if bad.any():
        flat = int(np.flatnonzero(bad)[0])
        raise ValueError(f"{name}{_checks._index(flat, array.shape)} = "
                         f"{array.flat[flat].item()!r} must be {_RULES[valid]}")
    return np.atleast_1d(array)


def _prior(family: str, parameters: dict, weights) -> SurvivalPrior:
    arrays = {name: _array(name, value, valid) for name, (value, valid) in parameters.items()}
    if weights is not None:
        arrays["weights"] = _array("weights", weights, _probability)
    try:
        shape = np.broadcast_shapes(*(array.shape for array in arrays.values()))
    except ValueError:
        shapes = {name: array.shape for name, array in arrays.items()}
        raise ValueError(f"the prior's parameters must have one shape, got {shapes}") from None
    if "weights" not in arrays:
        arrays["weights"] = np.full(shape, 1.0 / shape[-1])
    arrays = {name: np.broadcast_to(array, shape) for name, array in arrays.items()}
    totals = arrays["weights"].sum(axis=-1)
    bad = np.flatnonzero(np.abs(totals - 1.0) > 1e-5)
    if bad.size:
        index = "" if totals.ndim == 0 else f"[{bad[0]}]"
        raise ValueError(f"weights{index} sum to {float(np.ravel(totals)[bad[0]])!r}, must sum "
                         "to 1")
    first_name, second_name = FAMILIES[family]
    first = arrays[first_name]
    second = np.zeros(shape) if second_name is None else arrays[second_name]
    return SurvivalPrior(family, first, second, arrays["weights"])
