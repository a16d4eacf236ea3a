"""The repeat loop: what a teach-and-repeat robot does at a traversal, for a whole route in one call.

At every traversal, for every local map of the route: predict the map features' scores at the
traversal's time (`model.kernel.predict`), select the temporally local map with a strategy, vote the
heading with the selected features' matches, label every matched map feature against that vote
(+1 within the tolerance of the winning bin, -1 another match, 0 unmatched; unselected features are
labelled too, so that a feature left out can earn its way back) and fold the labels into the model
state (`model.kernel.update` with a one-step `Observations`): the robot learns as it drives.

`repeat_step` runs one traversal of the whole route as one compiled call; `replay` runs a sequence of
traversals as one `lax.scan` (a whole deployment, no host round trip inside). Both compare with the
true shift where the traversals know it (`tempjax.navigation` metrics).
"""
from __future__ import annotations

from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from . import _checks, heading, strategies
from ._time import bucket, earliest, to_offsets
from . import navigation
from .history import Observations
from .models.base import Clock, ModelState, TemporalModel

LEARN_FROM = ("vote", "truth")


class RepeatSettings(NamedTuple):
    """vote: the heading vote (its tolerance also decides which matches are correct).
    learn_from: 'vote' (a robot's view: labels against its own vote) or 'truth' (against the true
    shift where a traversal knows it, else the vote)."""

    vote: heading.VoteSettings = heading.VoteSettings()
    learn_from: str = "vote"

    def checked(self) -> "RepeatSettings":
        if not isinstance(self.vote, heading.VoteSettings):
            raise TypeError(f"vote must be a tempjax.heading.VoteSettings, got {self.vote!r}")
        if self.learn_from not in LEARN_FROM:
            raise ValueError(f"learn_from must be one of {LEARN_FROM}, got {self.learn_from!r}")
        return RepeatSettings(self.vote.checked(), self.learn_from)


class Visits:
    """V traversals of a route of M local maps with F map features, as the matcher saw them.

    times: [V, M] absolute seconds of every map visit. matched: [V, F] bool, the map feature was
    matched in the traversal's image of its map. dx: [V, F] px `x_map - x_view` of the match
    (anything, e.g. NaN, where unmatched). feature_map: [F] int map of every feature.
    visited: [V, M] bool (default: all). expected: [V, M] the dx of a correct match (the true
    shift; NaN where unknown; default: unknown). at: [V] absolute seconds each traversal's scores
    are predicted at (default: its first map visit: the robot prepares the route's local maps as
    it sets off).
    """

    def __init__(self, times, matched, dx, feature_map, visited=None, expected=None, at=None):
        times = _checks.as_numeric("times", times, ndim=2)
        count, num_maps = times.shape
        visited = (np.ones(times.shape, bool) if visited is None
                   else _checks.as_mask("visited", visited, times.shape))
        _checks.check_finite("times", times, where=visited)
        feature_map = _checks.as_indices("feature_map", feature_map, max(num_maps, 1))
        shape = (count, len(feature_map))
        matched = _checks.as_mask("matched", matched, shape)
        dx = _checks.as_numeric("dx", dx, ndim=2)
        if dx.shape != shape:
            raise ValueError(f"dx must have shape {shape} (traversals x features), got {dx.shape}")
        _checks.check_finite("dx", dx, where=matched)
        outside = matched & ~visited[:, feature_map]
        if outside.any():
            visit, feature = np.argwhere(outside)[0]
            raise ValueError(f"matched[{visit}, {feature}] is True but its map "
                             f"{feature_map[feature]} was not visited in traversal {visit}")
        if expected is None:
            expected = np.full(times.shape, np.nan, np.float32)
        expected = _checks.as_numeric("expected", expected, ndim=2)
        if expected.shape != times.shape:
            raise ValueError(f"expected must have shape {times.shape} (traversals x maps), got "
                             f"{expected.shape}")
        infinite = np.isinf(expected)
        if infinite.any():
            flat = int(np.flatnonzero(infinite)[0])
            raise ValueError(f"expected[{', '.join(map(str, np.unravel_index(flat, times.shape)))}]"
                             " is infinite (NaN marks an unknown shift)")
        if at is None:
            first = np.where(visited, times, np.inf).min(axis=1, initial=np.inf)
            # A traversal that visited nothing predicts (for nothing) at the earliest visit.
            at = np.where(np.isfinite(first), first, earliest(times, visited))
        at = _checks.as_numeric("at", at, ndim=1)
        _checks.check_same("len(at)", len(at), "traversals", count)
        _checks.check_finite("at", at)
        self.times, self.visited, self.matched = times, visited, matched
        self.dx = np.where(matched, dx, 0).astype(np.float32)
        self.expected = np.where(visited, expected, np.nan).astype(np.float32)
        self.feature_map, self.num_maps, self.at = feature_map, num_maps, at

    def __len__(self) -> int:
        return len(self.times)

    @property
    def num_features(self) -> int:
        return len(self.feature_map)

    def __getitem__(self, index) -> "Visits":
        """The traversals `index` selects (an int keeps a leading axis of 1)."""
        rows = np.arange(len(self))[index]
        rows = np.atleast_1d(rows)
        return Visits(self.times[rows], self.matched[rows], self.dx[rows], self.feature_map,
                      self.visited[rows], self.expected[rows], self.at[rows])

    def __repr__(self) -> str:
        return (f"Visits({len(self)} traversals, {self.num_maps} maps, "
                f"{self.num_features} features)")

    def reference(self) -> int:
        """An exact integer clock for a model state that has none yet: the earliest visit."""
        first = earliest(self.times, self.visited) if self.visited.any() else None
        return int(np.floor(self.at.min())) if first is None else min(
            first, int(np.floor(self.at.min())))


