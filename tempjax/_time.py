"""Clocks and shapes: exact integer origins, float32 offsets, shape buckets.

Public times are absolute seconds on the user's clock (often unix seconds). On the device only float32
offsets from an exact integer origin are used, so epoch clocks keep full precision: a float32 holds every
integer second up to 2**24 s (194 days) from its origin exactly.
"""
from __future__ import annotations

import datetime as _dt
import math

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
