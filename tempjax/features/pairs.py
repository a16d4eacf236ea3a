"""Tables of pixel-pair comparisons for BRIEF-like binary descriptors, and where they are stored.

A table has B comparisons (B a multiple of 8): offsets [B, 4] int32 rows (x1, y1, x2, y2), pixel
offsets from the keypoint with |offset| <= patch_size // 2. Bit b of a descriptor is 1 where the
image smoothed by a kernel_size x kernel_size box is darker at keypoint + (x1, y1) than at
keypoint + (x2, y2). Tables are saved as .npz with the keys offsets, patch_size and kernel_size.
"""
from __future__ import annotations

import hashlib
import os
import tempfile
from importlib import resources
from pathlib import Path
from typing import NamedTuple

import numpy as np

# The descriptor patch and smoothing of OpenCV's BRIEF (and of GRIEF).
PATCH_SIZE = 48
KERNEL_SIZE = 9
GRIEF_TABLE = "grief_pairs.npz"


class PairTable(NamedTuple):
    """B comparisons: offsets [B, 4] int32 (x1, y1, x2, y2) px; patch_size, kernel_size px."""

    offsets: np.ndarray
    patch_size: int = PATCH_SIZE
    kernel_size: int = KERNEL_SIZE

    @property
    def bits(self) -> int:
        return len(self.offsets)

    @property
    def num_bytes(self) -> int:
        return self.bits // 8

    @property
    def border(self) -> int:
        """Keypoints (rounded to the pixel) closer than this to an image edge have no descriptor."""
        return self.patch_size // 2 + self.kernel_size // 2

    def checked(self, name: str = "table") -> "PairTable":
        patch_size = _size(f"{name}.patch_size", self.patch_size)
        kernel_size = _size(f"{name}.kernel_size", self.kernel_size)
        if kernel_size % 2 == 0:
            raise ValueError(f"{name}.kernel_size must be odd (a box centred on the pixel), got "
                             f"{kernel_size}")
        offsets = np.asarray(self.offsets)
        if offsets.ndim != 2 or offsets.shape[1] != 4:
            raise ValueError(f"{name}.offsets must have shape [B, 4] (x1, y1, x2, y2), got "
                             f"{offsets.shape}")
        if offsets.dtype.kind not in "iu":
            raise TypeError(f"{name}.offsets must be integers, got {offsets.dtype}")
        if len(offsets) == 0 or len(offsets) % 8:
            raise ValueError(f"{name} must have a positive multiple of 8 comparisons (whole "
                             f"bytes), got {len(offsets)}")
        radius = patch_size // 2
        outside = np.abs(offsets.astype(np.int64)) > radius
        if outside.any():
            row, column = (int(i) for i in np.argwhere(outside)[0])
            raise ValueError(f"{name}.offsets[{row}, {column}] = {int(offsets[row, column])} is "
                             f"outside the patch (|offset| <= {radius} for patch_size "
                             f"{patch_size})")
        return PairTable(offsets.astype(np.int32), patch_size, kernel_size)

    def digest(self) -> str:
        """A short hash of the table (for cache keys)."""
        table = self.checked()
        content = hashlib.sha256(table.offsets.tobytes())
        content.update(f"{table.patch_size}/{table.kernel_size}".encode())
        return content.hexdigest()[:16]

    def save(self, path) -> None:
        """Write the table as .npz (written beside its name and renamed, so never half a file)."""
        table = self.checked()
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        handle, temporary = tempfile.mkstemp(dir=path.parent, suffix=".partial")
        try:
            with os.fdopen(handle, "wb") as file:
                np.savez(file, offsets=table.offsets, patch_size=table.patch_size,
                         kernel_size=table.kernel_size)
            os.replace(temporary, path)
        except BaseException:
            Path(temporary).unlink(missing_ok=True)
            raise


def load_table(path) -> PairTable:
    """A table saved by `PairTable.save`; ValueError naming the file if it is not one."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"{path}: pairs table not found")
    try:
        with np.load(path, allow_pickle=False) as data:
            table = PairTable(data["offsets"], int(data["patch_size"]), int(data["kernel_size"]))
    except (OSError, ValueError, KeyError, TypeError) as error:
        raise ValueError(f"{path}: not a pairs table (.npz with offsets, patch_size, "
                         f"kernel_size): {error}") from None
    try:
        return table.checked()
    except (ValueError, TypeError) as error:
        raise ValueError(f"{path}: {error}") from None


def random_table(bits: int = 256, patch_size: int = PATCH_SIZE, kernel_size: int = KERNEL_SIZE,
                 seed: int = 0) -> PairTable:
    """BRIEF's random comparisons (Calonder et al., sampling G II): both points drawn from an
    isotropic Gaussian of sigma patch_size / 5 around the keypoint, rounded, kept in the patch."""
    bits = _size("bits", bits)
    patch_size = _size("patch_size", patch_size)
    rng = np.random.default_rng(seed)
    return PairTable(random_offsets(rng, bits, patch_size), patch_size,
                     kernel_size).checked()


def random_offsets(rng: np.random.Generator, count: int, patch_size: int) -> np.ndarray:
    """[count, 4] int32 offsets drawn as `random_table` draws them; the two points of a
    comparison differ."""
    radius = patch_size // 2
    offsets = np.zeros((0, 4), np.int32)
    while len(offsets) < count:
        drawn = np.clip(np.rint(rng.normal(0.0, patch_size / 5, (count, 4))), -radius, radius)
        drawn = drawn[(drawn[:, :2] != drawn[:, 2:]).any(axis=1)].astype(np.int32)
        offsets = np.concatenate([offsets, drawn])
    return offsets[:count]


def brief_table() -> PairTable:
    """The default BRIEF table: 256 random comparisons in a 48 px patch (seed 0)."""
    return random_table(256, seed=0)


def grief_table() -> PairTable:
    """The default GRIEF table shipped with tempjax (evolved by `tempjax features evolve`; the
    README says on which images)."""
    with resources.as_file(resources.files(__package__) / GRIEF_TABLE) as path:
        return load_table(path)


def _size(name: str, value) -> int:
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)):
        raise TypeError(f"{name} must be an integer, got {value!r}")
    if value <= 0:
        raise ValueError(f"{name} must be > 0, got {value}")
    return int(value)
