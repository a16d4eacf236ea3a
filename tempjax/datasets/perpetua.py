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
from ..history import History

_KEY = re.compile(r"l(\d+)_obs$")


class PresenceSequence(NamedTuple):
    """detections: event-layout History of the detections (state +1 detected, 0 not), one feature
    per landmark in landmark order; truth: the true presence in the same layout (+1 present, 0 not).
    landmarks: [F] the landmark numbers L."""

    detections: History
    truth: History
    landmarks: np.ndarray


def read_presence_sequence(path, shift: float = 0.0) -> PresenceSequence:
    """Read one Perpetua .npz sequence; `shift` seconds are added to every time (to put a test
    sequence after its training sequence on one clock)."""
    path = Path(path)
    shift = _checks.real("shift", shift)
    try:
        with np.load(path, allow_pickle=False) as data:
            arrays = {key: data[key] for key in data.files}
    except (OSError, ValueError) as error:
        raise ValueError(f"{path}: not a readable .npz file ({error})") from None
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
            values, times = arrays[value_key].ravel(), arrays[time_key].ravel()
            if values.shape != times.shape:
                raise ValueError(f"{path}: {value_key} has {values.size} entries but {time_key} "
                                 f"has {times.size}")
            series[kind].append((times.astype(np.float64) + shift, values))
    return PresenceSequence(_events(path, series["obs"], "obs", landmarks),
                            _events(path, series["gt_obs"], "gt_obs", landmarks),
                            np.array(landmarks))


def _events(path: Path, series, kind: str, landmarks) -> History:
    steps = max(len(times) for times, _ in series)
    times = np.zeros((len(series), steps))
    states = np.zeros((len(series), steps), np.int8)
    mask = np.zeros((len(series), steps), bool)
    for row, (row_times, values) in enumerate(series):
        bad = (values != 0) & (values != 1)
        if bad.any():
            index = int(np.flatnonzero(bad)[0])
            value = float(values[index])
            raise ValueError(f"{path}: l{landmarks[row]}_{kind}[{index}] = {value!r} is not 0 "
                             "or 1")
        times[row, :len(row_times)] = row_times
        states[row, :len(values)] = values
        mask[row, :len(row_times)] = True
    return History.from_events(times, states, mask)
