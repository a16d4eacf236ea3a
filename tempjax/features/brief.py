"""BRIEF-like binary descriptors in JAX: a table of pixel-pair comparisons per keypoint, packed.

Each image is smoothed once (a kernel_size x kernel_size box sum, exact in integers, as OpenCV's
BRIEF smooths with an integral image); for every keypoint (rounded to the pixel, floor(x + 0.5))
and every comparison (x1, y1, x2, y2) of the table, bit b is sum(keypoint + (x1, y1)) <
sum(keypoint + (x2, y2)). Bits are packed 8 to a byte, the first bit of a byte its most
significant (np.packbits' order), so that descriptors [K, B / 8] uint8 match with OpenCV's
Hamming norm.

Keypoints closer than `table.border` (patch_size // 2 + kernel_size // 2) px to an edge have no
descriptor: `inside` marks them, their bytes are 0, and the image front end drops them, as
OpenCV's BRIEF does (nothing is clipped or mirrored).
"""
from __future__ import annotations

from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jax import lax

from .pairs import PairTable, brief_table

_POINTS_STEP = 256


class BinaryDescriptors(NamedTuple):
    """descriptors: [I, K, B / 8] uint8 (0 where not `inside`); inside: [I, K] bool, the valid
    keypoints far enough from the image edges to be described."""

    descriptors: np.ndarray
    inside: np.ndarray


def describe(images, keypoints, table: PairTable | None = None, valid=None) -> BinaryDescriptors:
    """Descriptors of K keypoints in each of I images of one size.

    images: [I, H, W] uint8 (or one [H, W] image, then keypoints [K, 2] and results without the
    image axis). keypoints: [I, K, 2] (x, y) px. valid: [I, K] bool, the real keypoints of a
    padded batch (default all). table: default `brief_table()`.
    """
    table = (brief_table() if table is None else table).checked()
    images = np.asarray(images)
    single = images.ndim == 2
    if images.dtype != np.uint8:
        raise TypeError(f"images must be 8-bit grey (uint8), got {images.dtype}")
    if single:
        images, keypoints = images[None], np.asarray(keypoints)[None]
        valid = None if valid is None else np.asarray(valid)[None]
    if images.ndim != 3 or min(images.shape) == 0:
        raise ValueError(f"images must have shape [I, H, W] (or [H, W]), got {images.shape}")
    keypoints = np.asarray(keypoints)
    count, height, width = images.shape
    if keypoints.ndim != 3 or keypoints.shape[0] != count or keypoints.shape[2] != 2:
        raise ValueError(f"keypoints must have shape [{count}, K, 2] (x, y per image), got "
                         f"{keypoints.shape}")
    if keypoints.dtype.kind not in "iuf":
        raise TypeError(f"keypoints must be numbers, got {keypoints.dtype}")
    valid = (np.ones(keypoints.shape[:2], bool) if valid is None
             else np.asarray(valid, bool))
    if valid.shape != keypoints.shape[:2]:
        raise ValueError(f"valid must have shape {keypoints.shape[:2]}, got {valid.shape}")
    finite = np.isfinite(keypoints).all(axis=2)
    if not finite[valid].all():
        image, point = (int(i) for i in np.argwhere(valid & ~finite)[0])
        raise ValueError(f"keypoints[{image}, {point}] = {keypoints[image, point].tolist()} is "
                         "not finite")
    if height * width * count >= 2**31 or 255 * table.kernel_size**2 >= 2**31:
        raise ValueError(f"images of {count} x {height} x {width} pixels are too large for int32 "
                         "indices")
    pixels = np.floor(keypoints.astype(np.float64) + 0.5)
    border = table.border
    inside = valid & ((pixels[..., 0] >= border) & (pixels[..., 0] <= width - 1 - border)
                      & (pixels[..., 1] >= border) & (pixels[..., 1] <= height - 1 - border))
    # Keypoints outside are moved to a describable pixel (their bytes are zeroed) so that every
    # gather is in range; K is padded to a multiple of 256 so that batches of similar size share
    # compilations.
    pixels = np.where(inside[..., None], pixels, border).astype(np.int32)
    points = keypoints.shape[1]
    padded = max(_POINTS_STEP, -(-points // _POINTS_STEP) * _POINTS_STEP)
    pixels = np.pad(pixels, ((0, 0), (0, padded - points), (0, 0)), constant_values=border)
    mask = np.pad(inside, ((0, 0), (0, padded - points)))
    if min(height, width) <= 2 * border:
        # No pixel is far enough from the edges: nothing to describe.
        packed = np.zeros((count, points, table.num_bytes), np.uint8)
    else:
        packed = np.asarray(describe_kernel(images, pixels, mask, table.offsets,
                                            table.kernel_size))[:, :points]
    if single:
        return BinaryDescriptors(packed[0], inside[0])
    return BinaryDescriptors(packed, inside)


@partial(jax.jit, static_argnames=("kernel_size",))
def describe_kernel(images: jax.Array, pixels: jax.Array, inside: jax.Array, offsets: jax.Array,
                    kernel_size: int) -> jax.Array:
    """[I, K, B / 8] uint8 descriptors. images [I, H, W] uint8; pixels [I, K, 2] int32 (x, y),
    each at least the table's border from the edges; inside [I, K] bool (False: all bytes 0);
    offsets [B, 4] int32."""
    sums = box_sums(images, kernel_size)
    count, height, width = sums.shape
    flat = sums.reshape(-1)
    base = (jnp.arange(count, dtype=jnp.int32)[:, None] * height + pixels[..., 1]) * width \
        + pixels[..., 0]
    first = offsets[:, 1] * width + offsets[:, 0]
    second = offsets[:, 3] * width + offsets[:, 2]
    # In bounds by construction (the host moved every keypoint to at least the border).
    darker = (flat.at[base[..., None] + first].get(mode="promise_in_bounds")
              < flat.at[base[..., None] + second].get(mode="promise_in_bounds"))
    bits = darker & inside[..., None]
    # Shifts and ors of the 8 bits of each byte (XLA on the CPU runs this several times faster
    # than a weighted sum over the bits).
    groups = bits.reshape(*bits.shape[:-1], -1, 8).astype(jnp.uint8)
    packed = groups[..., 0] << 7
    for bit in range(1, 8):
        packed = packed | (groups[..., bit] << (7 - bit))
    return packed


def box_sums(images: jax.Array, kernel_size: int) -> jax.Array:
    """[I, H, W] the sum of the kernel_size x kernel_size box centred on every pixel (pixels
    outside the image count 0): the box's rows, then its columns, as sums of shifted slices. int16
    where the largest sum fits (kernel_size <= 11), int32 otherwise."""
    half = kernel_size // 2
    dtype = jnp.int16 if 255 * kernel_size**2 < 2**15 else jnp.int32
    sums = images.astype(dtype)
    for axis in (2, 1):
        padding = [(0, 0)] * 3
        padding[axis] = (half, half)
        padded = jnp.pad(sums, padding)
        length = sums.shape[axis]
        sums = sum(lax.slice_in_dim(padded, shift, shift + length, axis=axis)
                   for shift in range(kernel_size))
    return sums
