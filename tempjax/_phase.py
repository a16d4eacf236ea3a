"""Phases on the device: exact reduction of a time modulo a period, then a fast float32 phasor.

`2 pi t / P` is never formed from a large `t`: the kernels reduce `t` modulo `P` first, in a way
that is exact for the float32 offsets they see (integer periods and offsets below 2**24 s give the
exact remainder), so float32 trigonometry only ever sees angles in [-pi, pi].
"""
from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

# Minimax coefficients of sin and cos on [-pi/4, pi/4] (Cephes sinf/cosf, float32 accurate).
_SIN = (-1.6666654611e-1, 8.3321608736e-3, -1.9515295891e-4)
_COS = (4.166664568298827e-2, -1.388731625493765e-3, 2.443315711809948e-5)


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
    exact for integer periods; the fractional part of a period adds one small, accurate correction.
    """
    turns = jnp.floor(offsets * table.inverse + 0.5)
    rest = (offsets - turns * table.whole) - turns * table.fraction
    return rest * table.frequency


def unit_phasor(angle):
    """(cos, sin) of angles in about [-pi, pi], to ~1e-6.

    Polynomials on a quarter of the angle, squared twice as complex numbers: the XLA CPU sin and cos
    cost about four times as much and the kernels evaluate one phasor per observation and period.
    """
    x = angle * 0.25
    z = x * x
    sin = x + x * z * (_SIN[0] + z * (_SIN[1] + z * _SIN[2]))
    cos = 1.0 - 0.5 * z + z * z * (_COS[0] + z * (_COS[1] + z * _COS[2]))
    for _ in range(2):
        cos, sin = cos * cos - sin * sin, 2.0 * cos * sin
    return cos, sin
