"""Which sessions are the map, which train and which are tested: the evaluation protocols.

A fold is one map session, its training sessions and its test sessions; training sessions all
come before every test session of the fold, so no prediction sees the future.

- map-session: one map session; its traversals split once by time (`seasonal.split_sessions`:
  by default the earlier half trains and the rest is tested).
- all-pairs: every session in turn is the map, each with that split of its own traversals: every
  (map, test session) pair of those splits is a case.
- leave-one-out: every session in turn is the map, and each of its traversals in turn is the test
  session, predicted by models fitted on the traversals strictly before it (a traversal with no
  earlier one is not tested): every ordered (map, test session) pair with some history is a case.

All the folds of one map are fitted at once: the features are copied once per fold into one
History whose copy for fold k has visits only at fold k's training sessions, so one fit and one
prediction per model serve every fold (each copy is fitted on its own fold's observations only).
"""
from __future__ import annotations

import zlib
from typing import NamedTuple, Sequence

import jax
import numpy as np

from .. import models
from .._progress import progress
from ..datasets.traversals import Traversals
from ..history import History
from . import grid

PROTOCOLS = ("map-session", "all-pairs", "leave-one-out")


class Fold(NamedTuple):
    """One map session's training and test sessions (session numbers, in time order)."""

    map_session: int
    train: np.ndarray
    test: np.ndarray


def folds(traversals: Traversals, protocol: str, split=None) -> list[Fold]:
    """The folds of `protocol` on the traversals of one map session.

    split: (training, test) session numbers of the map-session and all-pairs protocols
    (`seasonal.split_sessions` of these traversals); leave-one-out needs none.
    """
    check_protocol(protocol)
    if protocol == "leave-one-out":
        order = np.argsort(traversals.times, kind="stable")
        sessions = traversals.sessions[order]
        return [Fold(traversals.map_session, sessions[:index], sessions[index:index + 1])
                for index in range(1, len(sessions))]
    train, test = split
    return [Fold(traversals.map_session, np.asarray(train), np.asarray(test))]


def check_protocol(protocol: str) -> str:
    if protocol not in PROTOCOLS:
        raise ValueError(f"protocol must be one of {', '.join(PROTOCOLS)}, got {protocol!r}")
    return protocol


class Stacked(NamedTuple):
    """The folds of one map as one History (see the module's notes).

    history: features [K * F (+ padding)] (copy k of feature f is row k * F + f), steps: the
    traversals `sessions` that train some fold. rows: [R] (fold, test session column of the
    traversals) of every test row, fold-major.
    """

    history: History
    sessions: np.ndarray
    rows: list


def stack(traversals: Traversals, fold_list: Sequence[Fold], states, pad_features: int = 0
          ) -> Stacked:
    """One History holding every fold's training observations, each fold on its own copy of the
    map's features. states: [F, T] labels of every traversal (e.g. `truth_labels()`).
    pad_features: extra features in a local map of their own that is never visited (so that
    stacks of different maps share one shape, hence one compiled fit)."""
    states = np.asarray(states)
    column = {int(s): i for i, s in enumerate(traversals.sessions)}
    training = sorted({int(s) for fold in fold_list for s in fold.train}, key=column.get)
    if not training:
        raise ValueError(f"map session {traversals.map_session}: no fold has a training session")
    steps = np.array([column[s] for s in training])
    copies, features, maps = len(fold_list), traversals.num_features, traversals.num_maps
    visited = np.stack([np.isin(traversals.sessions[steps], fold.train) for fold in fold_list])
    visit_mask = np.repeat(visited, maps, axis=0)                                  # [K * M, S]
    feature_map = (np.arange(copies)[:, None] * maps + traversals.feature_map[None]).ravel()
    copied_states = np.tile(states[:, steps], (copies, 1))
    if pad_features:
        visit_mask = np.concatenate([visit_mask, np.zeros((1, len(steps)), bool)])
        feature_map = np.concatenate([feature_map, np.full(pad_features, copies * maps)])
        copied_states = np.concatenate([copied_states,
                                        np.zeros((pad_features, len(steps)), states.dtype)])
    visit_times = np.broadcast_to(traversals.times[steps], visit_mask.shape)
    history = History.from_maps(visit_times, copied_states, feature_map, visit_mask=visit_mask)
    rows = [(k, column[int(s)]) for k, fold in enumerate(fold_list) for s in fold.test]
    return Stacked(history, traversals.sessions[steps], rows)


def run_folds(traversals: Traversals, fold_list: Sequence[Fold], states,
              configurations: Sequence[grid.Configuration], model_specs: Sequence[grid.ModelSpec],
              tolerance: float = 30.0, seed: int = 0, pad_features: int = 0,
              show_progress: bool = True) -> grid.GridResult:
    """Every configuration on every test case of the folds of one map: per model one fit of the
    stacked History and one prediction at the test times, then the selections and one vote (as
    `grid.run_grid`). Cases are fold-major, then test session, then local map."""
    if traversals.expected is None:
        raise ValueError("the traversals have no ground truth to compare the heading with")
    configurations = tuple(configurations)
    stacked = stack(traversals, fold_list, states, pad_features)
    features = traversals.num_features
    copy = np.array([k for k, _ in stacked.rows])
    columns = np.array([c for _, c in stacked.rows])
    times, position = np.unique(traversals.times[columns], return_inverse=True)
    # The test rows as traversals of their own (a session tested in several folds repeats).
    cases = traversals._replace(sessions=traversals.sessions[columns],
                                times=traversals.times[columns], dx=traversals.dx[columns],
                                matched=traversals.matched[columns],
                                expected=traversals.expected[:, columns])
    specs = {(spec.name, spec.parameter): spec for spec in model_specs}
    specs.setdefault(("static", None), grid.ModelSpec("static", None, {}))
    groups = grid.model_groups(configurations, specs)
    keep = np.zeros((len(configurations), len(columns), features), bool)
    gather = copy[:, None] * features + np.arange(features)[None, :]               # [R, F]
    for key, members in progress(list(groups.items()), desc="models", enabled=show_progress,
                                 leave=False):
        model = specs[key].build()
        predicted = np.asarray(model.predict(models.fit(model, stacked.history), times))
        scores = predicted[gather, position[:, None]]                               # [R, F]
        random_key = jax.random.fold_in(jax.random.key(seed), zlib.crc32(repr(key).encode()))
        grid.select_members(keep, configurations, members, scores, cases, random_key)
    result = grid.vote(configurations, cases, keep, tolerance)
    return result._replace(map_sessions=np.full(len(result.sessions), traversals.map_session))
