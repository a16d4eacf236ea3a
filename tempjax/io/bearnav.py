"""The BearNav history text format.

One line per map feature: `id x y size angle response octave` followed by `time state` pairs, separated
by whitespace (state +1 matched correctly, 0 not matched, -1 matched incorrectly). Features may have
different numbers of pairs; the history is read in the event layout.
"""
from __future__ import annotations

import math
import warnings
from pathlib import Path

import numpy as np

from .._time import TIME_LIMIT
from ..history import KEYPOINT_FIELDS, History
from ._text import text_lines

_HEAD = 1 + len(KEYPOINT_FIELDS)


def read_history(path) -> History:
    """Read a BearNav history file; a malformed line raises ValueError with its line number."""
    path = Path(path)
    ids, keypoints, times, states = [], [], [], []
    for number, line in text_lines(path):
        fields = line.split()
        if not fields:
            continue
        feature_id, point, feature_times, feature_states = _parse_line(path, number, fields)
        ids.append(feature_id)
        keypoints.append(point)
        times.append(feature_times)
        states.append(feature_states)
    if not ids:
        raise ValueError(f"{path}: no features (the file is empty)")
    steps = max(len(t) for t in times)
    time_array = np.zeros((len(ids), steps), np.float64)
    state_array = np.zeros((len(ids), steps), np.int8)
    mask = np.zeros((len(ids), steps), bool)
    for row, (feature_times, feature_states) in enumerate(zip(times, states)):
        time_array[row, : len(feature_times)] = feature_times
        state_array[row, : len(feature_states)] = feature_states
        mask[row, : len(feature_times)] = True
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        history = History.from_events(time_array, state_array, mask,
                                      keypoints=np.array(keypoints), ids=np.array(ids))
    for warning in caught:  # said of the file
        warnings.warn(f"{path}: {warning.message}", warning.category, stacklevel=2)
    return history


def _parse_line(path, number, fields):
    where = f"{path}, line {number}"
    if len(fields) < _HEAD:
        raise ValueError(f"{where}: expected an id and {len(KEYPOINT_FIELDS)} keypoint fields "
                         f"({' '.join(KEYPOINT_FIELDS)}) before the time/state pairs, found "
                         f"{len(fields)} field(s)")
    if (len(fields) - _HEAD) % 2:
        raise ValueError(f"{where}: {len(fields)} fields; expected {_HEAD} plus time/state pairs, "
                         f"so the last pair is incomplete")
    point = [_number(where, column + 2, name, fields[column + 1])
             for column, name in enumerate(KEYPOINT_FIELDS)]
    pairs = fields[_HEAD:]
    feature_times = [_time(where, _HEAD + 2 * k + 1, k + 1, text)
                     for k, text in enumerate(pairs[0::2])]
    feature_states = [_state(where, _HEAD + 2 * k + 2, k + 1, text)
                      for k, text in enumerate(pairs[1::2])]
    return fields[0], point, feature_times, feature_states


def _number(where, column, name, text) -> float:
    try:
        value = float(text)
    except ValueError:
        raise ValueError(f"{where}, field {column} ({name}): {text!r} is not a number") from None
    if not math.isfinite(value):
        raise ValueError(f"{where}, field {column} ({name}): {text!r} is not finite")
    return value


def _time(where, column, observation, text) -> float:
    value = _number(where, column, f"time of observation {observation}", text)
    if abs(value) > TIME_LIMIT:
        raise ValueError(f"{where}, field {column} (time of observation {observation}): "
                         f"{text!r} s is beyond +-2**53 s, the times tempjax holds (seconds, not "
                         "milliseconds or nanoseconds?)")
    return value


def _state(where, column, observation, text) -> int:
    if text not in ("-1", "0", "1", "+1"):
        raise ValueError(f"{where}, field {column} (state of observation {observation}): "
                         f"{text!r} is not -1, 0 or 1")
    return int(text)


def write_history(history: History, path) -> None:
    """Write `history` in the BearNav format (ids default to the feature index, keypoints to 0)."""
    ids = history.ids if history.ids is not None else [str(f) for f in range(history.num_features)]
    for index, feature_id in enumerate(map(str, ids)):
        if not feature_id or any(c.isspace() for c in feature_id):
            raise ValueError(f"history.ids[{index}] = {feature_id!r} is empty or contains "
                             "whitespace, which the text format cannot hold")
    if len(ids) and str(ids[0]).startswith("\ufeff"):  # read as a byte-order mark
        raise ValueError(f"history.ids[0] = {str(ids[0])!r} begins with U+FEFF, which a reader "
                         "takes for a byte-order mark at the start of the file")
    keypoints = (history.keypoints if history.keypoints is not None
                 else np.zeros((history.num_features, len(KEYPOINT_FIELDS))))
    times, mask, states = history.times, history.mask, history.states
    path = Path(path)
    temporary = path.with_name(path.name + ".partial")
    with open(temporary, "w", encoding="utf-8") as file:
        for f, feature_id in enumerate(map(str, ids)):
            fields = [feature_id, *(_format(v) for v in keypoints[f])]
            for t in np.flatnonzero(mask[f]):
                fields += [_format(times[f, t]), str(int(states[f, t]))]
            file.write(" ".join(fields) + "\n")
    temporary.replace(path)


def _format(value) -> str:
    """Shortest text that reads back as the same float64; integers without a decimal point."""
    return np.format_float_positional(float(value), trim="-")
