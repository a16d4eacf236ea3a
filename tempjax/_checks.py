"""Input validation: every error names the argument, the index and the value. Concrete arrays are
checked on the host; traced ones (inside compiled code) only for what their shapes tell."""
from __future__ import annotations

import numbers

import jax
import jax.numpy as jnp
import numpy as np


def _index(flat_index: int, shape: tuple) -> str:
    if len(shape) == 0:
        return ""
    return "[" + ", ".join(str(i) for i in np.unravel_index(flat_index, shape)) + "]"


def as_array(name: str, value) -> np.ndarray:
    """np.asarray(value), with ragged nested lists refused naming `name`."""
    try:
        return np.asarray(value)
    except ValueError:
        raise ValueError(f"{name} must be a rectangular array (its rows have different "
                         "lengths)") from None


def as_numeric(name: str, value, ndim: int | None = None) -> np.ndarray:
    """`value` as a numpy array of numbers (bool, int or float); `ndim` checked if given."""
    array = as_array(name, value)
    if array.dtype == object or not (
        np.issubdtype(array.dtype, np.number) or array.dtype == np.bool_
    ):
        raise TypeError(f"{name} must be numeric, got an array of {array.dtype}")
    if np.issubdtype(array.dtype, np.complexfloating):
        raise TypeError(f"{name} must be real, got {array.dtype}")
    if ndim is not None and array.ndim != ndim:
        raise ValueError(f"{name} must have {ndim} dimension(s), got shape {array.shape}")
    return array


def check_finite(name: str, array: np.ndarray, where: np.ndarray | None = None) -> None:
    """Raise if any entry of `array` (restricted to `where`) is NaN or infinite."""
    if not np.issubdtype(array.dtype, np.floating):
        return
    # Two reductions, no temporaries: NaN propagates through min and max, infinities reach them.
    if array.size == 0 or (np.isfinite(array.min()) and np.isfinite(array.max())):
        return
    bad = ~np.isfinite(array)
    if where is not None:
        bad &= where
    if bad.any():
        flat = int(np.flatnonzero(bad)[0])
        raise ValueError(
            f"{name}{_index(flat, array.shape)} = {array.flat[flat].item()!r} is not finite"
        )


def as_states(name: str, value) -> np.ndarray:
    """Observation states as int8, every entry in {-1, 0, +1}."""
    array = as_numeric(name, value)
    bad = (array != -1) & (array != 0) & (array != 1)
    if bad.any():
        flat = int(np.flatnonzero(bad)[0])
        raise ValueError(
            f"{name}{_index(flat, array.shape)} = {array.flat[flat].item()!r} is not in {{-1, 0, 1}}"
        )
    return array.astype(np.int8)


def as_mask(name: str, value, shape: tuple) -> np.ndarray:
    array = as_array(name, value)
    if array.shape != shape:
        raise ValueError(f"{name} must have shape {shape}, got {array.shape}")
    if array.dtype != np.bool_:
        numeric = as_numeric(name, array)
        bad = (numeric != 0) & (numeric != 1)
        if bad.any():
            flat = int(np.flatnonzero(bad)[0])
            raise ValueError(
                f"{name}{_index(flat, shape)} = {numeric.flat[flat].item()!r} is not a boolean"
            )
        array = numeric.astype(bool)
    return array


def as_indices(name: str, value, upper: int) -> np.ndarray:
    """Integer indices in [0, upper) as int32."""
    array = as_numeric(name, value, ndim=1)
    # Integer ids within the bounds (the common case) cost a minimum and a maximum, no copies.
    if np.issubdtype(array.dtype, np.integer) and (
            array.size == 0 or (int(array.min()) >= 0 and int(array.max()) < upper)):
        return array.astype(np.int32, copy=False)
    if np.issubdtype(array.dtype, np.floating):
        check_finite(name, array)
        fractional = array != np.round(array)
        if fractional.any():
            flat = int(np.flatnonzero(fractional)[0])
            raise ValueError(f"{name}[{flat}] = {array[flat].item()!r} is not an integer")
    bad = (array < 0) | (array >= upper)
    if bad.any():
        flat = int(np.flatnonzero(bad)[0])
        raise ValueError(f"{name}[{flat}] = {array[flat].item()!r} is outside [0, {upper})")
    return array.astype(np.int32)


