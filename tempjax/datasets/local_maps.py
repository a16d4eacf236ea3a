"""BearNav maps: local-map files and the path profile (OpenCV FileStorage YAML).

A route taught as `NAME` is stored as `NAME.yaml` (the path profile, key `Path`: a flat list of
distance, forward speed, angular speed and flipper speed, four numbers per change of the commands) and one
local map per map point, `NAME_<distance>.yaml`, with keys `Image` (the camera image), `Keypoints`,
`Descriptors` and, where the map was rated, `Ratings` (one number per feature).

Keypoints are read in both layouts OpenCV has written: one `[x, y, size, angle, response, octave,
class_id]` sequence per keypoint (OpenCV >= 3), or one flat sequence of 7 numbers per keypoint
(OpenCV 2.4).
"""
from __future__ import annotations

import contextlib
import re
from pathlib import Path
from typing import NamedTuple

import cv2
import numpy as np

from .. import _checks
from ..vision import ImageFeatures

PATH_FIELDS = ("distance", "forward", "angular", "flipper")
_KEYPOINT_WIDTH = 7
_MAP_NAME = re.compile(r"^(?P<name>.+)_(?P<distance>-?\d+(?:\.\d+)?)$")


class LocalMap(NamedTuple):
    """One local map: keypoints [N, 6] float64 (x, y, size, angle, response, octave), class_id [N]
    int32, descriptors [N, D], image [H, W(, C)] or None, ratings [N] float64 or None, and the
    distance along the route (m) from the file name, or None."""

    keypoints: np.ndarray
    class_id: np.ndarray
    descriptors: np.ndarray
    image: np.ndarray | None
    ratings: np.ndarray | None
    distance: float | None

    @property
    def features(self) -> ImageFeatures:
        """The map's features, ready for `tempjax.vision.match`."""
        return ImageFeatures(self.keypoints, self.descriptors)


class Route(NamedTuple):
    """A taught route: the path profile [K, 4] (or None) and its local maps sorted by distance."""

    profile: np.ndarray | None
    maps: list
    distances: np.ndarray


def _open(path) -> tuple[Path, cv2.FileStorage]:
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"{path}: file not found")
    try:
        storage = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    except (cv2.error, SystemError) as error:
        raise ValueError(f"{path}: not a readable OpenCV FileStorage file ({_reason(error)})") from None
    if not storage.isOpened():
        raise ValueError(f"{path}: not a readable OpenCV FileStorage file")
    if not storage.root().isMap():  # getNode would raise cv2.error
        storage.release()
        raise ValueError(f"{path}: not a map of named entries (an OpenCV FileStorage file whose "
                         "top level is a mapping)")
    return path, storage


def _reason(error) -> str:
    cause = error.__cause__ or error
    text = str(cause).strip().splitlines()
    return text[-1] if text else type(cause).__name__


def read_local_map(path) -> LocalMap:
    """Read a BearNav local-map file; ValueError naming the file (and key) when it cannot be used."""
    path, storage = _open(path)
    try:
        keypoints = _keypoints(path, storage.getNode("Keypoints"))
        descriptors = _matrix(path, storage, "Descriptors", required=True)
        image = _matrix(path, storage, "Image", required=False)
        ratings = _numbers(path, storage.getNode("Ratings"), "Ratings")
    except cv2.error as error:
        raise ValueError(f"{path}: not a readable local map ({_reason(error)})") from None
    finally:
        storage.release()
    if len(descriptors) != len(keypoints):
        raise ValueError(f"{path}: {len(keypoints)} keypoints but {len(descriptors)} descriptor "
                         "rows; they must agree")
    if ratings is not None and len(ratings) != len(keypoints):
        raise ValueError(f"{path}: {len(keypoints)} keypoints but {len(ratings)} ratings; they "
                         "must agree")
    bad = ~np.isfinite(keypoints)
    if bad.any():
        row, column = np.argwhere(bad)[0]
        value = float(keypoints[row, column])
        raise ValueError(f"{path}: Keypoints[{row}][{column}] = {value!r} is not finite")
    class_id = keypoints[:, 6]
    bad = _not_int32(class_id)
    if bad.any():
        row = int(np.flatnonzero(bad)[0])
        raise ValueError(f"{path}: Keypoints[{row}][6] = {float(class_id[row])!r} is not a "
                         "class_id (an integer int32 holds)")
    if descriptors.dtype != np.uint8:
        descriptors = _float32_descriptors(path, descriptors)
    name = _MAP_NAME.match(path.stem)
    return LocalMap(keypoints[:, :6].copy(), class_id.astype(np.int32), descriptors, image,
                    ratings, float(name.group("distance")) if name else None)


