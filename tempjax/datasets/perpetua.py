"""Landmark presence data in the layout of Perpetua (Saavedra-Ruiz et al., github
montrealrobotics/perpetua-code): one .npz file per sequence with, for each landmark L, `l{L}_obs`
(noisy 0/1 detections) at `l{L}_obs_t` (seconds) and the true presence `l{L}_gt_obs` at
`l{L}_gt_t`."""
from __future__ import annotations

import re
from pathlib import Path
from typing import NamedTuple

import numpy as np

from .. import _checks
from .._time import TIME_LIMIT
from ..history import History, read_npz

_KEY = re.compile(r"l(\d+)_obs$")
_ANY_KEY = re.compile(r".+", re.DOTALL)  # other arrays are allowed (and ignored)


class PresenceSequence(NamedTuple):
    """detections: event-layout History of the detections (state +1 detected, 0 not), one feature
    per landmark in landmark order; truth: the true presence in the same layout (+1 present, 0 not).
    landmarks: [F] the landmark numbers L."""

    detections: History
    truth: History
    landmarks: np.ndarray


def read_presence_sequence(path, shift: float = 0.0) -> PresenceSequence:
    """Read one Perpetua .npz sequence; `shift` seconds are added to every time (to put a test
    sequence after its training sequence on one clock). Anything damaged or inconsistent is a
    ValueError naming the file and the array."""
    path = Path(path)
    shift = _checks.real("shift", shift)
    arrays = read_npz(path, (), _ANY_KEY, "a Perpetua presence sequence (.npz)")
    landmarks = sorted(int(match.group(1)) for key in arrays if (match := _KEY.match(key)))
    if not landmarks:
        raise ValueError(f"{path}: no landmark arrays (l<L>_obs) in {sorted(arrays)}")
    series = {"obs": [], "gt_obs": []}
    for landmark in landmarks:
        for kind, times_key in (("obs", "obs_t"), ("gt_obs", "gt_t")):
            value_key, time_key = f"l{landmark}_{kind}", f"l{landmark}_{times_key}"
            if time_key not in arrays or value_key not in arrays:
                raise ValueError(f"{path}: landmark {landmark} has no {value_key!r} and "
                                 f"{time_key!r} pair")
            try:
                values = _presence(value_key, arrays[value_key])
                times = _times(time_key, arrays[time_key], shift)
            except (TypeError, ValueError) as error:
                raise ValueError(f"{path}: {error}") from None
            if values.shape != times.shape:
                raise ValueError(f"{path}: {value_key} has {values.size} entries but {time_key} "
                                 f"has {times.size}")
            series[kind].append((times, values))
    return PresenceSequence(_events(series["obs"]), _events(series["gt_obs"]), np.array(landmarks))


def _presence(name: str, values: np.ndarray) -> np.ndarray:
    values = _checks.as_numeric(name, values).ravel()
    bad = (values != 0) & (values != 1)
    if bad.any():
        index = int(np.flatnonzero(bad)[0])
        raise ValueError(f"{name}[{index}] = {values[index].item()!r} is not 0 or 1")
    return values.astype(np.int8)


def _times(name: str, times: np.ndarray, shift: float) -> np.ndarray:
    """float64 seconds plus `shift`, refusing what histories cannot hold."""
    times = _checks.as_numeric(name, times).ravel().astype(np.float64)
    _checks.check_finite(name, times)
    shifted = times + shift
    beyond = np.abs(shifted) > TIME_LIMIT
    if beyond.any():
        index = int(np.flatnonzero(beyond)[0])
        raise ValueError(f"{name}[{index}] = {times[index].item()!r} s (shifted by {shift!r} s) "
                         "is beyond +-2**53 s, the times tempjax holds")
    return shifted


def _events(series) -> History:
    steps = max(len(times) for times, _ in series)
    times = np.zeros((len(series), steps))
    states = np.zeros((len(series), steps), np.int8)
    mask = np.zeros((len(series), steps), bool)
    for row, (row_times, values) in enumerate(series):
        times[row, :len(row_times)] = row_times
        states[row, :len(values)] = values
        mask[row, :len(row_times)] = True
    return History.from_events(times, states, mask)
