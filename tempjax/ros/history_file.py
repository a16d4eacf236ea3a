"""The BearNav history file as the live node keeps it: every observation on disk before it counts.

One line per map feature, `<index>_<map file> x y size angle response octave` and its `time state`
pairs (the format `tempjax.io.read_history` reads). stroll_bearnav's listener rewrites the file at
every navigation message; so does this, but never in place: the whole file is written beside
itself, flushed to the disk (fsync), renamed over the old one (os.replace) and the folder synced,
so that a node stopped at any moment leaves either the old or the new file, each complete, and a
restarted node resumes from it. Lines of features it does not know (other routes) are kept. The
text of every line is kept in memory and extended by each observation, so a rewrite is one join
of the lines (the numbers are written as `tempjax.write_history` writes them).
"""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from ..history import KEYPOINT_FIELDS, History
from ..io import read_history
from ..io.bearnav import _format


def feature_key(feature_id: str) -> tuple[int, str] | None:
    """(index in its map, the map file's name) of a BearNav feature id `<index>_<map path>`;
    the folder is left out, so that a route moved to another folder keeps its history."""
    index, underscore, path = str(feature_id).partition("_")
    if not underscore or not index.isdigit():
        return None
    return int(index), Path(path).name


class HistoryFile:
    """The observations of every feature of a history file, in memory and on disk.

    path: the file (created at the first observation when absent). Features are addressed by
    row; `rows(ids, keypoints)` finds or adds the rows of a route's features.
    """

    def __init__(self, path):
        self.path = Path(path)
        self.ids: list[str] = []
        self.keypoints: list[np.ndarray] = []
        self.times: list[list[float]] = []
        self.states: list[list[int]] = []
        self.lines: list[str] = []
        self._rows: dict = {}
        if self.path.exists():
            self._load()

    def _load(self) -> None:
        history = read_history(self.path)
        times, states, mask = history.times, history.states, history.mask
        for row, feature_id in enumerate(history.ids):
            valid = mask[row]
            self._add(str(feature_id), history.keypoints[row],
                      times[row, valid].tolist(), states[row, valid].astype(int).tolist())

    def _add(self, feature_id, keypoint, times, states) -> int:
        row = len(self.ids)
        self.ids.append(feature_id)
        self.keypoints.append(np.asarray(keypoint, np.float64))
        self.times.append(list(times))
        self.states.append(list(states))
        fields = [feature_id, *(_format(value) for value in self.keypoints[-1])]
        for when, state in zip(times, states):
            fields += [_format(when), str(int(state))]
        self.lines.append(" ".join(fields))
        key = feature_key(feature_id)
        self._rows.setdefault(key if key is not None else feature_id, row)
        return row

    def __len__(self) -> int:
        return len(self.ids)

    @property
    def num_observations(self) -> int:
        return sum(len(times) for times in self.times)

    def rows(self, ids, keypoints) -> np.ndarray:
        """[F] rows of the features `ids` (BearNav ids), adding a row without observations for
        each feature the file does not hold yet (written with the next observation)."""
        found = np.empty(len(ids), np.int64)
        for i, (feature_id, keypoint) in enumerate(zip(ids, keypoints)):
            key = feature_key(feature_id)
            row = self._rows.get(key if key is not None else feature_id)
            found[i] = self._add(feature_id, keypoint, [], []) if row is None else row
        return found

    def history(self, rows=None) -> History:
        """The event-layout History of `rows` (default: every feature)."""
        rows = np.arange(len(self)) if rows is None else np.asarray(rows)
        steps = max((len(self.times[row]) for row in rows), default=0)
        steps = max(steps, 1)
        times = np.zeros((len(rows), steps))
        states = np.zeros((len(rows), steps), np.int8)
        mask = np.zeros((len(rows), steps), bool)
        for i, row in enumerate(rows):
            count = len(self.times[row])
            times[i, :count] = self.times[row]
            states[i, :count] = self.states[row]
            mask[i, :count] = True
        keypoints = (np.stack([self.keypoints[row] for row in rows]) if len(rows)
                     else np.zeros((0, len(KEYPOINT_FIELDS))))
        return History.from_events(times, states, mask, origin=_origin(times, mask),
                                   keypoints=keypoints,
                                   ids=np.array([self.ids[row] for row in rows]))

    def append(self, rows, time: float, states) -> None:
        """One observation (`time`, `states[i]`) of each feature `rows[i]`, on disk when this
        returns."""
        pair = f" {_format(time)} "
        for row, state in zip(np.asarray(rows).tolist(), np.asarray(states).tolist()):
            self.times[row].append(float(time))
            self.states[row].append(int(state))
            self.lines[row] += pair + str(int(state))
        self.save()

    def save(self) -> None:
        """Write every feature that has observations, atomically and durably."""
        text = "".join(line + "\n" for line, times in zip(self.lines, self.times) if times)
        if not text:
            return
        temporary = self.path.with_name(f".{self.path.name}.writing")
        with open(temporary, "w", encoding="utf-8") as file:
            file.write(text)
            file.flush()
            os.fsync(file.fileno())
        os.replace(temporary, self.path)
        folder = os.open(self.path.parent, os.O_RDONLY)
        try:
            os.fsync(folder)
        finally:
            os.close(folder)


def _origin(times, mask) -> int:
    return int(np.floor(times[mask].min())) if mask.any() else 0
