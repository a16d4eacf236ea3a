"""The image frontend (OpenCV): features of images, cached on disk, and map-to-view matches.

Detection: ORB (the default), SIFT, FAST or GFTT (good features to track, Shi-Tomasi) keypoints.
Description: ORB or BRIEF/GRIEF (binary, `tempjax.features`), SIFT or root-SIFT (float).
Upright features have their keypoint angle fixed at 0 before they are described (a robot's
camera does not roll, so rotation invariance only costs distinctiveness). At most
`num_features` features are kept per image, the strongest by detector response.
Matching follows BearNav: every map feature queries the view image's features by brute force, k = 2,
Hamming distance for binary and L2 for float descriptors, keeps its nearest neighbour when it passes
the ratio test, and drops it when the two keypoints differ by more than `max_dy` pixels vertically.
The result is dense over the map's features (each map feature has at most one match), which is the
shape the histories and the heading vote need: `dx = x_map - x_view` and a matched mask.
"""
from __future__ import annotations

import hashlib
import os
import tempfile
import warnings
from concurrent.futures import ThreadPoolExecutor
from functools import lru_cache
from pathlib import Path
from typing import NamedTuple, Sequence

import cv2
import numpy as np

from . import _checks
from ._cache import default_cache_folder
from ._progress import progress
from .features import pairs as _pairs
from .features.brief import describe as _describe_binary
from .history import KEYPOINT_FIELDS, read_npz

DETECTORS = ("orb", "sift", "fast", "gftt")
DESCRIPTORS = ("orb", "sift", "root-sift", "brief", "grief")
# The descriptor a detector gets when none is named.
DEFAULT_DESCRIPTOR = {"orb": "orb", "sift": "sift", "fast": "brief", "gftt": "brief"}
BINARY_DESCRIPTORS = ("orb", "brief", "grief")
_CACHE_VERSION = 2


class FeatureSettings(NamedTuple):
    """How features are detected and described.

    detector: one of DETECTORS. num_features: the most features kept per image (the strongest by
    detector response). upper: use only the upper fraction of the image rows (BearNav: 0.5); None
    uses the whole image. Keypoint coordinates are always in the full image. descriptor: one of
    DESCRIPTORS; None: the detector's own (BRIEF for FAST and GFTT). upright: fix every keypoint's
    angle at 0 before describing (keypoints that then coincide are kept once). pairs: a pairs
    table file (.npz, `tempjax.features.PairTable.save`) for 'brief' or 'grief'; None: the default
    table (BRIEF's random one, or the GRIEF table shipped with tempjax). BRIEF/GRIEF drop keypoints
    closer than the table's border (28 px for a 48 px patch) to an edge of the (cropped) image.
    """

    detector: str = "orb"
    num_features: int = 2000
    upper: float | None = None
    descriptor: str | None = None
    upright: bool = False
    pairs: str | None = None

    def checked(self) -> "FeatureSettings":
        if self.detector not in DETECTORS:
            raise ValueError(f"detector must be one of {DETECTORS}, got {self.detector!r}")
        descriptor = DEFAULT_DESCRIPTOR[self.detector] if self.descriptor is None \
            else self.descriptor
        if descriptor not in DESCRIPTORS:
            raise ValueError(f"descriptor must be one of {DESCRIPTORS}, got {descriptor!r}")
        if not isinstance(self.upright, (bool, np.bool_)):
            raise TypeError(f"upright must be True or False, got {self.upright!r}")
        pairs = self.pairs
        if pairs is not None:
            if descriptor not in ("brief", "grief"):
                raise ValueError(f"pairs is a table of the 'brief' and 'grief' descriptors, not of "
                                 f"{descriptor!r}")
            pairs = str(pairs)
            _table(descriptor, pairs)  # a bad file is reported before any work
        num_features = _checks.count("num_features", self.num_features)
        if num_features == 0:
            raise ValueError("num_features must be > 0, got 0")
        upper = self.upper
        if upper is not None:
            upper = _checks.real("upper", upper)
            if not 0.0 < upper <= 1.0:
                raise ValueError(f"upper must be in (0, 1], got {upper!r}")
        return FeatureSettings(self.detector, num_features, upper, descriptor,
                               bool(self.upright), pairs)

    @property
    def binary(self) -> bool:
        """Whether the descriptors are binary (Hamming distance) rather than float (L2)."""
        descriptor = self.descriptor or DEFAULT_DESCRIPTOR.get(self.detector)
        return descriptor in BINARY_DESCRIPTORS

    @property
    def label(self) -> str:
        """e.g. 'ORB', 'upright SIFT/root-SIFT', 'FAST/GRIEF'."""
        settings = self.checked()
        own = settings.descriptor == settings.detector
        name = settings.detector.upper() + ("" if own else "/" + _NAMES[settings.descriptor])
        return ("upright " if settings.upright else "") + name

    def key(self) -> str:
        """Text identifying everything that changes the features (OpenCV's version and the pairs
        table included)."""
        settings = self.checked()
        table = ""
        if settings.descriptor in ("brief", "grief"):
            table = "/pairs" + _table(settings.descriptor, settings.pairs).digest()
        return (f"v{_CACHE_VERSION}/{settings.detector}/{settings.descriptor}"
                f"/upright{settings.upright}/n{settings.num_features}/upper{settings.upper}"
                f"{table}/opencv{cv2.__version__}")