def _float32_descriptors(path: Path, descriptors: np.ndarray) -> np.ndarray:
    """Descriptors other than uint8 as float32, refusing (naming the file) values that are not
    finite or that float32 would round or make infinite."""
    try:
        descriptors = _checks.as_float32_values("Descriptors", descriptors)
        _checks.check_finite("Descriptors", descriptors)
    except ValueError as error:
        raise ValueError(f"{path}: {error}") from None
    return descriptors.astype(np.float32)


def _keypoints(path: Path, node) -> np.ndarray:
    if node.empty() or node.isNone():
        raise ValueError(f"{path}: no 'Keypoints' entry")
    if not node.isSeq():
        raise ValueError(f"{path}: 'Keypoints' is not a sequence")
    count = node.size()
    if count == 0:
        return np.zeros((0, _KEYPOINT_WIDTH))
    if node.at(0).isSeq():
        # FileStorage's Python API has no bulk read of sequences; one conversion per keypoint.
        rows = [_numbers(path, node.at(i), f"Keypoints[{i}]") for i in range(count)]
        for i, row in enumerate(rows):
            if len(row) != _KEYPOINT_WIDTH:
                raise ValueError(f"{path}: Keypoints[{i}] has {len(row)} numbers, expected "
                                 f"{_KEYPOINT_WIDTH} (x, y, size, angle, response, octave, class_id)")
        return np.array(rows, np.float64)
    flat = _numbers(path, node, "Keypoints")
    if len(flat) % _KEYPOINT_WIDTH:
        raise ValueError(f"{path}: 'Keypoints' has {len(flat)} numbers, not a multiple of "
                         f"{_KEYPOINT_WIDTH} (x, y, size, angle, response, octave, class_id)")
    return flat.reshape(-1, _KEYPOINT_WIDTH)


def _numbers(path: Path, node, key: str) -> np.ndarray | None:
    """A sequence of numbers (or a matrix) as float64 [N]; None when the entry is absent."""
    if node.empty() or node.isNone():
        return None
    if node.isSeq():
        values = []
        for i in range(node.size()):
            item = node.at(i)
            if not (item.isInt() or item.isReal()):
                raise ValueError(f"{path}: {key}[{i}] is not a number")
            values.append(item.real())
        return np.array(values, np.float64)
    if node.isMap():
        matrix = _mat(path, node, key)
        if matrix is not None:
            return np.asarray(matrix, np.float64).reshape(-1)
    raise ValueError(f"{path}: {key!r} is neither a sequence of numbers nor a matrix")


def _matrix(path: Path, storage, key: str, required: bool) -> np.ndarray | None:
    node = storage.getNode(key)
    if node.empty() or node.isNone():
        if required:
            raise ValueError(f"{path}: no {key!r} entry")
        return None
    matrix = _mat(path, node, key) if node.isMap() else None
    if matrix is None:
        raise ValueError(f"{path}: {key!r} is not an OpenCV matrix")
    if matrix.ndim == 1:
        matrix = matrix.reshape(-1, 1)
    return matrix


# Matrices stored other than as a list of numbers (base64) are read up to this many elements.
_MAX_ELEMENTS = 1 << 28


