"""BRIEF/GRIEF descriptors of many keypoints in many images, against numpy.

Per size (the number of keypoints per image; 60 images of 1024 x 384 px, the Stromovka size, of
random texture; keypoints uniform over the image, so some are too near an edge to be described):

- `describe [I, K]`: `tj.features.describe(images, keypoints, table)` as a user calls it (host
  checks, rounding, padding and transfers included), with a 512-comparison table (GRIEF's 48 px
  patch, 9 x 9 box smoothing).
- numpy: `numpy_describe`, the same formula image by image: an integral image of the padded
  image, the box sums of every pixel, the comparisons of all keypoints by fancy indexing,
  np.packbits.

The descriptors are checked equal to numpy's bit for bit. Candidates run interleaved; medians.

Run: python -m benchmarks brief --sizes 1600 --repeats 5
"""
from __future__ import annotations

import numpy as np

import tempjax as tj

from ._harness import Row, median, time_interleaved

IMAGES, HEIGHT, WIDTH, BITS = 60, 384, 1024, 512


def numpy_describe(images, keypoints, table):
    """([I, K, B / 8] uint8, [I, K] bool inside) as `tempjax.features.describe`, in numpy."""
    border, half, kernel = table.border, table.kernel_size // 2, table.kernel_size
    offsets = np.asarray(table.offsets, np.int64)
    descriptors, insides = [], []
    for image, points in zip(images, keypoints):
        height, width = image.shape
        integral = np.zeros((height + 2 * half + 1, width + 2 * half + 1), np.int64)
        integral[1:, 1:] = np.pad(image.astype(np.int64), half).cumsum(0).cumsum(1)
        sums = (integral[kernel:, kernel:] - integral[:-kernel, kernel:]
                - integral[kernel:, :-kernel] + integral[:-kernel, :-kernel])
        pixels = np.floor(np.asarray(points, np.float64) + 0.5).astype(np.int64)
        inside = ((pixels[:, 0] >= border) & (pixels[:, 0] <= width - 1 - border)
                  & (pixels[:, 1] >= border) & (pixels[:, 1] <= height - 1 - border))
        pixels = np.where(inside[:, None], pixels, border)
        first = sums[pixels[:, 1, None] + offsets[:, 1], pixels[:, 0, None] + offsets[:, 0]]
        second = sums[pixels[:, 1, None] + offsets[:, 3], pixels[:, 0, None] + offsets[:, 2]]
        descriptors.append(np.packbits((first < second) & inside[:, None], axis=1))
        insides.append(inside)
    return np.stack(descriptors), np.stack(insides)


def make_inputs(keypoints: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    images = rng.integers(0, 256, (IMAGES, HEIGHT, WIDTH), dtype=np.uint8)
    # Smooth the noise a little so that comparisons are not all coin flips.
    images = ((images.astype(np.uint16) + np.roll(images, 1, axis=2)) // 2).astype(np.uint8)
    points = rng.uniform(0, [WIDTH, HEIGHT], (IMAGES, keypoints, 2))
    return images, points


def run(sizes, repeats) -> list[Row]:
    rows = []
    table = tj.features.random_table(BITS, seed=1)
    for size in sizes:
        images, points = make_inputs(size)
        calls = {
            "describe [I, K]": lambda: tj.features.describe(images, points, table).descriptors,
            "numpy": lambda: numpy_describe(images, points, table),
        }
        first = time_interleaved({"describe [I, K]": calls["describe [I, K]"]}, 1)
        found = tj.features.describe(images, points, table)
        expected, inside = numpy_describe(images, points, table)
        np.testing.assert_array_equal(found.descriptors, expected)
        np.testing.assert_array_equal(found.inside, inside)
        seconds = time_interleaved(calls, repeats)
        notes = {"images": IMAGES, "image": f"{WIDTH}x{HEIGHT}", "bits": BITS,
                 "described": int(inside.sum()), "repeats": repeats}
        rows.append(Row("brief", "describe [I, K]", size, IMAGES,
                        first["describe [I, K]"][0], median(seconds["describe [I, K]"]),
                        median(seconds["numpy"]), seconds["describe [I, K]"], seconds["numpy"],
                        notes))
    return rows
