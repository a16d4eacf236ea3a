"""History: what happened to every map feature at every traversal, in the map or the event layout.

Map layout: the route has M local maps; map m was visited at `visit_times[m, :T]`; feature f belongs to
map `feature_map[f]` and has a state at every visit of its map. Event layout: every feature has its own
times. States: +1 matched correctly, 0 not matched, -1 matched incorrectly.

Times are absolute seconds on the user's clock. A History stores an exact integer `origin` and float32
offsets from it; the kernels only ever see the offsets.
"""
from __future__ import annotations

import math
import re
import zipfile
import zlib
from pathlib import Path
from typing import NamedTuple

import numpy as np

from . import _checks
from ._aligned import aligned_zeros
from ._time import TIME_LIMIT, as_origin, bucket, checked_offsets, earliest, to_absolute, warn_time_scale

KEYPOINT_FIELDS = ("x", "y", "size", "angle", "response", "octave")
_FORMAT_VERSION = 1


class Observations(NamedTuple):
    """A History as arrays for the kernels.

    states: [F, T] int8, 0 wherever the observation is not valid (kernels may rely on it).
    times: [G, T] float32 seconds since the history's origin. mask: [G, T] bool.
    group: [F] int32, the row of `times`/`mask` of every feature (its map), or None in the event layout,
    where G = F and row f belongs to feature f.
    """

    states: np.ndarray
    times: np.ndarray
    mask: np.ndarray
    group: np.ndarray | None

    @property
    def feature_mask(self):
        """[F, T] validity of every feature's observations."""
        return self.mask if self.group is None else self.mask[self.group]

    @property
    def feature_times(self):
        """[F, T] offsets of every feature's observations."""
        return self.times if self.group is None else self.times[self.group]