def _mat(path: Path, node, key: str) -> np.ndarray | None:
    """node.mat() of an OpenCV matrix entry, its declared size checked against its data first
    (OpenCV would otherwise try to allocate what the header declares) and OpenCV's errors given
    as ValueError naming the file and key."""
    sizes = []
    for field in ("rows", "cols"):
        item = node.getNode(field)
        if not item.isInt() or item.real() < 0:
            raise ValueError(f"{path}: {key!r} is not an OpenCV matrix ({field!r} is not a "
                             "non-negative integer)")
        sizes.append(int(item.real()))
    kind = node.getNode("dt")
    channels = re.match(r"\s*(\d*)", kind.string() if kind.isString() else "").group(1)
    declared = sizes[0] * sizes[1] * (int(channels) if channels else 1)
    data = node.getNode("data")
    stored = data.size() if data.isSeq() else None
    if stored is not None and declared != stored:
        raise ValueError(f"{path}: {key!r} declares {sizes[0]} x {sizes[1]} x "
                         f"{int(channels) if channels else 1} values but holds {stored}")
    if stored is None and declared > _MAX_ELEMENTS:
        raise ValueError(f"{path}: {key!r} declares {declared} values, more than the "
                         f"{_MAX_ELEMENTS} read from a file")
    try:
        return node.mat()
    except (cv2.error, SystemError, MemoryError) as error:
        raise ValueError(f"{path}: {key!r} is not a readable OpenCV matrix "
                         f"({_reason(error)})") from None


def write_local_map(path, features: ImageFeatures, image=None, ratings=None,
                    class_id=None) -> None:
    """Write a local map as BearNav reads it (keypoints one sequence each, as OpenCV >= 3 writes).

    features: keypoints [N, 6] (octave an integer), descriptors [N, D] uint8 or float32; ratings
    [N] and class_id [N] integers, optional. What the file cannot hold, or a path that cannot be
    written, is a ValueError (TypeError for arrays that are not numbers)."""
    path = Path(path)
    keypoints = _checks.as_numeric("features.keypoints", features.keypoints).astype(np.float64)
    problem = _checks.feature_arrays_problem(keypoints, features.descriptors,
                                             keypoint_width=_KEYPOINT_WIDTH - 1)
    if problem is not None:
        raise ValueError(f"features: {problem}")
    count = len(keypoints)
    _check_int32("features.keypoints", keypoints[:, 5], column=5)  # the octave
    if class_id is None:
        class_id = np.full(count, -1)
    else:
        class_id = _checks.as_numeric("class_id", class_id, ndim=1)
        _checks.check_same("len(class_id)", len(class_id), "the number of features", count)
        _check_int32("class_id", class_id)
    if ratings is not None:
        ratings = _checks.as_numeric("ratings", ratings).astype(np.float64).reshape(-1)
        if len(ratings) != count:
            raise ValueError(f"ratings has {len(ratings)} entries but there are {count} features")
        _checks.check_finite("ratings", ratings)
    with _written(path) as storage:
        if image is not None:
            storage.write("Image", _checks.as_numeric("image", image))
        storage.startWriteStruct("Keypoints", cv2.FILE_NODE_SEQ)
        for row, label in zip(keypoints, class_id):
            storage.startWriteStruct("", cv2.FILE_NODE_SEQ | cv2.FILE_NODE_FLOW)
            for value in row[:5]:
                storage.write("", float(value))
            storage.write("", int(row[5]))
            storage.write("", int(label))
            storage.endWriteStruct()
        storage.endWriteStruct()
        storage.write("Descriptors", np.asarray(features.descriptors))
        if ratings is not None:
            _write_sequence(storage, "Ratings", ratings)