def check_same(name: str, actual, other_name: str, expected) -> None:
    if actual != expected:
        raise ValueError(f"{name} is {actual} but {other_name} is {expected}; they must agree")


def positive(name: str, value) -> float:
    value = real(name, value)
    if not value > 0:
        raise ValueError(f"{name} must be > 0, got {value!r}")
    return value


def within(name: str, value, low: float, high: float, unit: str = "") -> float:
    """A real number in [low, high] (the range the float32 kernels compute correctly)."""
    value = real(name, value)
    if not low <= value <= high:
        raise ValueError(f"{name} = {value!r}{unit} is outside the supported range "
                         f"[{low:.6g}, {high:.6g}]{unit}")
    return value


def non_negative(name: str, value) -> float:
    value = real(name, value)
    if not value >= 0:
        raise ValueError(f"{name} must be >= 0, got {value!r}")
    return value


def probability(name: str, value) -> float:
    value = real(name, value)
    if not 0.0 <= value <= 1.0:
        raise ValueError(f"{name} must be in [0, 1], got {value!r}")
    return value


def real(name: str, value) -> float:
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise TypeError(f"{name} must be a real number, got {value!r}")
    value = float(value)
    if not np.isfinite(value):
        raise ValueError(f"{name} must be finite, got {value!r}")
    return value


def count(name: str, value) -> int:
    """A non-negative integer (Python or numpy int, not bool)."""
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise TypeError(f"{name} must be an integer, got {value!r}")
    value = int(value)
    if value < 0:
        raise ValueError(f"{name} must be >= 0, got {value}")
    return value


# -- arrays that may be traced (inside compiled code only shapes can be checked) -----------------

def is_concrete(*values) -> bool:
    """Whether none of `values` is traced (a jax tracer: inside jit, vmap, grad...), so that
    their contents can be checked on the host."""
    return not any(isinstance(value, jax.core.Tracer) for value in values)


def features_last(name: str, value, what: str = "features", int32: bool = True):
    """`value` with at least one dimension (`what` last): a numpy array of numbers where
    concrete (checked as `as_float32_values`, integers as int32 or, without `int32`, as float32),
    else the traced array."""
    if is_concrete(value):
        # The kernels take floats as float32 and integers as int32 (or float32): beyond, they would
        # tie or wrap.
        array = as_float32_values(name, value, int32=int32)
    else:
        array = value
    if array.ndim == 0:
        raise ValueError(f"{name} must have at least 1 dimension ({what} last), got a scalar")
    return array


def check_not_nan(name: str, array: np.ndarray, hint: str = "") -> None:
    """Raise naming the first NaN entry of a concrete `array` (any other value is allowed)."""
    if not np.issubdtype(array.dtype, np.floating):
        return
    nan = np.isnan(array)
    if nan.any():
        flat = int(np.flatnonzero(nan)[0])
        index = ", ".join(str(i) for i in np.unravel_index(flat, array.shape))
        raise ValueError(f"{name}[{index}] is NaN{hint}")


MAX_GROUPS = 1 << 24


def group_ids(groups, shape: tuple, num_groups, *, batched: bool, of: str,
              traced_count: int | None = None):
    """(groups, count): the local map of every entry of values of `shape` (features last), as
    int32 ids in [0, count), for concrete and traced `groups` alike; (None, 1) without groups.

    groups: [F], or also of `shape` where `batched` (one layout per row); `of` names the values
    in the messages. num_groups: the number of maps; concrete groups default to their largest
    id + 1 and are checked against it (numpy int32 returned). Traced groups can only be checked
    for their shape; without num_groups they have `traced_count` maps, or where that is None
    num_groups is required."""
    if num_groups is not None:
        num_groups = count("num_groups", num_groups)
        if num_groups > MAX_GROUPS:
            raise ValueError(f"num_groups = {num_groups} is outside the supported range "
                             f"[0, {MAX_GROUPS}] (arrays of one entry per map are allocated)")
    if groups is None:
        if num_groups not in (None, 1):
            raise ValueError(f"num_groups must be None or 1 without groups, got {num_groups}")
        return None, 1
    shape = tuple(shape)
    allowed = [shape[-1:]] + ([shape] if batched and len(shape) > 1 else [])
    concrete = is_concrete(groups)
    array = as_numeric("groups", groups) if concrete else groups
    if tuple(array.shape) not in allowed:
        expected = " or ".join(str(item) for item in allowed)
        raise ValueError(f"groups must have shape {expected} (the {of}), got "
                         f"{tuple(array.shape)}")
    if not concrete:
        if num_groups is None:
            if traced_count is None:
                raise ValueError("inside compiled code give num_groups with groups")
            num_groups = traced_count
        return array.astype(jnp.int32), max(num_groups, 1)
    if num_groups is None:
        # Checked first: the largest id sets the number of maps, which must be allocatable.
        checked = as_indices("groups", array.reshape(-1), MAX_GROUPS)
        num_groups = int(checked.max()) + 1 if checked.size else 1
    else:
        checked = as_indices("groups", array.reshape(-1), max(num_groups, 1))
    return checked.reshape(array.shape), max(num_groups, 1)


