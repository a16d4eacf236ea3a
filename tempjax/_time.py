"""Clocks and shapes: exact integer origins, float32 offsets, shape buckets.

Public times are absolute seconds on the user's clock (often unix seconds). On the device only float32
offsets from an exact integer origin are used, so epoch clocks keep full precision: a float32 holds every
integer second up to 2**24 s (194 days) from its origin exactly.
"""
from __future__ import annotations

import datetime as _dt
import math
import warnings

import numpy as np

BUCKET_STEP = 1 << 16


def bucket(n: int, minimum: int = 8) -> int:
    """Padded size for `n`: the next power of two up to 65536; above, the next multiple of an
    eighth of the power of two below n, at most 65536.

    Histories of similar size share one compiled kernel; above 65536 the padding adds at most 12.5%
    (at most 6.6% above a million).
    """
    n = max(int(n), minimum)
    if n <= BUCKET_STEP:
        return 1 << (n - 1).bit_length()
    step = min(BUCKET_STEP, 1 << ((n - 1).bit_length() - 4))
    return -(-n // step) * step


def as_origin(name: str, value) -> int:
    """An exact integer origin (Python int); integral floats are accepted."""
    if isinstance(value, bool):
        raise TypeError(f"{name} must be an integer number of seconds, got {value!r}")
    if isinstance(value, (int, np.integer)):
        return int(value)
    try:
        as_float = float(value)
    except (TypeError, ValueError):
        raise TypeError(f"{name} must be an integer number of seconds, got {value!r}") from None
    if not math.isfinite(as_float) or as_float != math.floor(as_float):
        raise ValueError(f"{name} must be an integer number of seconds, got {value!r}")
    if abs(as_float) > TIME_LIMIT:
        raise ValueError(f"{name} = {value!r} s is beyond +-2**53 s, the times tempjax holds")
    return int(as_float)


def earliest(times: np.ndarray, mask: np.ndarray | None = None) -> int:
    """floor(min(times[mask])) as an exact Python int; 0 when nothing is valid."""
    valid = times if mask is None else times[mask]
    if valid.size == 0:
        return 0
    lowest = valid.min()
    if np.issubdtype(valid.dtype, np.integer):
        return int(lowest)
    return int(math.floor(float(lowest)))


# Absolute times are at most 2**53 s from 0 (where float64 still holds every integer second);
# prediction times at most 2**31 s (68 years) from a state's reference, where float32 offsets
# resolve them to 128 s or better.
TIME_LIMIT = 1 << 53
PREDICTION_LIMIT = 1 << 31


def _first(name: str, times: np.ndarray, bad: np.ndarray) -> str:
    flat = int(np.flatnonzero(bad)[0])
    index = ", ".join(str(i) for i in np.unravel_index(flat, times.shape))
    return f"{name}[{index}] = {times.flat[flat].item()!r}" if times.ndim else \
        f"{name} = {times.item()!r}"


def checked_offsets(name: str, times, origin: int, where=None, *,
                    limit: int | None = None) -> np.ndarray:
    """float32 seconds since `origin` of the valid (`where`) entries of `times` (0 elsewhere),
    refusing, naming the entry, what float32 offsets cannot hold: an absolute time beyond
    +-2**53 s, an offset beyond +-`limit` s (where given), or (without `limit`) an offset whose
    float32 rounding exceeds 2**-23 of the valid times' span (at least 1 s: an origin far from
    the times). Integers are subtracted exactly; nothing is wrapped."""
    times = np.asarray(times)
    valid = np.ones(times.shape, bool) if where is None else np.asarray(where, bool)
    if not valid.any():
        return np.zeros(times.shape, np.float32)
    integer = np.issubdtype(times.dtype, np.integer) or times.dtype == np.bool_
    values = times if integer else times.astype(np.float64)
    beyond = valid & ((values > TIME_LIMIT) | (values < -TIME_LIMIT))
    if beyond.any():
        raise ValueError(f"{_first(name, times, beyond)} s is beyond +-2**53 s, the times "
                         "tempjax holds (seconds, not milliseconds or nanoseconds?)")
    origin = int(origin)
    if not -TIME_LIMIT <= origin <= TIME_LIMIT:
        raise ValueError(f"origin = {origin} s is beyond +-2**53 s, the times tempjax holds")
    if integer:
        # In range, so the cast and the subtraction are exact (invalid entries are replaced).
        exact = np.where(valid, values, 0).astype(np.int64) - np.int64(origin)
        exact = exact.astype(np.float64)
    else:
        exact = values - float(origin)
    exact = np.where(valid, exact, 0.0)
    offsets = exact.astype(np.float32)
    if limit is not None:
        far = valid & (np.abs(exact) > limit)
        if far.any():
            raise ValueError(f"{_first(name, times, far)} s is more than 2**{limit.bit_length() - 1}"
                             f" s from the reference {origin} s; the supported times are within "
                             f"+-2**{limit.bit_length() - 1} s of it")
        return offsets
    span = float(exact[valid].max() - exact[valid].min())
    error = np.abs(offsets.astype(np.float64) - exact)
    coarse = valid & ~(error <= max(span, 1.0) * 2.0 ** -23)
    if coarse.any():
        raise ValueError(f"{_first(name, times, coarse)} s is too far from the origin {origin} s "
                         f"for float32 offsets (rounded by {float(error[coarse].max()):.3g} s, more "
                         "than the times' span allows); give an origin near the times (the "
                         "default is the earliest)")
    return offsets


class TimeScaleWarning(UserWarning):
    """Times whose span or scale makes the temporal models meaningless."""


# Beyond these, seconds are implausible: unix seconds past the year 5138, or a span of a century.
_LATEST_PLAUSIBLE = 1e11
_LONGEST_PLAUSIBLE_SPAN = 100 * 365.25 * 86400


def warn_time_scale(name: str, times, where=None, steps: int = 2) -> None:
    """Warn (TimeScaleWarning) where the valid `times` (absolute seconds) of a history of `steps`
    steps are all equal, or look like milliseconds (beyond the year 5138 or spanning centuries)."""
    times = np.asarray(times)
    valid = times if where is None else times[np.asarray(where, bool)]
    if valid.size < 2:
        return
    lowest, highest = float(valid.min()), float(valid.max())
    if lowest == highest and steps > 1:
        warnings.warn(f"every valid time of {name} is {lowest!r} s: the temporal models cannot "
                      "tell the observations apart (are the times missing?)", TimeScaleWarning,
                      stacklevel=3)
    elif max(abs(lowest), abs(highest)) > _LATEST_PLAUSIBLE or \
            highest - lowest > _LONGEST_PLAUSIBLE_SPAN:
        warnings.warn(f"{name} run from {lowest!r} to {highest!r} s ({(highest - lowest) / 3.15576e7:.3g} "
                      "years): they look like milliseconds; tempjax takes seconds (divide by "
                      "1000)", TimeScaleWarning, stacklevel=3)


def to_offsets(times, origin: int) -> np.ndarray:
    """float32 seconds since `origin`; integers are subtracted exactly before rounding."""
    times = np.asarray(times)
    if np.issubdtype(times.dtype, np.integer) or times.dtype == np.bool_:
        return (times.astype(np.int64) - np.int64(origin)).astype(np.float32)
    return (times.astype(np.float64) - float(origin)).astype(np.float32)


def to_absolute(offsets: np.ndarray, origin: int) -> np.ndarray:
    """float64 absolute seconds of float32 offsets."""
    return np.asarray(offsets, np.float64) + float(origin)


def parse_time(text: str) -> float:
    """Unix seconds from a number or an ISO 8601 date / date-time (naive means UTC)."""
    try:
        return float(text)
    except ValueError:
        pass
    try:
        moment = _dt.datetime.fromisoformat(text.strip().replace("Z", "+00:00"))
    except ValueError:
        raise ValueError(
            f"time {text!r} is neither unix seconds nor an ISO 8601 date (e.g. 2024-05-01T12:00)"
        ) from None
    if moment.tzinfo is None:
        moment = moment.replace(tzinfo=_dt.timezone.utc)
    return moment.timestamp()