def _check_int32(name: str, values: np.ndarray, column: int | None = None) -> None:
    """Raise naming the first of `values` (column `column` of `name`, where given) that is not
    an integer int32 holds (the file's integers, and OpenCV's)."""
    bad = _not_int32(values)
    if bad.any():
        index = int(np.flatnonzero(bad)[0])
        where = f"[{index}]" if column is None else f"[{index}, {column}]"
        raise ValueError(f"{name}{where} = {values[index].item()!r} is not an integer int32 "
                         "holds")


def _not_int32(values: np.ndarray) -> np.ndarray:
    values = np.asarray(values, np.float64)
    info = np.iinfo(np.int32)
    return (values != np.round(values)) | (values < info.min) | (values > info.max)


@contextlib.contextmanager
def _written(path: Path):
    """An OpenCV FileStorage writing beside `path`, renamed to it when the block succeeds (a
    reader never sees half a file); OpenCV's errors are ValueErrors naming `path`."""
    if not path.parent.is_dir():
        raise ValueError(f"{path}: cannot be written (there is no folder {path.parent})")
    temporary = path.with_name(path.name + ".partial.yaml")
    try:
        storage = cv2.FileStorage(str(temporary), cv2.FILE_STORAGE_WRITE)
    except cv2.error as error:
        raise ValueError(f"{path}: cannot be written ({_reason(error)})") from None
    if not storage.isOpened():
        raise ValueError(f"{path}: cannot be written (is its folder there and writable?)")
    try:
        yield storage
        storage.release()
        temporary.replace(path)
    except (cv2.error, OSError) as error:
        reason = error.strerror if isinstance(error, OSError) else _reason(error)
        raise ValueError(f"{path}: cannot be written ({reason})") from None
    finally:
        storage.release()
        temporary.unlink(missing_ok=True)


def read_path_profile(path) -> np.ndarray:
    """The path profile [K, 4]: distance (m), forward, angular and flipper speed per command change."""
    path, storage = _open(path)
    try:
        values = _numbers(path, storage.getNode("Path"), "Path")
    finally:
        storage.release()
    if values is None:
        raise ValueError(f"{path}: no 'Path' entry")
    if len(values) % len(PATH_FIELDS):
        raise ValueError(f"{path}: 'Path' has {len(values)} numbers, not a multiple of "
                         f"{len(PATH_FIELDS)} ({', '.join(PATH_FIELDS)})")
    return values.reshape(-1, len(PATH_FIELDS))


def write_path_profile(path, profile) -> None:
    """Write a path profile [K, 4] (distance, forward, angular, flipper)."""
    profile = _checks.as_numeric("profile", profile).astype(np.float64)
    if profile.ndim != 2 or profile.shape[1] != len(PATH_FIELDS):
        raise ValueError(f"profile must have shape (K, {len(PATH_FIELDS)}), got {profile.shape}")
    _checks.check_finite("profile", profile)
    with _written(Path(path)) as storage:
        _write_sequence(storage, "Path", profile.reshape(-1))


def _write_sequence(storage, key: str, values) -> None:
    storage.startWriteStruct(key, cv2.FILE_NODE_SEQ | cv2.FILE_NODE_FLOW)
    for value in values:
        storage.write("", float(value))
    storage.endWriteStruct()


def read_route(prefix) -> Route:
    """A taught route `prefix` (e.g. `maps/park`): `prefix.yaml` when present and every
    `prefix_<distance>.yaml`, sorted by distance."""
    prefix = Path(prefix)
    folder = prefix.parent
    files = []
    for candidate in folder.glob(f"{prefix.name}_*.yaml"):
        name = _MAP_NAME.match(candidate.stem)
        if name and name.group("name") == prefix.name:
            files.append((float(name.group("distance")), candidate))
    if not files:
        raise ValueError(f"{folder}: no local maps named {prefix.name}_<distance>.yaml")
    files.sort()
    profile_path = prefix.with_name(prefix.name + ".yaml")
    profile = read_path_profile(profile_path) if profile_path.is_file() else None
    return Route(profile, [read_local_map(path) for _, path in files],
                 np.array([distance for distance, _ in files]))