_NAMES = {"orb": "ORB", "sift": "SIFT", "root-sift": "root-SIFT", "brief": "BRIEF",
          "grief": "GRIEF"}


@lru_cache(maxsize=16)
def _table(descriptor: str, path: str | None) -> _pairs.PairTable:
    if path is not None:
        return _pairs.load_table(path)
    return _pairs.brief_table() if descriptor == "brief" else _pairs.grief_table()


class ImageFeatures(NamedTuple):
    """Features of one image: keypoints [N, 6] float64 (x, y, size, angle, response, octave) and
    descriptors [N, D] (uint8 for the binary descriptors, float32 for SIFT and root-SIFT)."""

    keypoints: np.ndarray
    descriptors: np.ndarray

    @property
    def num_features(self) -> int:
        return len(self.keypoints)

    @property
    def binary(self) -> bool:
        return self.descriptors.dtype == np.uint8


class Matches(NamedTuple):
    """Matches of one map image against one view image, one entry per map feature.

    view_index: [N] int32 matched view feature, -1 where the map feature has no match.
    dx, dy: [N] float32 x_map - x_view and y_map - y_view in pixels (0 where unmatched).
    distance: [N] float32 descriptor distance of the match (0 where unmatched).
    """

    view_index: np.ndarray
    dx: np.ndarray
    dy: np.ndarray
    distance: np.ndarray

    @property
    def matched(self) -> np.ndarray:
        """[N] bool."""
        return self.view_index >= 0


class PairMatches(NamedTuple):
    """Matches of P (map, view) image pairs, padded to the largest map: arrays [P, K].

    valid: which entries are real map features; matched: which of those have a match.
    """

    dx: np.ndarray
    matched: np.ndarray
    valid: np.ndarray
    view_index: np.ndarray