class History:
    """Observations of F features over T steps; build it with `from_maps` or `from_events`."""

    __hash__ = None

    def __init__(self, states, offsets, mask, origin, feature_map=None, keypoints=None, ids=None):
        # Trusted constructor: the public builders validate first. A state or time where the mask says
        # nothing was observed is not an observation; both are stored as 0.
        # The arrays are stored once, already padded to the shape buckets and 64-byte aligned, so the
        # kernels take them as they are: no padding copy per call, and on the CPU the device adopts
        # the host memory without a copy. The public views are the unpadded corners.
        features, steps = states.shape
        rows = len(mask)
        padded_features = bucket(features)
        padded_rows = padded_features if feature_map is None else bucket(rows)
        padded_steps = bucket(steps)
        padded_states = aligned_zeros((padded_features, padded_steps), np.int8)
        padded_offsets = aligned_zeros((padded_rows, padded_steps), np.float32)
        padded_mask = aligned_zeros((padded_rows, padded_steps), np.bool_)
        feature_mask = mask if feature_map is None else mask[feature_map]
        np.copyto(padded_states[:features, :steps], states, where=feature_mask)
        np.copyto(padded_offsets[:rows, :steps], offsets, where=mask)
        padded_mask[:rows, :steps] = mask
        padded_group = None
        if feature_map is not None:
            padded_group = aligned_zeros((padded_features,), np.int32)
            padded_group[:features] = feature_map
        self._padded = Observations(padded_states, padded_offsets, padded_mask, padded_group)
        self._states = padded_states[:features, :steps]
        self._offsets = padded_offsets[:rows, :steps]
        self._mask = padded_mask[:rows, :steps]
        self._origin = int(origin)
        self._feature_map = None if feature_map is None else padded_group[:features]
        self._keypoints = keypoints
        self._ids = ids

    @classmethod
    def _of_padded(cls, padded: Observations, features: int, rows: int, steps: int, origin: int,
                   keypoints=None, ids=None) -> "History":
        """Trusted: a History adopting arrays already padded to the shape buckets, 64-byte aligned
        and 0 wherever the mask is False (a store's blocks, read in place): no copy."""
        self = cls.__new__(cls)
        self._padded = padded
        self._states = padded.states[:features, :steps]
        self._offsets = padded.times[:rows, :steps]
        self._mask = padded.mask[:rows, :steps]
        self._origin = int(origin)
        self._feature_map = None if padded.group is None else padded.group[:features]
        self._keypoints = keypoints
        self._ids = ids
        return self

    # -- builders ---------------------------------------------------------------------------------

    @classmethod
    def from_maps(cls, visit_times, states, feature_map, visit_mask=None, origin=None,
                  keypoints=None, ids=None) -> "History":
        """Map layout.

        visit_times: [M, T] absolute seconds of the visits of each map. states: [F, T] in {-1, 0, 1}.
        feature_map: [F] map index of each feature. visit_mask: [M, T] bool, which visits happened
        (default: all). origin: exact integer seconds (default: floor of the earliest visit time).
        keypoints: optional [F, 6] (x, y, size, angle, response, octave). ids: optional [F] strings.
        """
        visit_times = _checks.as_numeric("visit_times", visit_times, ndim=2)
        num_maps, num_steps = visit_times.shape
        visit_mask = (np.ones(visit_times.shape, bool) if visit_mask is None
                      else _checks.as_mask("visit_mask", visit_mask, visit_times.shape))
        _checks.check_finite("visit_times", visit_times, where=visit_mask)
        states = _checks.as_numeric("states", states, ndim=2)
        _checks.check_same("states.shape[1]", states.shape[1], "visit_times.shape[1]", num_steps)
        states = _checks.as_states("states", states)
        feature_map = _checks.as_indices("feature_map", feature_map, num_maps)
        _checks.check_same("len(feature_map)", len(feature_map), "states.shape[0]", len(states))
        origin = earliest(visit_times, visit_mask) if origin is None else as_origin("origin", origin)
        offsets = checked_offsets("visit_times", visit_times, origin, visit_mask)
        warn_time_scale("visit_times", visit_times, visit_mask, num_steps)
        return cls(states, offsets, visit_mask, origin, feature_map,
                   _keypoints(keypoints, len(states)), _ids(ids, len(states)))

    @classmethod
    def from_events(cls, times, states, mask=None, origin=None, keypoints=None, ids=None) -> "History":
        """Event layout: times [F, T] absolute seconds, states [F, T], mask [F, T] (default: all)."""
        times = _checks.as_numeric("times", times, ndim=2)
        mask = (np.ones(times.shape, bool) if mask is None
                else _checks.as_mask("mask", mask, times.shape))
        _checks.check_finite("times", times, where=mask)
        states = _checks.as_numeric("states", states, ndim=2)
        if states.shape != times.shape:
            raise ValueError(f"states has shape {states.shape} but times has {times.shape}; "
                             "they must agree")
        states = _checks.as_states("states", states)
        origin = earliest(times, mask) if origin is None else as_origin("origin", origin)
        offsets = checked_offsets("times", times, origin, mask)
        warn_time_scale("times", times, mask, times.shape[1])
        return cls(states, offsets, mask, origin, None, _keypoints(keypoints, len(states)),
                   _ids(ids, len(states)))

    # -- views --------------------------------------------------------------------------------------

    @property
    def layout(self) -> str:
        """'maps' or 'events'."""
        return "events" if self._feature_map is None else "maps"

    @property
    def num_features(self) -> int:
        return self._states.shape[0]

    @property
    def num_steps(self) -> int:
        """T: visits per map (map layout) or observation slots per feature (event layout)."""
        return self._states.shape[1]

    @property
    def num_maps(self) -> int | None:
        return None if self._feature_map is None else self._mask.shape[0]

    @property
    def origin(self) -> int:
        """Exact integer seconds that every stored offset is relative to."""
        return self._origin

    @property
    def states(self) -> np.ndarray:
        """[F, T] int8."""
        return self._states

    @property
    def feature_map(self) -> np.ndarray | None:
        """[F] int32 map of each feature (map layout), else None."""
        return self._feature_map

    @property
    def mask(self) -> np.ndarray:
        """[F, T] bool: which observations are valid, in both layouts."""
        return self.observations().feature_mask

    @property
    def visit_mask(self) -> np.ndarray:
        """[M, T] bool (map layout only)."""
        self._require_maps("visit_mask")
        return self._mask

    @property
    def visit_times(self) -> np.ndarray:
        """[M, T] float64 absolute seconds of every visit (map layout only; 0 where not visited)."""
        self._require_maps("visit_times")
        return to_absolute(self._offsets, self._origin)

    @property
    def times(self) -> np.ndarray:
        """[F, T] float64 absolute seconds of every observation, in both layouts."""
        return to_absolute(self.observations().feature_times, self._origin)

    @property
    def keypoints(self) -> np.ndarray | None:
        """[F, 6] float64 (x, y, size, angle, response, octave), or None."""
        return self._keypoints

    @property
    def ids(self) -> np.ndarray | None:
        """[F] string ids, or None."""
        return self._ids

    @property
    def num_observations(self) -> int:
        if self._feature_map is None:
            return int(self._mask.sum())
        return int(self._mask.sum(axis=1)[self._feature_map].sum())

    @property
    def nbytes(self) -> int:
        """Bytes of the arrays the kernels read (states, times, mask, feature map)."""
        return sum(a.nbytes for a in self.observations() if a is not None)

    def observations(self, pad: bool = False, num_features: int | None = None) -> Observations:
        """The arrays for the kernels, padded to shape buckets when `pad` (padding adds masked steps,
        empty maps and zero-state features, which change no result)."""
        if not pad:
            return Observations(self._states, self._offsets, self._mask, self._feature_map)
        num_features = (bucket(self.num_features) if num_features is None
                        else _checks.count("num_features", num_features))
        stored = len(self._padded.states)
        if num_features > stored:
            try:
                return pad_observations(self._padded, num_features)
            except MemoryError:
                raise ValueError(f"num_features = {num_features}: the padded arrays do not fit "
                                 "in memory") from None
        if num_features < self.num_features:
            raise ValueError(f"num_features = {num_features} is less than the history's "
                             f"{self.num_features}")
        if num_features == stored:
            return self._padded
        rows = slice(None) if self.layout == "maps" else slice(num_features)
        states, times, mask, group = self._padded
        return Observations(states[:num_features], times[rows], mask[rows],
                            None if group is None else group[:num_features])

    def __repr__(self) -> str:
        maps = f", num_maps={self.num_maps}" if self.num_maps is not None else ""
        return (f"History(layout={self.layout!r}, num_features={self.num_features}, "
                f"num_steps={self.num_steps}{maps}, origin={self.origin})")

    def __eq__(self, other) -> bool:
        if not isinstance(other, History):
            return NotImplemented
        return (self._origin == other._origin and self.layout == other.layout
                and all(_same(a, b) for a, b in zip(self._fields(), other._fields())))

    def _fields(self):
        return (self._states, self._offsets, self._mask, self._feature_map, self._keypoints,
                self._ids)

    def _require_maps(self, what: str) -> None:
        if self._feature_map is None:
            raise ValueError(f"{what} exists only in the map layout; this history is event-layout")

    def _replace(self, **changes) -> "History":
        fields = dict(states=self._states, offsets=self._offsets, mask=self._mask,
                      origin=self._origin, feature_map=self._feature_map,
                      keypoints=self._keypoints, ids=self._ids)
        fields.update(changes)
        return History(**fields)

    # -- selection and growth -------------------------------------------------------------------

    def window(self, start=None, stop=None) -> "History":
        """Only the observations with start <= time < stop (absolute seconds; None: unbounded).

        Steps left with no valid observation are removed; the origin is kept.
        """
        absolute = to_absolute(self._offsets, self._origin)
        keep = self._mask.copy()
        if start is not None:
            keep &= absolute >= _checks.real("start", start)
        if stop is not None:
            keep &= absolute < _checks.real("stop", stop)
        steps = keep.any(axis=0)
        return self._replace(states=self._states[:, steps], offsets=self._offsets[:, steps],
                             mask=keep[:, steps])

    def before(self, time) -> "History":
        """Observations strictly before `time` (a training split)."""
        return self.window(stop=time)

    def after(self, time) -> "History":
        """Observations at or after `time` (a test split)."""
        return self.window(start=time)

    def step(self, index: int) -> "History":
        """The one-step history of step `index` (a traversal in the map layout), same origin."""
        index = _checks.count("index", index)
        if index >= self.num_steps:
            raise ValueError(f"index = {index} is outside [0, {self.num_steps})")
        columns = slice(index, index + 1)
        return self._replace(states=self._states[:, columns], offsets=self._offsets[:, columns],
                             mask=self._mask[:, columns])

    def append_visit(self, times, states, visited=None) -> "History":
        """One more step: a traversal (map layout: `times` [M], `visited` [M]) or one observation per
        feature (event layout: `times` [F], `visited` [F]); `states` [F]. Absolute seconds."""
        states, offsets, visited = checked_visit(times, states, visited, len(self._mask),
                                                 self.num_features, self._origin)
        return self._replace(
            states=np.concatenate([self._states, states[:, None]], axis=1),
            offsets=np.concatenate([self._offsets, offsets[:, None]], axis=1),
            mask=np.concatenate([self._mask, visited[:, None]], axis=1))

    # -- files ----------------------------------------------------------------------------------

    def save(self, path) -> None:
        """Write a lossless .npz file."""
        arrays = dict(format_version=np.int64(_FORMAT_VERSION), origin=np.int64(self._origin),
                      states=self._states, offsets=self._offsets, mask=self._mask)
        if self._feature_map is not None:
            arrays["feature_map"] = self._feature_map
        if self._keypoints is not None:
            arrays["keypoints"] = self._keypoints
        if self._ids is not None:
            arrays["ids"] = self._ids
        with open(path, "wb") as file:
            np.savez_compressed(file, **arrays)

    @classmethod
    def load(cls, path) -> "History":
        """Read a file written by `save`, validated as the builders validate; a ValueError names
        the file for anything damaged or inconsistent."""
        fields = read_npz(path, _REQUIRED, _OPTIONAL, "a tempjax history file")
        try:
            return _validated(fields)
        except (TypeError, ValueError) as error:
            raise ValueError(f"{path}: not a tempjax history file, or a damaged one: {error}") from None


