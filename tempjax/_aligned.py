"""Host arrays the device adopts without a copy on the CPU."""
from __future__ import annotations

import jax
import numpy as np


def aligned_zeros(shape: tuple, dtype, alignment: int = 64) -> np.ndarray:
    """Zeros whose data starts on an `alignment`-byte boundary (XLA adopts such host arrays)."""
    return _aligned(np.zeros, shape, dtype, alignment)


def aligned_empty(shape: tuple, dtype, alignment: int = 64) -> np.ndarray:
    """`aligned_zeros` left uninitialised, for buffers written whole."""
    return _aligned(np.empty, shape, dtype, alignment)


def _aligned(allocate, shape: tuple, dtype, alignment: int) -> np.ndarray:
    dtype = np.dtype(dtype)
    size = int(np.prod(shape)) * dtype.itemsize
    raw = allocate(size + alignment, np.uint8)
    start = -raw.ctypes.data % alignment
    return raw[start:start + size].view(dtype).reshape(shape)


def padded_on_device(array: np.ndarray, shape: tuple) -> jax.Array:
    """`array` zero-padded at the end of every axis to `shape`, on the device: one host copy,
    which a CPU device adopts (padding on the device would copy twice more); none where `array`
    has that shape already."""
    if tuple(array.shape) == tuple(shape):
        return jax.device_put(array)
    buffer = aligned_empty(shape, array.dtype)
    buffer[tuple(slice(0, n) for n in array.shape)] = array
    # Only the padding is zeroed (zeroing all first would write the buffer twice): along each
    # axis, what lies beyond `array` within the extent of `array` on the axes before.
    for axis, size in enumerate(array.shape):
        buffer[tuple(slice(0, n) for n in array.shape[:axis]) + (slice(size, None),)] = 0
    return jax.device_put(buffer)