def read_image(path) -> np.ndarray:
    """An image file as an 8-bit grey array [H, W]; ValueError naming the file if unreadable."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"{path}: image file not found")
    image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if image is None:
        raise ValueError(f"{path}: not an image OpenCV can read")
    return grey(image, name=str(path))


def grey(image, name: str = "image") -> np.ndarray:
    """An 8-bit grey copy of a grey [H, W], BGR [H, W, 3] or BGRA [H, W, 4] uint8 image."""
    image = np.asarray(image)
    if image.dtype != np.uint8:
        raise TypeError(f"{name} must be an 8-bit image (uint8), got {image.dtype}")
    if image.ndim == 3 and image.shape[2] == 1:
        image = image[:, :, 0]
    if image.ndim == 3 and image.shape[2] in (3, 4):
        code = cv2.COLOR_BGR2GRAY if image.shape[2] == 3 else cv2.COLOR_BGRA2GRAY
        image = cv2.cvtColor(image, code)
    if image.ndim != 2 or min(image.shape) == 0:
        raise ValueError(f"{name} must be a non-empty grey [H, W] or colour [H, W, 3|4] image, "
                         f"got shape {image.shape}")
    return np.ascontiguousarray(image)


def detect(image, settings: FeatureSettings = FeatureSettings()) -> ImageFeatures:
    """Detect and describe the features of one image (an array, or a path to an image file)."""
    settings = settings.checked()
    image = read_image(image) if isinstance(image, (str, Path)) else grey(image)
    return _detect(image, settings)


def _detect(image: np.ndarray, settings: FeatureSettings) -> ImageFeatures:
    rows = image.shape[0] if settings.upper is None else max(1, round(image.shape[0] * settings.upper))
    # The crop is a view of the top rows, so keypoint coordinates are those of the full image.
    crop = image[:rows]
    descriptor = settings.descriptor
    if descriptor == settings.detector and not settings.upright:
        # OpenCV's own detector and descriptor in one pass.
        extractor = _opencv(descriptor, settings.num_features)
        keypoints, descriptors = extractor.detectAndCompute(crop, None)
        if descriptors is None or not keypoints:
            return _no_features(settings)
        return _strongest(_points(keypoints), descriptors, settings.num_features)
    binary_table = _table(descriptor, settings.pairs) if descriptor in ("brief", "grief") else None
    border = _ORB_BORDER if descriptor == "orb" else 0
    border = binary_table.border if binary_table is not None else border
    mask = None
    if border and min(crop.shape) > 2 * border:
        # Detected where they can be described, so that up to num_features survive the border.
        mask = np.zeros(crop.shape, np.uint8)
        mask[border:-border, border:-border] = 255
    keypoints = _detector(settings.detector, settings.num_features).detect(crop, mask)
    points = _points(keypoints)
    if settings.upright:
        points[:, 3] = 0.0
    if settings.upright or binary_table is not None:
        # SIFT gives one keypoint per dominant orientation: upright, or described without an
        # angle, they coincide and are kept once.
        _, first = np.unique(points[:, [0, 1, 2, 5]], axis=0, return_index=True)
        points = points[np.sort(first)]
    order = np.argsort(-points[:, 4], kind="stable")[: settings.num_features]
    points = points[order]
    if binary_table is not None:
        found = _describe_binary(crop, points[:, :2], binary_table)
        # Keypoints too near the edge to be described are dropped (the mask keeps the detectors
        # away from the border; rounding can still put a subpixel keypoint on it).
        points, descriptors = points[found.inside], found.descriptors[found.inside]
    else:
        extractor = _opencv("sift" if descriptor == "root-sift" else descriptor,
                            settings.num_features)
        native = settings.detector == ("sift" if descriptor == "root-sift" else descriptor)
        # Octaves mean different things to ORB (a pyramid level) and SIFT (packed bits): another
        # detector's keypoints are described at the image's own scale.
        described, descriptors = extractor.compute(
            crop, [_keypoint(p if native else (*p[:5], 0)) for p in points])
        if descriptors is None or not described:
            return _no_features(settings)
        # OpenCV drops keypoints it cannot describe: the survivors, as arrays (with their
        # detector's octaves).
        kept = _points(described)
        if not native:
            index = {tuple(p[:3]): i for i, p in enumerate(points)}
            kept[:, 5] = points[[index[tuple(p[:3])] for p in kept], 5]
        points = kept
        if descriptor == "root-sift":
            descriptors = _root_sift(descriptors)
    if not len(points):
        return _no_features(settings)
    return _strongest(points, descriptors, settings.num_features)


# ORB describes no keypoint within its edge threshold (31 px) of an edge.
_ORB_BORDER = 32


def _opencv(name: str, num_features: int):
    if name == "orb":
        return cv2.ORB_create(nfeatures=num_features)
    return cv2.SIFT_create(nfeatures=num_features)


def _detector(name: str, num_features: int):
    if name == "fast":
        # Threshold 0 as in the GRIEF benchmark: every corner, the strongest kept afterwards.
        return cv2.FastFeatureDetector_create(threshold=0, nonmaxSuppression=True)
    if name == "gftt":
        return cv2.GFTTDetector_create(maxCorners=num_features, qualityLevel=0.01, minDistance=1,
                                       blockSize=3)
    if name == "sift":
        # All of them: upright, several of the strongest N may coincide.
        return cv2.SIFT_create()
    return _opencv(name, num_features)


def _points(keypoints) -> np.ndarray:
    # OpenCV's Python API gives keypoints only as objects; this is the one conversion per image.
    return np.array([(k.pt[0], k.pt[1], k.size, k.angle, k.response, k.octave) for k in keypoints],
                    np.float64).reshape(-1, len(KEYPOINT_FIELDS))


def _keypoint(point) -> cv2.KeyPoint:
    x, y, size, angle, response, octave = point
    return cv2.KeyPoint(float(x), float(y), float(size), float(angle), float(response),
                        int(octave))


def _root_sift(descriptors: np.ndarray) -> np.ndarray:
    """Root-SIFT (Arandjelovic and Zisserman): each SIFT row divided by its L1 norm, square-rooted,
    so that L2 distances compare them as the Hellinger kernel does; rows have unit L2 norm."""
    descriptors = np.abs(descriptors.astype(np.float32))
    norms = descriptors.sum(axis=1, keepdims=True)
    return np.sqrt(descriptors / np.where(norms > 0, norms, 1)).astype(np.float32)


def _strongest(points: np.ndarray, descriptors: np.ndarray, limit: int) -> ImageFeatures:
    """At most `limit` features: the strongest by response (ties to the earlier), in the order
    they came (OpenCV's SIFT keeps every keypoint tied with the last one, so N + 1 or more)."""
    if len(points) > limit:
        keep = np.sort(np.argsort(-points[:, 4], kind="stable")[:limit])
        points, descriptors = points[keep], descriptors[keep]
    return ImageFeatures(np.ascontiguousarray(points, np.float64),
                         np.ascontiguousarray(descriptors))


def _no_features(settings: FeatureSettings) -> ImageFeatures:
    if settings.descriptor in ("brief", "grief"):
        width, dtype = _table(settings.descriptor, settings.pairs).num_bytes, np.uint8
    else:
        width, dtype = (32, np.uint8) if settings.descriptor == "orb" else (128, np.float32)
    return ImageFeatures(np.zeros((0, len(KEYPOINT_FIELDS))), np.zeros((0, width), dtype))


class FeatureCache:
    """Features on disk, keyed by the image's pixels and the detector settings.

    The same picture under another name, or re-encoded losslessly, is found again; any change of
    the pixels, the settings or the OpenCV version computes the features anew.
    """

    def __init__(self, folder=None):
        self.folder = Path(folder) if folder is not None else default_cache_folder()

    def path(self, image: np.ndarray, settings: FeatureSettings) -> Path:
        digest = hashlib.sha256()
        digest.update(settings.key().encode())
        digest.update(repr(image.shape).encode())
        digest.update(image.tobytes())
        return self.folder / "features" / f"{digest.hexdigest()[:40]}.npz"

    def features(self, image, settings: FeatureSettings = FeatureSettings()) -> ImageFeatures:
        """The features of `image` (array or path), computed once and then read back."""
        settings = settings.checked()
        image = read_image(image) if isinstance(image, (str, Path)) else grey(image)
        path = self.path(image, settings)
        cached = _read_cached(path, np.uint8 if settings.binary else np.float32)
        if cached is not None:
            return cached
        features = _detect(image, settings)
        _write_cached(path, features)
        return features


def _read_cached(path: Path, descriptor_dtype) -> ImageFeatures | None:
    """The cached features at `path`, or None where there are none or they are damaged (a cache is
    never the only copy of anything: the caller computes them again and replaces the entry)."""
    if not path.exists():
        return None
    try:
        data = read_npz(path, ("keypoints", "descriptors"), what="a feature cache entry")
        problem = _checks.feature_arrays_problem(data["keypoints"], data["descriptors"],
                                                 (descriptor_dtype,), len(KEYPOINT_FIELDS))
        if problem is None:
            return ImageFeatures(data["keypoints"], data["descriptors"])
    except (OSError, ValueError) as error:
        problem = str(error)
    warnings.warn(f"feature cache entry {path} is damaged ({problem}); computing it again",
                  RuntimeWarning, stacklevel=3)
    return None


def _write_cached(path: Path, features: ImageFeatures) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    # Written beside its final name and renamed, so readers running at the same time never see
    # half a file.
    handle, temporary = tempfile.mkstemp(dir=path.parent, suffix=".partial")
    try:
        with os.fdopen(handle, "wb") as file:
            np.savez_compressed(file, keypoints=features.keypoints,
                                descriptors=features.descriptors)
        os.replace(temporary, path)
    except BaseException:
        Path(temporary).unlink(missing_ok=True)
        raise


def detect_all(images: Sequence, settings: FeatureSettings = FeatureSettings(), cache=None,
               show_progress: bool = True, workers: int | None = None) -> list[ImageFeatures]:
    """Features of many images (arrays or paths), in order.

    cache: a FeatureCache, a folder, None (the default folder) or False (no cache). OpenCV releases
    the interpreter while it works, so images are processed on `workers` threads (default: cores).
    """
    settings = settings.checked()
    if cache is False:
        compute = lambda image: detect(image, settings)  # noqa: E731
    else:
        store = cache if isinstance(cache, FeatureCache) else FeatureCache(cache)
        compute = lambda image: store.features(image, settings)  # noqa: E731
    images = list(images)
    workers = workers or os.cpu_count() or 1
    with ThreadPoolExecutor(max_workers=workers) as pool:
        return list(progress(pool.map(compute, images), total=len(images),
                             desc=f"{settings.label} features", enabled=show_progress))


def match(map_features: ImageFeatures, view_features: ImageFeatures, ratio: float = 0.8,
          max_dy: float = 50.0) -> Matches:
    """Match every map feature against the view's features (BearNav's direction: map queries view).

    ratio: Lowe's ratio test, nearest < ratio x second nearest (BearNav uses 0.7). max_dy: matches
    whose keypoints differ by more than this many pixels vertically are dropped.
    """
    ratio = _checks.positive("ratio", ratio)
    max_dy = _checks.non_negative("max_dy", max_dy)
    count = map_features.num_features
    unmatched = Matches(np.full(count, -1, np.int32), np.zeros(count, np.float32),
                        np.zeros(count, np.float32), np.zeros(count, np.float32))
    if map_features.binary != view_features.binary:
        raise ValueError("map and view features come from different descriptors "
                         f"({map_features.descriptors.dtype} and {view_features.descriptors.dtype})")
    if count == 0 or view_features.num_features < 2:
        # The ratio test needs two neighbours: with fewer view features nothing is matched.
        return unmatched
    binary = map_features.binary
    # The two nearest neighbours of every map descriptor, as BFMatcher.knnMatch(k=2) finds them,
    # returned as arrays.
    distance, neighbour = cv2.batchDistance(
        map_features.descriptors, view_features.descriptors,
        cv2.CV_32S if binary else cv2.CV_32F,
        normType=cv2.NORM_HAMMING if binary else cv2.NORM_L2, K=2)
    distance = distance.astype(np.float32)
    nearest = neighbour[:, 0]
    map_points = map_features.keypoints
    view_points = view_features.keypoints[nearest]
    dx = (map_points[:, 0] - view_points[:, 0]).astype(np.float32)
    dy = (map_points[:, 1] - view_points[:, 1]).astype(np.float32)
    keep = (distance[:, 0] < ratio * distance[:, 1]) & (np.abs(dy) <= max_dy)
    return Matches(np.where(keep, nearest, -1).astype(np.int32), np.where(keep, dx, 0),
                   np.where(keep, dy, 0), np.where(keep, distance[:, 0], 0))


def match_pairs(map_features: Sequence[ImageFeatures], view_features: Sequence[ImageFeatures],
                ratio: float = 0.8, max_dy: float = 50.0, show_progress: bool = True,
                num_features: int | None = None) -> PairMatches:
    """Matches of P image pairs (`map_features[p]` against `view_features[p]`) as padded [P, K]
    arrays; K = `num_features` or the largest map."""
    _checks.check_same("len(map_features)", len(map_features), "len(view_features)",
                       len(view_features))
    largest = max((f.num_features for f in map_features), default=0)
    width = largest if num_features is None else _checks.count("num_features", num_features)
    if width < largest:
        raise ValueError(f"num_features = {width} is less than the largest map's {largest}")
    pairs = len(map_features)
    dx = np.zeros((pairs, width), np.float32)
    valid = np.zeros((pairs, width), bool)
    view_index = np.full((pairs, width), -1, np.int32)
    steps = progress(zip(map_features, view_features), total=pairs, desc="matching",
                     enabled=show_progress)
    for pair, (map_side, view_side) in enumerate(steps):
        found = match(map_side, view_side, ratio, max_dy)
        count = map_side.num_features
        dx[pair, :count] = found.dx
        valid[pair, :count] = True
        view_index[pair, :count] = found.view_index
    return PairMatches(dx, view_index >= 0, valid, view_index)


def draw_matches(map_image, view_image, map_features: ImageFeatures,
                 view_features: ImageFeatures, matches: Matches, selected=None,
                 colours=((60, 200, 60), (60, 60, 230), (160, 160, 160))) -> np.ndarray:
    """The map image above the view image with lines for the matches, as a BGR array.

    selected: [N] bool over the map features; matches of selected features are drawn in
    colours[0], the others in colours[1]; unmatched selected map features get a colours[2] circle.
    """
    top, bottom = grey(map_image, "map_image"), grey(view_image, "view_image")
    width = max(top.shape[1], bottom.shape[1])
    canvas = np.zeros((top.shape[0] + bottom.shape[0], width), np.uint8)
    canvas[: top.shape[0], : top.shape[1]] = top
    canvas[top.shape[0]:, : bottom.shape[1]] = bottom
    canvas = cv2.cvtColor(canvas, cv2.COLOR_GRAY2BGR)
    count = map_features.num_features
    selected = np.ones(count, bool) if selected is None else np.asarray(selected, bool)
    _checks.check_same("len(selected)", len(selected), "map features", count)
    matched = matches.matched
    for f in np.flatnonzero(selected & ~matched):
        x, y = map_features.keypoints[f, :2]
        cv2.circle(canvas, (int(round(x)), int(round(y))), 3, colours[2], 1, cv2.LINE_AA)
    ends = view_features.keypoints[matches.view_index[matched], :2] + [0, top.shape[0]]
    lines = np.stack([map_features.keypoints[matched, :2], ends], axis=1)
    # Rejected first, so the selected matches are drawn on top.
    for chosen in (False, True):
        chosen_lines = lines[selected[matched] == chosen]
        cv2.polylines(canvas, np.round(chosen_lines).astype(np.int32), False,
                      colours[0] if chosen else colours[1], 1, cv2.LINE_AA)
    return canvas