_REQUIRED = ("format_version", "origin", "states", "offsets", "mask")
_OPTIONAL = ("feature_map", "keypoints", "ids")
_HEADER_READERS = {(1, 0): np.lib.format.read_array_header_1_0,
                   (2, 0): np.lib.format.read_array_header_2_0}


def checked_visit(times, states, visited, rows: int, num_features: int, origin: int):
    """One visit as `History.append_visit` takes it, checked: `times` [rows] absolute seconds,
    `states` [num_features], `visited` [rows] or None (all). Returns (states [F], offsets [rows]
    float32 seconds since `origin`, visited [rows] bool)."""
    times = _checks.as_numeric("times", times, ndim=1)
    _checks.check_same("len(times)", len(times), "rows of the history", rows)
    visited = (np.ones(rows, bool) if visited is None
               else _checks.as_mask("visited", visited, (rows,)))
    _checks.check_finite("times", times, where=visited)
    states = _checks.as_numeric("states", states, ndim=1)
    _checks.check_same("len(states)", len(states), "num_features", num_features)
    states = _checks.as_states("states", states)
    return states, checked_offsets("times", times, origin, visited), visited


def read_npz(path, required, optional=(), what: str = "the expected .npz file") -> dict:
    """The arrays of an .npz file holding the `required` and some of the `optional` names only
    (`optional`: names, or a compiled pattern that the other names match in full), each member's
    declared size checked against the archive's before anything is allocated and nothing pickled
    loaded; damage of any kind is a ValueError naming the file (so that a cache can recompute the
    entry)."""
    path = Path(path)
    try:
        with zipfile.ZipFile(path) as archive:
            members = {info.filename: info for info in archive.infolist()}
            for name in members:
                if not name.endswith(".npy") or not _member_allowed(name[:-4], required, optional):
                    raise ValueError(f"unexpected member {name!r}")
            missing = [key for key in required if key + ".npy" not in members]
            if missing:
                raise ValueError(f"missing {missing}")
            fields = {}
            for name, info in members.items():
                with archive.open(info) as member:
                    version = np.lib.format.read_magic(member)
                    if version not in _HEADER_READERS:
                        raise ValueError(f"{name} has an unknown .npy version {version}")
                    shape, _, dtype = _HEADER_READERS[version](member)
                    if dtype.hasobject:
                        raise ValueError(f"{name} holds Python objects")
                    declared = math.prod(shape) * dtype.itemsize
                    if declared > info.file_size:
                        raise ValueError(f"{name} declares {shape} of {dtype} ({declared} bytes) "
                                         f"in a member of {info.file_size} bytes")
                with archive.open(info) as member:
                    fields[name[:-4]] = np.lib.format.read_array(member, allow_pickle=False)
    except FileNotFoundError:
        raise ValueError(f"{path}: file not found") from None
    except IsADirectoryError:
        raise ValueError(f"{path}: is a folder, not {what}") from None
    except (OSError, ValueError, EOFError, KeyError, zipfile.BadZipFile, zlib.error,
            MemoryError, NotImplementedError, RuntimeError) as error:
        raise ValueError(f"{path}: not {what} ({error})") from None
    return fields