class Outcome(NamedTuple):
    """What happened at a traversal (a leading [V] axis from `replay`).

    selected: [F] bool, the temporally local map. labels: [F] int8, what was learned.
    winner: [M] int32 winning bin. n_selected: [M] int32 selected features per map.
    metrics: `NavigationMetrics` per map: n_matched (selected and matched), n_correct (against the
    true shift where known, else the vote), n_incorrect, shift (the voted dx), deviation (from the
    true shift; NaN where unknown or the map was not visited).
    """

    selected: jax.Array
    labels: jax.Array
    winner: jax.Array
    n_selected: jax.Array
    metrics: navigation.NavigationMetrics


def repeat_step(model: TemporalModel, state: ModelState, strategy, visits: Visits, index: int = 0,
                key=None, settings: RepeatSettings = RepeatSettings()
                ) -> tuple[ModelState, Outcome]:
    """Traversal `index` of `visits` for the whole route in one compiled call; returns the updated
    state and the Outcome. key: a jax.random key ('monte_carlo'; the draw of traversal `index`
    is the same as in `replay` with this key)."""
    prepared = _prepare(model, state, strategy, visits, key, settings)
    index = _checks.count("index", index)
    if index >= len(visits):
        raise ValueError(f"index = {index} is outside [0, {len(visits)})")
    one = jax.tree_util.tree_map(lambda array: array[index], prepared.visits)
    stats, outcome = _step_compiled(model.kernel, prepared.settings, prepared.num_maps,
                                    prepared.strategy, prepared.groups, state.stats, one,
                                    jnp.int32(index), prepared.key)
    return (ModelState(stats, prepared.reference, state.num_features),
            _unpad(outcome, visits, leading=0))


def replay(model: TemporalModel, state: ModelState, strategy, visits: Visits, key=None,
           settings: RepeatSettings = RepeatSettings()):
    """Every traversal of `visits` in order, learning from each, as one compiled `lax.scan`;
    returns the final state and the Outcomes stacked over traversals ([V, ...]).

    strategy: a Strategy or spec ('n_best:500'), or a list of them: then every one is replayed
    from `state` in the same compiled call (vmapped), and the result is a list of final states
    and Outcomes with a leading [C] axis (configuration, traversal, ...).
    """
    many = isinstance(strategy, (list, tuple))
    if many:
        strategy = strategies.stack(strategies.parse(item) if isinstance(item, str) else item
                                    for item in strategy)
    prepared = _prepare(model, state, strategy, visits, key, settings)
    compiled = _replay_many_compiled if many else _replay_compiled
    stats, outcome = compiled(model.kernel, prepared.settings, prepared.num_maps,
                              prepared.strategy, prepared.groups, state.stats, prepared.visits,
                              prepared.key)
    outcome = _unpad(outcome, visits, leading=2 if many else 1)
    if not many:
        return ModelState(stats, prepared.reference, state.num_features), outcome
    finals = [ModelState(jax.tree_util.tree_map(lambda leaf: leaf[index], stats),
                         prepared.reference, state.num_features)
              for index in range(len(strategy.code))]
    return finals, outcome


# -- the compiled step ------------------------------------------------------------------------

class VisitArrays(NamedTuple):
    """One traversal (or [V, ...] of them) on the device, padded; times are float32 offsets from
    the model state's reference. at: [] prediction time; times, visited, expected: [M'];
    matched, dx: [F']."""

    at: jax.Array
    times: jax.Array
    visited: jax.Array
    matched: jax.Array
    dx: jax.Array
    expected: jax.Array


def step(kernel, settings: RepeatSettings, num_maps: int, strategy: strategies.Strategy, groups,
         stats, visit: VisitArrays, key):
    """The repeat loop at one traversal on device arrays (jit-able): returns (stats, Outcome).

    groups: [F'] int32 map of every (padded) feature, < num_maps; key: a jax.random key."""
    rows = heading.Rows(groups, num_maps)
    vote_settings = settings.vote
    scores = kernel.predict(stats, visit.at[None])[:, 0]
    selected = strategy.select(scores, groups, num_maps, key)
    voting = selected & visit.matched
    vote = heading.vote(visit.dx, voting, rows, vote_settings)
    centre = (vote.winner - vote_settings.bins // 2).astype(jnp.float32) * np.float32(
        vote_settings.bin_width)
    tolerance = vote_settings.tolerance
    agrees = heading.correct_matches(visit.dx, visit.matched, centre, rows, tolerance)
    known = rows.broadcast(~jnp.isnan(visit.expected))
    true = heading.correct_matches(visit.dx, visit.matched, visit.expected, rows, tolerance)
    correct = jnp.where(known, true, agrees)
    learned = correct if settings.learn_from == "truth" else agrees
    labels = heading.match_states(visit.matched, learned)
    metrics = navigation.metrics(vote.shift, voting, correct, visit.expected, rows)
    observations = Observations(labels[:, None], visit.times[:, None], visit.visited[:, None],
                                groups)
    outcome = Outcome(selected, labels, vote.winner, rows.sum(selected.astype(jnp.int32)),
                      metrics)
    return kernel.update(stats, observations), outcome