_FLOAT32_INTEGERS = 1 << 24  # every integer up to it is a float32 exactly
_FLOAT32_MAX = float(np.finfo(np.float32).max)


def as_float32_values(name: str, value, int32: bool = False,
                      where: np.ndarray | None = None) -> np.ndarray:
    """Numbers (scores, times) that float32 holds, as a numpy array of the given dtype: integers
    beyond +-2**24 (which float32 would round), or with `int32` (for kernels that keep integers
    as int32) beyond int32's range (which would wrap), and finite floats beyond float32's
    +-3.4e38 (which would become infinite and tie) are refused, naming the entry (only entries
    within `where`, a bool array of the same shape, where given)."""
    array = as_numeric(name, value)
    if array.dtype == np.bool_ or array.size == 0:
        return array
    if np.issubdtype(array.dtype, np.integer):
        low, high = ((np.iinfo(np.int32).min, np.iinfo(np.int32).max) if int32
                     else (-_FLOAT32_INTEGERS, _FLOAT32_INTEGERS))
        limit = ("[-2**31, 2**31 - 1], the integers int32 holds" if int32
                 else "+-2**24, the integers float32 holds exactly")
        if np.iinfo(array.dtype).min >= low and np.iinfo(array.dtype).max <= high:
            return array  # int8, int16...: nothing beyond
    elif array.dtype.itemsize <= 4:
        return array  # float16 and float32 values are within float32's range
    else:
        low, high, limit = -_FLOAT32_MAX, _FLOAT32_MAX, "+-3.4e38, the range of float32"
    # A minimum and a maximum, no temporaries; the entries are located only where they are beyond
    # (or NaN or infinite, which the exact pass lets through).
    if array.min() >= low and array.max() <= high:
        return array
    if np.issubdtype(array.dtype, np.integer):
        bad = (array > high) | (array < low)
    else:
        magnitude = np.abs(array)
        bad = np.isfinite(magnitude) & (magnitude > _FLOAT32_MAX)
    if where is not None:
        bad &= where
    if bad.any():
        flat = int(np.flatnonzero(bad)[0])
        raise ValueError(f"{name}{_index(flat, array.shape)} = {array.flat[flat].item()!r} is "
                         f"beyond {limit}")
    return array


def feature_arrays_problem(keypoints, descriptors, descriptor_dtypes=(np.uint8, np.float32),
                           keypoint_width: int | None = None) -> str | None:
    """Why image features read back (e.g. from a cache entry) are inconsistent, or None: keypoints
    must be a finite float [N, W] array (W = `keypoint_width` where given), descriptors [N, D] of
    one of `descriptor_dtypes`, with the same N."""
    keypoints, descriptors = np.asarray(keypoints), np.asarray(descriptors)
    if keypoints.ndim != 2 or not np.issubdtype(keypoints.dtype, np.floating):
        return f"keypoints are {keypoints.dtype} of shape {keypoints.shape}, not a float [N, W] array"
    if keypoint_width is not None and keypoints.shape[1] != keypoint_width:
        return f"keypoints have {keypoints.shape[1]} columns, not {keypoint_width}"
    if not np.isfinite(keypoints).all():
        return "keypoints are not all finite"
    if descriptors.ndim != 2 or descriptors.dtype not in tuple(map(np.dtype, descriptor_dtypes)):
        return (f"descriptors are {descriptors.dtype} of shape {descriptors.shape}, not "
                f"[N, D] of {', '.join(np.dtype(d).name for d in descriptor_dtypes)}")
    if len(descriptors) != len(keypoints):
        return f"{len(keypoints)} keypoints but {len(descriptors)} descriptors"
    return None
