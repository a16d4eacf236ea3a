"""Special functions in float32, fast and accurate where the library ones are slow or unsafe.

jax.scipy.special.exp1 evaluates a long series and underflows to 0 beyond x ~ 100 in float32; the
persistence filter needs log E1 for arguments from 1e-9 to 1e9, so it is computed here in log space.
"""
from __future__ import annotations

import math

import jax.numpy as jnp

EULER_GAMMA = 0.5772156649015329

# Ein(x) = E1(x) + gamma + ln x = sum_k (-1)^(k+1) x^k / (k k!); 14 terms reach float32 precision
# for x <= 1 (the first term left out is 1 / (15 * 15!) ~ 5e-14).
_EIN = tuple((-1) ** (k + 1) / (k * math.factorial(k)) for k in range(1, 15))

# x e^x E1(x) ~ P(1/x) / Q(1/x) for x >= 1, |error| < 2e-8 (Abramowitz & Stegun 5.1.56, a rational
# approximation of the continued fraction of E1); written in u = 1/x so that no power overflows.
_NUMERATOR = (1.0, 8.5733287401, 18.0590169730, 8.6347608925, 0.2677737343)
_DENOMINATOR = (1.0, 9.5733223454, 25.6329561486, 21.0996530827, 3.9584969228)


def _horner(coefficients, x):
    total = jnp.full_like(x, coefficients[-1])
    for c in reversed(coefficients[:-1]):
        total = total * x + c
    return total


def log_e1(x, log_x=None):
    """log E1(x) for x > 0 (float32, absolute error < 1e-6 plus the rounding of ~|log E1(x)|).

    Series for x <= 1; for x > 1 the asymptotic form E1(x) = e^-x / x * P/Q in log space, which
    never underflows (E1(100) ~ 4e-46 is below the float32 range, its log is -104.6).
    log E1(0) = +inf. One logarithm serves both branches; `log_x`, if the caller has it, saves one.
    """
    x = jnp.asarray(x, jnp.float32)
    log_x = jnp.log(x) if log_x is None else log_x
    small = x <= 1.0
    below = jnp.minimum(x, 1.0)
    series = -EULER_GAMMA - jnp.minimum(log_x, 0.0) + below * _horner(_EIN, below)
    u = 1.0 / jnp.maximum(x, 1.0)
    ratio = _horner(_NUMERATOR, u) / _horner(_DENOMINATOR, u)
    return jnp.log(jnp.where(small, series, ratio)) + jnp.where(small, 0.0, -x - log_x)


def log1mexp(x):
    """log(1 - e^x) for x <= 0 (-inf at 0), to an absolute error of a float32 rounding.

    One expm1 serves the whole range: where e^x is small, 1 - e^x rounds to nearly 1 and its log
    keeps an absolute error below 1e-7, which is what sums of log-probabilities need.
    """
    return jnp.log(-jnp.expm1(jnp.minimum(x, 0.0)))
