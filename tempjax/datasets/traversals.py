"""Traversals of a recorded data set: every session matched against the map session, as arrays.

Teach and repeat on a GRIEF-layout set: the images of one session are the map (one local map per
place, its features the map features); every other session is a traversal whose image of each
place is matched against that place's map image. What a traversal saw is, per map feature, whether
it was matched and the match's `dx = x_map - x_view`; labelling those matches against the vote or the
ground truth gives the states of a map-layout History.
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np

from .. import heading
from ..history import History
from ..vision import FeatureSettings, detect_all, match_pairs
from .grief import GriefDataset


class Traversals(NamedTuple):
    """T traversals of M local maps with F map features in all.

    sessions: [T] session numbers; times: [T] seconds; map_session: the map's session number.
    places: [M] place numbers; feature_map: [F] int32 local map of every feature (features of a map
    are contiguous); keypoints: [F, 6] map keypoints; dx: [T, F] float32 x_map - x_view of the
    match (0 where unmatched); matched: [T, F] bool; expected: [M, T] float32 the dx of a correct
    match (minus the true offset), or None without ground truth.
    """

    sessions: np.ndarray
    times: np.ndarray
    map_session: int
    places: np.ndarray
    feature_map: np.ndarray
    keypoints: np.ndarray
    dx: np.ndarray
    matched: np.ndarray
    expected: np.ndarray | None

    @property
    def num_traversals(self) -> int:
        return len(self.sessions)

    @property
    def num_maps(self) -> int:
        return len(self.places)

    @property
    def num_features(self) -> int:
        return len(self.feature_map)

    @property
    def map_sizes(self) -> np.ndarray:
        """[M] number of features of every local map."""
        return np.bincount(self.feature_map, minlength=self.num_maps)

    def slots(self) -> np.ndarray:
        """[F] position of every feature inside its local map."""
        starts = np.concatenate([[0], np.cumsum(self.map_sizes)[:-1]])
        return np.arange(self.num_features) - starts[self.feature_map]

    def select(self, sessions) -> "Traversals":
        """Only the traversals of the given session numbers (in their recorded order)."""
        sessions = np.asarray(sessions)
        unknown = sessions[~np.isin(sessions, self.sessions)]
        if len(unknown):
            raise ValueError(f"session {int(unknown[0])} is not a traversal (traversals: "
                             f"{', '.join(str(int(s)) for s in self.sessions)})")
        keep = np.isin(self.sessions, sessions)
        return self._replace(sessions=self.sessions[keep], times=self.times[keep],
                             dx=self.dx[keep], matched=self.matched[keep],
                             expected=None if self.expected is None else self.expected[:, keep])

    def truth_labels(self, tolerance: float = 30.0) -> np.ndarray:
        """[F, T] int8 states against the ground truth: +1 where |dx - expected| < tolerance,
        -1 for another match, 0 where unmatched."""
        if self.expected is None:
            raise ValueError("these traversals have no ground truth (no ground_truth/angles.txt)")
        states = heading.label_matches(self.dx, self.matched, expected=self.expected.T,
                                       tolerance=tolerance, groups=self.feature_map,
                                       num_groups=self.num_maps)
        return np.asarray(states).T

    def vote_labels(self, **vote_settings) -> np.ndarray:
        """[F, T] int8 states against each traversal's own heading vote (what a robot without
        ground truth knows): +1 for the vote's inliers, -1 for the other matches, 0 unmatched.
        vote_settings: those of `tempjax.heading.histogram_vote`."""
        vote = heading.histogram_vote(self.dx, self.matched, groups=self.feature_map,
                                      num_groups=self.num_maps, **vote_settings)
        return np.asarray(heading.label_matches(self.dx, self.matched, vote=vote)).T

    def history(self, states) -> History:
        """A map-layout History: one local map per place, one step per traversal.

        states: [F, T] in {-1, 0, 1} (e.g. `truth_labels()`). Keypoints are kept as metadata;
        ids are `<map session>:<place>:<index in the map>`.
        """
        states = np.asarray(states)
        expected_shape = (self.num_features, self.num_traversals)
        if states.shape != expected_shape:
            raise ValueError(f"states must have shape {expected_shape} (features x traversals), "
                             f"got {states.shape}")
        visit_times = np.broadcast_to(self.times, (self.num_maps, self.num_traversals))
        ids = [f"{self.map_session:02d}:{self.places[m]:02d}:{slot}"
               for m, slot in zip(self.feature_map, self.slots())]
        return History.from_maps(visit_times, states, self.feature_map,
                                 keypoints=self.keypoints, ids=np.array(ids))


def match_traversals(dataset: GriefDataset, map_session: int | None = None,
                     settings: FeatureSettings = FeatureSettings(), cache=None, ratio: float = 0.8,
                     max_dy: float = 50.0, show_progress: bool = True) -> Traversals:
    """Match every other session of `dataset` against `map_session` (default: the first).

    Features are computed once per image (and cached, see `tempjax.vision.detect_all`).
    """
    map_session = int(dataset.sessions[0]) if map_session is None else map_session
    map_column = dataset.session_index(map_session)
    columns = np.array([c for c in range(dataset.num_sessions) if c != map_column])
    if not len(columns):
        raise ValueError(f"{dataset.root} has only the map session; there is nothing to traverse")
    places, sessions = dataset.num_places, len(columns)
    images = [dataset.images[p, map_column] for p in range(places)]
    images += [dataset.images[p, c] for c in columns for p in range(places)]
    features = detect_all(images, settings, cache=cache, show_progress=show_progress)
    map_features, views = features[:places], features[places:]
    sizes = np.array([f.num_features for f in map_features])
    # Traversal t of place p is pair t * P + p.
    pairs = match_pairs(map_features * sessions, views, ratio, max_dy, show_progress=show_progress)
    feature_map = np.repeat(np.arange(places, dtype=np.int32), sizes)
    valid = pairs.valid.reshape(sessions, places, -1)
    dx = pairs.dx.reshape(sessions, places, -1)[:, valid[0]]
    matched = pairs.matched.reshape(sessions, places, -1)[:, valid[0]]
    keypoints = np.concatenate([f.keypoints for f in map_features], axis=0)
    expected = None
    if dataset.offsets is not None:
        expected = -dataset.offsets[:, map_column, columns].astype(np.float32)
    return Traversals(dataset.sessions[columns], dataset.session_times[columns], int(map_session),
                      dataset.places.copy(), feature_map, keypoints, dx, matched, expected)
