"""The seasonal experiment on a GRIEF-layout data set, end to end.

One session is the map; the other sessions are traversals, split by time into training sessions
(their matches, labelled, form the History the models are fitted on) and test sessions (where every
configuration of the grid predicts, selects, votes and is compared with the ground truth). The
all-pairs and leave-one-out protocols (`protocols`) take every session in turn as the map.
"""
from __future__ import annotations

from typing import NamedTuple, Sequence

import numpy as np

from .. import _checks
from ..datasets.grief import GriefDataset
from ..datasets.traversals import Traversals, match_traversals
from ..history import History
from .._progress import progress
from ..vision import FeatureSettings
from . import grid, protocols

LABELS = ("truth", "vote")


class Experiment(NamedTuple):
    """Everything the evaluation used and found.

    traversals: all sessions but the map's, matched against it. train_sessions, test_sessions:
    session numbers. training: the History of the training sessions (labelled with `labels`).
    test: the test traversals. result, summary: the grid's per-case results and tables.
    protocol: see `protocols`; folds: its folds (map, training and test sessions). Under the
    all-pairs and leave-one-out protocols, traversals, train_sessions, test_sessions, training and
    test are those of the first fold (the result holds every fold's cases).
    """

    dataset: GriefDataset
    settings: FeatureSettings
    traversals: Traversals
    train_sessions: np.ndarray
    test_sessions: np.ndarray
    labels: str
    training: History
    test: Traversals
    model_specs: tuple
    result: grid.GridResult
    summary: grid.Summary
    protocol: str = "map-session"
    folds: tuple = ()

    def description(self) -> dict:
        """The setup, as name -> text (the head of results.md)."""
        sizes = self.traversals.map_sizes
        if self.protocol == "map-session":
            sessions = {"map session": str(self.traversals.map_session),
                        "training sessions": _sessions_text(self.train_sessions),
                        "test sessions": _sessions_text(self.test_sessions)}
        else:
            sessions = {"protocol": (
                f"{self.protocol}: every session in turn is the map; " +
                ("each of its traversals in turn is tested, with models fitted on the traversals "
                 "before it" if self.protocol == "leave-one-out" else
                 "its traversals split by time, the earlier half training") +
                f" ({len(self.folds)} folds, training always before testing)")}
        return {
            "data set": str(self.dataset.root),
            "places x sessions": f"{self.dataset.num_places} x {self.dataset.num_sessions}",
            **sessions,
            "features": (f"{self.settings.label}, at most {self.settings.num_features} "
                         f"per image (map features per place: {int(sizes.min())}-"
                         f"{int(sizes.max())})"
                         + ("" if self.settings.upper is None
                            else f", upper {self.settings.upper:g} of each image")),
            "training labels": ("ground truth (a match is correct within the tolerance of the "
                                "true shift)" if self.labels == "truth" else
                                "the heading vote (inliers correct)"),
        }


def parse_sessions(text: str) -> list[int]:
    """Session numbers from '3-7', '3,5,9' or '4' (command lines)."""
    numbers = []
    for part in str(text).split(","):
        part = part.strip()
        first, dash, last = part.partition("-")
        try:
            if dash:
                low, high = int(first), int(last)
                if low > high:
                    raise ValueError
                numbers += range(low, high + 1)
            else:
                numbers.append(int(part))
        except ValueError:
            raise ValueError(f"sessions {text!r}: expected a range like 2-6, a list like 2,4,6 "
                             "or one number") from None
    return numbers


def split_sessions(traversals: Traversals, train=None, test=None) -> tuple[np.ndarray, np.ndarray]:
    """(training, test) session numbers. The map session is never a traversal and is skipped in
    the given lists; by default the earlier half of the traversals trains and the rest tests.
    Training sessions must all come before the test sessions."""
    available = traversals.sessions
    if train is None and test is None:
        half = len(available) // 2
        train, test = available[:half], available[half:]
    else:
        train = (np.setdiff1d(available, test) if train is None
                 else np.asarray(train, dtype=np.int64))
        test = (available[available > np.max(train)] if test is None
                else np.asarray(test, dtype=np.int64))
    train = np.asarray([s for s in np.unique(train) if s != traversals.map_session])
    test = np.asarray([s for s in np.unique(test) if s != traversals.map_session])
    for name, sessions in (("training", train), ("test", test)):
        if not len(sessions):
            raise ValueError(f"no {name} sessions (traversals: {_sessions_text(available)}, map "
                             f"session {traversals.map_session})")
        unknown = np.setdiff1d(sessions, available)
        if len(unknown):
            raise ValueError(f"{name} session {int(unknown[0])} is not in the data set "
                             f"(traversals: {_sessions_text(available)})")
    times = dict(zip(available.tolist(), traversals.times.tolist()))
    if max(times[s] for s in train) >= min(times[s] for s in test):
        raise ValueError(f"training sessions ({_sessions_text(train)}) must all come before the "
                         f"test sessions ({_sessions_text(test)})")
    return train, test