def _member_allowed(key: str, required, optional) -> bool:
    if key in required:
        return True
    if isinstance(optional, re.Pattern):
        return optional.fullmatch(key) is not None
    return key in optional


def _validated(fields: dict) -> History:
    version = _scalar_integer("format_version", fields["format_version"])
    if version > _FORMAT_VERSION:
        raise ValueError(f"written by a newer tempjax (format {version})")
    if version < 1:
        raise ValueError(f"format_version = {version} is not a tempjax format")
    origin = _scalar_integer("origin", fields["origin"])
    states = _checks.as_states("states", _checks.as_numeric("states", fields["states"], ndim=2))
    offsets = _checks.as_numeric("offsets", fields["offsets"], ndim=2)
    feature_map = fields.get("feature_map")
    if feature_map is None:
        rows_shape = states.shape
    else:
        rows_shape = (len(_checks.as_numeric("mask", fields["mask"], ndim=2)), states.shape[1])
    if offsets.shape != rows_shape:
        raise ValueError(f"offsets has shape {offsets.shape}, expected {rows_shape}")
    mask = _checks.as_mask("mask", fields["mask"], rows_shape)
    _checks.check_finite("offsets", offsets, where=mask)
    if feature_map is not None:
        feature_map = _checks.as_indices("feature_map", feature_map, rows_shape[0])
        _checks.check_same("len(feature_map)", len(feature_map), "states.shape[0]", len(states))
    # The offsets must be float32 values (as saved) and their absolute times within range.
    exact = offsets.astype(np.float64)
    rounded = exact.astype(np.float32)
    if not np.array_equal(np.where(mask, rounded, 0), np.where(mask, exact, 0)):
        raise ValueError("offsets are not float32 values")
    if not -TIME_LIMIT <= origin <= TIME_LIMIT:
        raise ValueError(f"origin = {origin} s is beyond +-2**53 s, the times tempjax holds")
    absolute = to_absolute(rounded, origin)
    beyond = mask & (np.abs(absolute) > TIME_LIMIT)
    if beyond.any():
        raise ValueError(f"offsets put times beyond +-2**53 s (origin {origin} s, offset "
                         f"{float(rounded[beyond][0])!r} s)")
    warn_time_scale("times", absolute, mask, states.shape[1])
    return History(states, rounded, mask, origin, feature_map,
                   _keypoints(fields.get("keypoints"), len(states)),
                   _ids(fields.get("ids"), len(states)))


