"""Phases on the device: exact reduction of a time modulo a period, then a fast float32 phasor.

`2 pi t / P` is never formed from a large `t`: the kernels reduce `t` modulo `P` first, in a way
that is exact for the float32 offsets they see (integer periods and offsets below 2**24 s give the
exact remainder), so float32 trigonometry only ever sees angles in [-pi, pi].
"""
from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

# Minimax coefficients of cos and of sin(x) / x in x^2 on [-1.02 pi, 1.02 pi] (a little past pi,
# where a reduced angle may land): approximation errors 1.4e-8 and 7.7e-8, below float32 rounding.
_COS = (1.0, -0.49999985, 0.04166645, -0.001388763, 2.476617e-05, -2.7042876e-07, 1.7114207e-09)
_SIN = (0.99999994, -0.16666612, 0.008332706, -0.00019814892, 2.7053175e-06, -2.0542462e-08)


class PeriodTable(NamedTuple):
    """float32 constants of candidate periods P (any shape, usually [K]).

    whole: round(P); fraction: P - round(P) (0 for integer periods); inverse: 1 / P;
    frequency: 2 pi / P (rad/s).
    """

    whole: np.ndarray
    fraction: np.ndarray
    inverse: np.ndarray
    frequency: np.ndarray


def period_table(periods) -> PeriodTable:
    """The constants of `periods` (seconds, float64), rounded once each to float32."""
    periods = np.asarray(periods, np.float64)
    whole = np.round(periods).astype(np.float32)
    return PeriodTable(whole, (periods - whole.astype(np.float64)).astype(np.float32),
                       (1.0 / periods).astype(np.float32),
                       (2.0 * np.pi / periods).astype(np.float32))


def take(table: PeriodTable, index) -> PeriodTable:
    """The table of the periods `index` selects (a gather on every field)."""
    return PeriodTable(*(jnp.asarray(field)[index] for field in table))


def reduced_angle(offsets, table: PeriodTable):
    """2 pi (offsets mod P) / P as an angle in about [-pi, pi]; `offsets` broadcast against the
    table.

    `turns * whole` is an exact float32 product while it stays below 2**24, so the remainder is
    exact for integer periods; the fractional part of a period adds one small, accurate correction
    (left out where the table's periods are all integers).
    """
    turns = jnp.round(offsets * table.inverse)
    rest = offsets - turns * table.whole
    if not (isinstance(table.fraction, np.ndarray) and not table.fraction.any()):
        rest = rest - turns * table.fraction
    return rest * table.frequency


def cosine(angle):
    """cos of angles in about [-pi, pi], to ~5e-7: one polynomial in angle^2."""
    return _horner(_COS, angle * angle)


def sine(angle):
    """sin of angles in about [-pi, pi], to ~7e-7: angle times one polynomial in angle^2."""
    return angle * _horner(_SIN, angle * angle)


def unit_phasor(angle):
    """(cos, sin) of angles in about [-pi, pi], to ~7e-7 (the square of the angle is shared).

    Separate polynomials rather than a joint recurrence, so that a kernel needing only one of them
    (XLA evaluates every output of a fusion on its own) pays for that one alone; XLA's CPU sin and
    cos cost several times as much, and the kernels evaluate one phasor per observation and period.
    """
    return cosine(angle), sine(angle)


def _horner(coefficients, x):
    value = coefficients[-1]
    for coefficient in coefficients[-2::-1]:
        value = value * x + coefficient
    return value