def default_models(dataset: GriefDataset) -> list[grid.ModelSpec]:
    """`grid.thesis_models` scaled to the data set: its median session spacing and its span."""
    times = dataset.session_times.astype(np.float64)
    spacing = float(np.median(np.diff(times))) if len(times) > 1 else 30.0 * grid.DAY
    return grid.thesis_models(spacing, span=float(times[-1] - times[0]) + spacing)


def seasonal_evaluation(dataset: GriefDataset, map_session: int | None = None,
                        train: Sequence[int] | None = None, test: Sequence[int] | None = None,
                        settings: FeatureSettings = FeatureSettings(), cache=None,
                        ratio: float = 0.8, max_dy: float = 50.0, labels: str = "truth",
                        tolerance: float = 30.0, model_specs: Sequence[grid.ModelSpec] | None = None,
                        strategy_grid=grid.THESIS_STRATEGIES, alpha: float = 0.05, seed: int = 0,
                        show_progress: bool = True, protocol: str = "map-session") -> Experiment:
    """Run the whole experiment (see the module docstring); model_specs default to
    `default_models(dataset)`. map_session, train and test choose the sessions of the
    map-session protocol only."""
    if labels not in LABELS:
        raise ValueError(f"labels must be one of {LABELS}, got {labels!r}")
    protocols.check_protocol(protocol)
    if protocol != "map-session" and not (map_session is None and train is None and test is None):
        raise ValueError(f"the {protocol} protocol takes every session in turn as the map and "
                         "chooses the training and test sessions itself (no map session, training "
                         "or test sessions)")
    if dataset.offsets is None:
        raise ValueError(f"{dataset.root}: no ground truth (ground_truth/angles.txt); the "
                         "evaluation compares the heading with it")
    tolerance = _checks.positive("tolerance", tolerance)
    model_specs = tuple(default_models(dataset) if model_specs is None else model_specs)
    configurations = grid.thesis_grid(model_specs, strategy_grid)
    maps = [map_session] if protocol == "map-session" else [int(s) for s in dataset.sessions]
    runs = []
    for session in progress(maps, desc="map sessions", enabled=show_progress and len(maps) > 1):
        traversals = match_traversals(dataset, session, settings, cache, ratio, max_dy,
                                      show_progress and len(maps) == 1)
        split = (split_sessions(traversals, train, test) if protocol != "leave-one-out"
                 else None)
        runs.append((traversals, split, protocols.folds(traversals, protocol, split)))
    # Stacks of every map padded to one size: one compiled fit per model serves them all.
    sizes = [len(fold_list) * traversals.num_features for traversals, _, fold_list in runs]
    results = []
    for traversals, split, fold_list in runs:
        states = (traversals.truth_labels(tolerance) if labels == "truth"
                  else traversals.vote_labels())
        results.append(protocols.run_folds(
            traversals, fold_list, states, configurations, model_specs, tolerance, seed,
            pad_features=max(sizes) - len(fold_list) * traversals.num_features if len(runs) > 1
            else 0, show_progress=show_progress))
    result = grid.concatenate(results)
    if protocol == "map-session":
        result = result._replace(map_sessions=None)
    traversals, split, fold_list = runs[0]
    first = fold_list[0]
    seen = traversals.select(first.train)
    states = seen.truth_labels(tolerance) if labels == "truth" else seen.vote_labels()
    return Experiment(dataset, settings, traversals, first.train, first.test, labels,
                      seen.history(states), traversals.select(first.test), model_specs, result,
                      grid.summarise(result, alpha, seed), protocol,
                      tuple(fold for _, _, fold_list in runs for fold in fold_list))


def _sessions_text(sessions) -> str:
    return ", ".join(str(int(s)) for s in sessions)
