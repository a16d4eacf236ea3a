"""Synthetic textured images with known shifts, and small GRIEF-layout folders built from them."""
from pathlib import Path

import cv2
import numpy as np


def texture(seed=0, height=120, width=400):
    """A grey image with many corners: blurred noise plus random filled shapes."""
    rng = np.random.default_rng(seed)
    image = cv2.GaussianBlur(rng.uniform(0, 255, (height, width)).astype(np.uint8), (0, 0), 2.0)
    for _ in range(width // 3):
        x, y = int(rng.integers(0, width)), int(rng.integers(0, height))
        size = int(rng.integers(3, 12))
        shade = int(rng.integers(0, 256))
        if rng.random() < 0.5:
            cv2.rectangle(image, (x, y), (x + size, y + size), shade, -1)
        else:
            cv2.circle(image, (x, y), size // 2 + 1, shade, -1)
    return image


def shifted_pair(seed=0, shift=17, height=120, width=320, vertical=0):
    """(map image, view image): the view sees the scene moved left by `shift` px (so a correct
    match has dx = x_map - x_view = shift) and up by `vertical` px."""
    scene = texture(seed, height + abs(vertical), width + abs(shift))
    # A scene point at column X is at X - left in the map and X - left - shift in the view.
    left, top = max(0, -shift), max(0, -vertical)
    map_image = scene[top: top + height, left: left + width]
    view_image = scene[top + vertical: top + vertical + height, left + shift: left + shift + width]
    return np.ascontiguousarray(map_image), np.ascontiguousarray(view_image)


def grief_folder(root, num_places=2, num_sessions=3, shifts=None, suffix=".png", seed=0,
                 height=120, width=320):
    """Write a GRIEF-layout data set: images/SSLL<suffix> and ground_truth/angles.txt.

    shifts [P, S]: the offset (px) of each session's image relative to session 1; the view of a
    later session is the scene moved by that many pixels. Returns the angles array.
    """
    root = Path(root)
    (root / "images").mkdir(parents=True)
    (root / "ground_truth").mkdir()
    rng = np.random.default_rng(seed)
    if shifts is None:
        shifts = np.concatenate([np.zeros((num_places, 1), int),
                                 rng.integers(-30, 30, (num_places, num_sessions - 1))], axis=1)
    shifts = np.asarray(shifts)
    margin = int(np.abs(shifts).max())
    for place in range(num_places):
        scene = texture(seed + 100 * place, height, width + 2 * margin)
        for session in range(num_sessions):
            # Offset o relative to session 1 means x_view = x_map + o for the same scene point.
            start = margin - shifts[place, session]
            image = scene[:, start: start + width]
            noise = rng.normal(0, 2, image.shape)
            image = np.clip(image + noise, 0, 255).astype(np.uint8)
            if suffix == ".ppm":  # a colour format
                image = cv2.cvtColor(image, cv2.COLOR_GRAY2BGR)
            cv2.imwrite(str(root / "images" / f"{session + 1:02d}{place + 1:02d}{suffix}"), image)
    np.savetxt(root / "ground_truth" / "angles.txt", shifts, fmt="%d")
    return shifts