def _scalar_integer(name: str, value: np.ndarray) -> int:
    if value.shape != () or not np.issubdtype(value.dtype, np.integer):
        raise ValueError(f"{name} must be an integer scalar, got {value.dtype} of shape "
                         f"{value.shape}")
    return int(value)


def pad_observations(obs: Observations, num_features: int) -> Observations:
    """Pad to `num_features` features, bucketed steps and (map layout) bucketed maps."""
    features, steps = obs.states.shape
    rows = len(obs.mask)
    padded_steps = bucket(steps)
    padded_rows = num_features if obs.group is None else bucket(rows)
    if num_features < features:
        raise ValueError(f"num_features = {num_features} is less than the history's {features}")
    extra_steps = padded_steps - steps
    states = np.pad(obs.states, ((0, num_features - features), (0, extra_steps)))
    times = np.pad(obs.times, ((0, padded_rows - rows), (0, extra_steps)))
    mask = np.pad(obs.mask, ((0, padded_rows - rows), (0, extra_steps)))
    group = None if obs.group is None else np.pad(obs.group, (0, num_features - features))
    return Observations(states, times, mask, group)


def _same(a, b) -> bool:
    if a is None or b is None:
        return a is None and b is None
    return a.shape == b.shape and a.dtype.kind == b.dtype.kind and bool(np.all(a == b))


def _keypoints(keypoints, num_features: int):
    if keypoints is None:
        return None
    keypoints = _checks.as_numeric("keypoints", keypoints, ndim=2).astype(np.float64)
    if keypoints.shape != (num_features, len(KEYPOINT_FIELDS)):
        raise ValueError(f"keypoints must have shape ({num_features}, {len(KEYPOINT_FIELDS)}) "
                         f"({', '.join(KEYPOINT_FIELDS)}), got {keypoints.shape}")
    _checks.check_finite("keypoints", keypoints)
    return keypoints


def _ids(ids, num_features: int):
    if ids is None:
        return None
    ids = _checks.as_array("ids", ids)
    if ids.ndim != 1 or len(ids) != num_features:
        raise ValueError(f"ids must have shape ({num_features},), got {ids.shape}")
    return ids.astype(str)
