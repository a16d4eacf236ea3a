"""A taught route's local maps with a temporal model of their features: the preprocessor's work
without ROS.

`select(map, time)` predicts the scores of the map's features and keeps those the strategy picks
(stroll_bearnav's temporally local map); `observe(map, features, states, time)` records what the
navigator made of them (+1 matched correctly, -1 incorrectly, 0 not matched) in the history file
first and then in the model state, so that nothing the model learned is missing from the file.
"""
from __future__ import annotations

import re
from pathlib import Path
from typing import NamedTuple

import jax
import numpy as np

from .. import _checks
from ..datasets.local_maps import read_local_map
from ..history import History
from ..models import fit
from .history_file import HistoryFile
from .parameters import Configuration

_MAP_FILE = re.compile(r"^(?P<prefix>.+)_(?P<distance>-?\d+(?:\.\d+)?)\.yaml$")


class Selection(NamedTuple):
    """The temporally local map of map `map_index`: `features` [K] int indices into the map's
    features (in map order) and their predicted `scores` [K] float32."""

    map_index: int
    features: np.ndarray
    scores: np.ndarray


def map_files(folder, prefix) -> list[tuple[float, Path]]:
    """(distance, path) of every local map `<prefix>_<distance>.yaml` in `folder`, by distance
    (the files stroll_bearnav's map preprocessor loads)."""
    folder = Path(folder)
    if not folder.is_dir():
        raise ValueError(f"map folder {folder} does not exist")
    found = []
    for path in folder.iterdir():
        name = _MAP_FILE.match(path.name)
        if name and name.group("prefix") == prefix:
            found.append((float(name.group("distance")), path))
    if not found:
        raise ValueError(f"{folder}: no local maps named {prefix}_<distance>.yaml")
    return sorted(found)


class TemporalRoute:
    """The local maps of route `prefix` in `folder`, the history file and the model.

    configuration: the model and strategy (`tempjax.ros.parameters.configuration`). seed: of the
    Monte-Carlo draws (one draw per selection, numbered).
    """

    def __init__(self, folder, prefix: str, history_path, configuration: Configuration,
                 seed: int = 0):
        files = map_files(folder, prefix)
        self.distances = np.array([distance for distance, _ in files])
        self.paths = [path for _, path in files]
        self.maps = [read_local_map(path) for path in self.paths]
        sizes = np.array([len(local.keypoints) for local in self.maps])
        self.starts = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)
        ids = [f"{index}_{path}" for path, local in zip(self.paths, self.maps)
               for index in range(len(local.keypoints))]
        keypoints = (np.concatenate([local.keypoints for local in self.maps])
                     if len(ids) else np.zeros((0, 6)))
        self.configuration = configuration
        self.history = HistoryFile(history_path)
        self.rows = self.history.rows(ids, keypoints)
        self.state = fit(configuration.model, self.history.history(self.rows))
        self._key = jax.random.key(_checks.count("seed", seed))
        self._draws = 0

    @property
    def num_maps(self) -> int:
        return len(self.maps)

    def map_at(self, distance: float) -> int:
        """The map closest to `distance` metres (the first of two equally close)."""
        distance = _checks.real("distance", distance)
        return int(np.argmin(np.abs(self.distances - distance)))

    def map_name(self, map_index: int) -> str:
        """The id stroll_bearnav gives the map (FeatureArray.id): its file path."""
        return str(self.paths[map_index])

    def scores(self, map_index: int, time: float) -> np.ndarray:
        """[N] float32 predicted scores of the map's features at `time` (absolute seconds)."""
        start, stop = self.starts[map_index], self.starts[map_index + 1]
        scores = np.asarray(self.configuration.model.predict(self.state, time))
        return scores[start:stop].astype(np.float32)

    def select(self, map_index: int, time: float) -> Selection:
        """The temporally local map of `map_index` at `time`."""
        scores = self.scores(map_index, time)
        key = jax.random.fold_in(self._key, self._draws)
        self._draws += 1
        keep = np.asarray(self.configuration.strategy.select(scores, key=key)) if len(scores) \
            else np.zeros(0, bool)
        features = np.flatnonzero(keep)
        return Selection(map_index, features, scores[features])

    def observe(self, map_index: int, features, states, time: float) -> None:
        """One observation at `time` of each of the map's `features` [K] with `states` [K] in
        {-1, 0, 1}: written to the history file, then folded into the model."""
        features = np.asarray(features, np.int64).reshape(-1)
        states = _checks.as_states("states", np.asarray(states).reshape(-1))
        _checks.check_same("len(states)", len(states), "len(features)", len(features))
        size = self.starts[map_index + 1] - self.starts[map_index]
        outside = (features < 0) | (features >= size)
        if outside.any():
            raise ValueError(f"features[{int(np.flatnonzero(outside)[0])}] = "
                             f"{int(features[outside][0])} is not a feature of map {map_index} "
                             f"({size} features)")
        time = float(_checks.real("time", time))
        rows = self.rows[self.starts[map_index] + features]
        self.history.append(rows, time, states)
        count = len(self.rows)
        times = np.full((count, 1), time)
        new_states = np.zeros((count, 1), np.int8)
        mask = np.zeros((count, 1), bool)
        positions = self.starts[map_index] + features
        new_states[positions, 0] = states
        mask[positions, 0] = True
        step = History.from_events(times, new_states, mask, origin=int(np.floor(time)))
        self.state = self.configuration.model.update(self.state, step)