@partial(jax.jit, static_argnums=(0, 1, 2))
def _step_compiled(kernel, settings, num_maps, strategy, groups, stats, visit, index, key):
    return step(kernel, settings, num_maps, strategy, groups, stats, visit,
                jax.random.fold_in(key, index))


def _replay(kernel, settings, num_maps, strategy, groups, stats, visits, key):
    def one(stats, visit_and_index):
        visit, index = visit_and_index
        return step(kernel, settings, num_maps, strategy, groups, stats, visit,
                    jax.random.fold_in(key, index))

    indices = jnp.arange(len(visits.at), dtype=jnp.int32)
    return lax.scan(one, stats, (visits, indices))


_replay_compiled = jax.jit(_replay, static_argnums=(0, 1, 2))
_replay_many_compiled = jax.jit(
    lambda kernel, settings, num_maps, strategy, groups, stats, visits, key: jax.vmap(
        lambda one: _replay(kernel, settings, num_maps, one, groups, stats, visits, key))(
        strategy), static_argnums=(0, 1, 2))


# -- host side ------------------------------------------------------------------------------------

class _Prepared(NamedTuple):
    settings: RepeatSettings
    strategy: strategies.Strategy
    reference: int
    num_maps: int
    groups: jax.Array
    visits: VisitArrays
    key: jax.Array


def _prepare(model, state, strategy, visits, key, settings) -> _Prepared:
    if not isinstance(model, TemporalModel):
        raise TypeError(f"model must be a tempjax TemporalModel, got {type(model).__name__}")
    if not isinstance(state, ModelState):
        raise TypeError(f"state must be a ModelState from model.init or tj.fit, got "
                        f"{type(state).__name__}")
    if not isinstance(visits, Visits):
        raise TypeError(f"visits must be a tempjax.repeat.Visits, got {type(visits).__name__}")
    _checks.check_same("visits.num_features", visits.num_features, "state.num_features",
                       state.num_features)
    if not len(visits):
        raise ValueError("visits holds no traversal")
    if isinstance(strategy, str):
        strategy = strategies.parse(strategy)
    if not isinstance(strategy, strategies.Strategy):
        raise TypeError(f"strategy must be a tempjax.strategies.Strategy or a spec such as "
                        f"'n_best:500', got {strategy!r}")
    if key is None:
        if (np.asarray(strategy.code) == strategies.KINDS.index("monte_carlo")).any():
            raise ValueError("the monte_carlo strategy needs key= (a jax.random key)")
        key = jax.random.key(0)
    settings = settings.checked()
    reference = visits.reference() if state.reference is None else state.reference
    Clock.of(reference)  # a clock no state can hold is refused before any compiled work
    padded_features = bucket(state.num_features)
    # One spare map beyond the route's for the padding features: never visited, never matched.
    num_maps = bucket(visits.num_maps + 1)
    groups = np.full(padded_features, num_maps - 1, np.int32)
    groups[: visits.num_features] = visits.feature_map
    maps = ((0, 0), (0, num_maps - visits.num_maps))
    features = ((0, 0), (0, padded_features - visits.num_features))
    device = VisitArrays(
        at=jnp.asarray(to_offsets(visits.at, reference)),
        times=jnp.asarray(np.pad(to_offsets(np.where(visits.visited, visits.times, reference),
                                            reference), maps)),
        visited=jnp.asarray(np.pad(visits.visited, maps)),
        matched=jnp.asarray(np.pad(visits.matched, features)),
        dx=jnp.asarray(np.pad(visits.dx, features)),
        expected=jnp.asarray(np.pad(visits.expected, maps, constant_values=np.nan)))
    return _Prepared(settings, strategy, reference, num_maps, jnp.asarray(groups), device, key)


def _unpad(outcome: Outcome, visits: Visits, leading: int) -> Outcome:
    """The real features and maps of an Outcome with `leading` batch axes."""
    features, maps = visits.num_features, visits.num_maps
    cut = (slice(None),) * leading

    def per_feature(array):
        return array[cut + (slice(features),)]

    def per_map(array):
        return array[cut + (slice(maps),)]

    metrics = navigation.NavigationMetrics(*(per_map(array) for array in outcome.metrics))
    return Outcome(per_feature(outcome.selected), per_feature(outcome.labels),
                   per_map(outcome.winner), per_map(outcome.n_selected), metrics)
