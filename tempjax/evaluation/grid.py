"""The grid of the thesis tables: every model x parameter x strategy x parameter, plus the baseline.

Each configuration is fitted on a training History, scores the map features at every test traversal,
selects features per local map, votes the heading with the selected features' matches only and is
compared with the ground truth. All configurations are evaluated on the same test cases (traversal x
local map), so their per-case results are paired samples for the t-tests.

Vectorised as far as the pieces allow: one fit and one prediction per model (all test times at
once), one selection call per model and strategy kind (all its parameters and test traversals at
once, as the strategies batch over leading axes), and one vote over every configuration, traversal
and local map.
"""
from __future__ import annotations

import zlib
from typing import NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from .. import _checks, models, strategies
from .._progress import progress
from ..datasets.traversals import Traversals
from ..history import History
from ..models import registry
from .. import navigation
from . import statistics

DAY = 86400


class ModelSpec(NamedTuple):
    """A model of the grid: its registry name, the value shown in the tables' parameter column
    (None for models without one) and the keyword parameters it is built with
    (`tempjax.models.registry.build(name, **params)`)."""

    name: str
    parameter: float | None
    params: dict

    def build(self) -> models.TemporalModel:
        return registry.build(self.name, **self.params)


class Configuration(NamedTuple):
    """One row of the thesis tables."""

    model: str
    parameter: float | None
    strategy: str
    strategy_parameter: float | None

    @property
    def label(self) -> str:
        """e.g. 'fremen(2) n_best(500)', 'sliding_average(43200) quantile(0.5)', 'static all'."""
        return f"{_call(self.model, self.parameter)} {_call(self.strategy, self.strategy_parameter)}"


def _call(name: str, value) -> str:
    return name if value is None else f"{name}({np.format_float_positional(value, trim='-')})"


BASELINE = Configuration("static", None, "all", None)
# The strategy parameters of the thesis tables.
THESIS_STRATEGIES = (("n_best", (250, 500, 1000)), ("quantile", (0.25, 0.5, 0.75)),
                     ("monte_carlo", (250, 500, 1000)))


def thesis_models(spacing: float = 30 * DAY, span: float | None = None) -> list[ModelSpec]:
    """The models of the grid: the thesis' parameters, plus ones scaled to the data.

    spacing: seconds between sessions; span: seconds the data covers (default 12 x spacing). FreMEn
    looks for periods span / k down to twice the spacing (the shortest period sessions that far
    apart can show); the sliding average uses the thesis' 12 h and also the session spacing.

    The periodic model (order 1, frequencies shared per local map) starts from FreMEn's candidates
    span // k down to 2 h, which is all its grid allows (periods below twice the spacing alias).
    """
    spacing = _checks.positive("spacing", spacing)
    span = 12 * spacing if span is None else _checks.positive("span", span)
    longest = int(round(span))
    count = max(1, int(span // (2 * spacing)))
    periods = np.array([longest // k for k in range(1, count + 1)])
    return [
        ModelSpec("sum", None, {}),
        ModelSpec("weighted_sum", 2.0, {"w": 2.0}),
        ModelSpec("sliding_average", 43200.0, {"tau": 43200.0}),
        ModelSpec("sliding_average", float(spacing), {"tau": float(spacing)}),
        ModelSpec("fremen", 1.0, {"order": 1, "periods": periods}),
        ModelSpec("fremen", 2.0, {"order": 2, "periods": periods}),
        # P_M, the chance that a feature that is there goes unmatched: the filter's default and
        # the high miss rate of seasonal images.
        ModelSpec("persistence", 0.1, {"P_M": 0.1}),
        ModelSpec("persistence", 0.9, {"P_M": 0.9}),
        ModelSpec("periodic", 1.0, {"order": 1, "shared": True, "max_period": longest}),
    ]


def thesis_grid(model_specs: Sequence[ModelSpec], strategy_grid=THESIS_STRATEGIES
                ) -> list[Configuration]:
    """The baseline, then every model x strategy x parameter, in table order."""
    grid = [BASELINE]
    for spec in model_specs:
        for kind, values in strategy_grid:
            for value in values:
                strategies.strategy(kind, value)  # validates the kind and the parameter
            grid += [Configuration(spec.name, spec.parameter, kind, value) for value in values]
    return grid


def choose_models(model_specs: Sequence[ModelSpec], text: str) -> list[ModelSpec]:
    """The specs named in `text`: 'sum,fremen:2' (NAME: every parameter of that model)."""
    chosen = []
    for item in str(text).split(","):
        name, _, value = item.strip().partition(":")
        found = [spec for spec in model_specs if spec.name == name and (
            not value or (spec.parameter is not None and _same_number(spec.parameter, value)))]
        if not found:
            known = ", ".join(sorted({_call(s.name, s.parameter).replace("(", ":").rstrip(")")
                                      for s in model_specs}))
            raise ValueError(f"model {item.strip()!r} is not in the grid (choose from {known})")
        chosen += [spec for spec in found if spec not in chosen]
    return chosen


def _same_number(parameter: float, text: str) -> bool:
    try:
        return float(text) == parameter
    except ValueError:
        return False


def parse_strategies(text: str) -> tuple:
    """A strategy grid from 'n_best:250,n_best:500,quantile:0.5' (`tempjax.strategies.parse`)."""
    grid = {}
    for item in str(text).split(","):
        kind = strategies.parse(item.strip()).kind  # validates the kind and the value
        value = item.partition(":")[2].strip()
        value = None if kind == "all" else float(value) if kind == "quantile" else int(value)
        grid.setdefault(kind, []).append(value)
    return tuple((kind, tuple(values)) for kind, values in grid.items())


class GridResult(NamedTuple):
    """Per configuration C and test case N (traversal x local map):

    n_matched, n_correct, n_incorrect: [C, N] int32 matches of the selected features (correct: within
    the tolerance of the true shift). shift: [C, N] the voted dx (px). deviation: [C, N]
    |true offset - estimated offset| (px). sessions, places: [N] the case's traversal and map.
    selected: [C, N] number of selected features. map_sessions: [N] the case's map session (None
    where one map serves every case).
    """

    configurations: tuple
    sessions: np.ndarray
    places: np.ndarray
    selected: np.ndarray
    n_matched: np.ndarray
    n_correct: np.ndarray
    n_incorrect: np.ndarray
    shift: np.ndarray
    deviation: np.ndarray
    map_sessions: np.ndarray | None = None

    @property
    def labels(self) -> list[str]:
        return [c.label for c in self.configurations]

    @property
    def r_ca(self) -> np.ndarray:
        """[C, N] correct / all matches of every case (0 where nothing was matched)."""
        return np.asarray(navigation.r_ca(self.n_correct, self.n_matched), np.float64)


def concatenate(results: Sequence[GridResult]) -> GridResult:
    """The cases of several results of the same configurations, one after the other."""
    first = results[0]
    for other in results[1:]:
        if other.configurations != first.configurations:
            raise ValueError("the results hold different configurations")
    joined = {field: np.concatenate([getattr(r, field) for r in results], axis=-1)
              for field in GridResult._fields[1:-1]}
    maps = [r.map_sessions for r in results]
    joined["map_sessions"] = (None if any(m is None for m in maps)
                              else np.concatenate(maps))
    return GridResult(first.configurations, **joined)


def run_grid(training: History, test: Traversals, configurations: Sequence[Configuration],
             model_specs: Sequence[ModelSpec], tolerance: float = 30.0, seed: int = 0,
             show_progress: bool = True) -> GridResult:
    """Evaluate `configurations` (models looked up in `model_specs` by name and parameter).

    tolerance: a match is correct within this many px of the true shift. The heading is voted with
    BearNav's rule (`tempjax.heading.histogram_vote` defaults).
    """
    if test.expected is None:
        raise ValueError("the test traversals have no ground truth to compare the heading with")
    tolerance = _checks.positive("tolerance", tolerance)
    configurations = tuple(configurations)
    keep = selections(training, test, configurations, model_specs, seed, show_progress)
    return vote(configurations, test, keep, tolerance)


def selections(training: History, test: Traversals, configurations: Sequence[Configuration],
               model_specs: Sequence[ModelSpec], seed: int = 0, show_progress: bool = True
               ) -> np.ndarray:
    """[C, Q, F] bool: the features each configuration selects at each test traversal.

    One fit and one prediction (at all Q test times) per model, one selection call per model and
    strategy kind. The Monte-Carlo draws depend on the seed and the model only, so a configuration
    selects the same features in any grid.
    """
    if training.layout != "maps" or training.num_features != test.num_features:
        raise ValueError(f"training must be a map-layout History of the test traversals' "
                         f"{test.num_features} features, got {training!r}")
    specs = {(spec.name, spec.parameter): spec for spec in model_specs}
    specs.setdefault(("static", None), ModelSpec("static", None, {}))
    groups = model_groups(configurations, specs)
    keep = np.zeros((len(configurations), test.num_traversals, test.num_features), bool)
    for key, members in progress(list(groups.items()), desc="models", enabled=show_progress):
        model = specs[key].build()
        scores = jnp.asarray(model.predict(models.fit(model, training), test.times)).T  # [Q, F]
        random_key = jax.random.fold_in(jax.random.key(seed), zlib.crc32(repr(key).encode()))
        select_members(keep, configurations, members, scores, test, random_key)
    return keep


def model_groups(configurations: Sequence[Configuration], specs: dict) -> dict:
    """{(model, parameter): [indices of the configurations of that model]}, in grid order; every
    model must be in `specs` (keyed alike)."""
    groups = {}
    for index, configuration in enumerate(configurations):
        key = (configuration.model, configuration.parameter)
        if key not in specs:
            raise ValueError(f"configuration {configuration.label!r}: no model "
                             f"{configuration.model!r} with parameter {configuration.parameter!r}")
        groups.setdefault(key, []).append(index)
    return groups


def select_members(keep: np.ndarray, configurations, members, scores, test: Traversals,
                   random_key) -> None:
    """Write into keep [C, Q, F] the selections of the configurations `members` (of one model)
    from its scores [Q, F] at the Q test traversals: one call per strategy kind."""
    by_kind = {}
    for index in members:
        by_kind.setdefault(configurations[index].strategy, []).append(index)
    response = test.keypoints[:, KEYPOINT_RESPONSE] if test.keypoints is not None else None
    for kind, indices in by_kind.items():
        keep[indices] = _select(kind, [configurations[i].strategy_parameter for i in indices],
                                scores, test.feature_map, test.num_maps, random_key, response)


KEYPOINT_RESPONSE = 4  # column of the detector response in the traversals' keypoints


def _select(kind: str, parameters, scores, feature_map, num_maps, key, response=None
            ) -> np.ndarray:
    """[P, Q, F] masks of one strategy kind with P parameters, in one (compiled) call: the
    strategies batch over leading axes with one parameter per batch row. Quantile keeps exactly
    ceil((1 - p) n) features of a map of n, ties of the scores broken by the detector response
    [F] where known, then the index (`strategies.quantile(ties='break')`)."""
    batch = jnp.broadcast_to(scores, (len(parameters),) + scores.shape)
    if kind == "all":
        return np.asarray(strategies.all(batch, feature_map, num_maps))
    values = np.asarray(parameters, np.float64)[:, None] * np.ones(scores.shape[0])   # [P, Q]
    if kind == "quantile":
        return np.asarray(strategies.quantile(batch, values, feature_map, num_maps, ties="break",
                                              response=response))
    values = np.round(values).astype(np.int64)
    if kind == "n_best":
        return np.asarray(strategies.n_best(batch, values, feature_map, num_maps))
    if kind == "monte_carlo":
        return np.asarray(strategies.monte_carlo(batch, values, key, feature_map, num_maps))
    raise ValueError(f"unknown strategy {kind!r}; choose from {strategies.KINDS}")


def vote(configurations, test: Traversals, keep: np.ndarray, tolerance: float) -> GridResult:
    """Vote every configuration x traversal x map with the selected features' matches [C, Q, F],
    in one call."""
    mask = keep & test.matched                                        # [C, Q, F]
    dx = np.broadcast_to(test.dx, mask.shape)
    metrics = navigation.evaluate(dx, mask, test.expected.T, tolerance, groups=test.feature_map,
                                  num_groups=test.num_maps)
    one_hot = test.feature_map[:, None] == np.arange(test.num_maps)   # [F, M]
    selected = keep.astype(np.int32) @ one_hot.astype(np.int32)
    cases = test.num_traversals * test.num_maps

    def flat(values):
        return np.asarray(values).reshape(len(configurations), cases)

    return GridResult(
        configurations,
        np.repeat(test.sessions, test.num_maps), np.tile(test.places, test.num_traversals),
        flat(selected), *(flat(values) for values in metrics))


class Summary(NamedTuple):
    """The tables of a GridResult.

    rows: one dict per configuration (in the result's order) with the columns of `COLUMNS`.
    tests: the paired t-tests of the deviations between every two configurations; domination:
    their domination counts (the thesis' table). deviation, r_ca: every configuration against the
    baseline on the per-case deviation and r_c/a (paired t-test, Holm's correction over the
    configurations, bootstrap interval of the mean difference).
    """

    rows: list
    tests: statistics.PairedTests
    domination: statistics.Domination
    deviation: statistics.PairedDifference | None = None
    r_ca: statistics.PairedDifference | None = None


GOOD_DEVIATION = 35.0  # px; the share of cases below it is reported
COLUMNS = ("model", "parameter", "strategy", "strategy_parameter", "selected", "n_matched",
           "n_correct", "n_incorrect", "r_ca", "r_ci", "mean_deviation", "median_deviation",
           "share_under_35", "n_d", "n_s", "delta", "p_vs_baseline", "vs_baseline",
           "deviation_difference", "deviation_ci_low", "deviation_ci_high", "p_deviation",
           "p_deviation_holm", "deviation_vs_baseline", "r_ca_difference", "r_ca_ci_low",
           "r_ca_ci_high", "p_r_ca", "p_r_ca_holm", "r_ca_vs_baseline")


def summarise(result: GridResult, alpha: float = 0.05, seed: int = 0) -> Summary:
    """Per configuration: means over the test cases of the counts and ratios
    (`navigation.summary`), the deviation's mean, median and share below 35 px, the domination
    counts of the paired t-tests (p_vs_baseline, vs_baseline: the uncorrected test against the
    baseline, the first configuration, as in the thesis' table), and against the baseline on the
    deviation and on r_c/a: the mean paired difference (configuration - baseline), its 95%
    bootstrap interval (seeded), the paired t-test's p-value, Holm's correction of it over the
    configurations and the verdict at `alpha` after the correction."""
    tests = statistics.paired_tests(result.deviation, alpha)
    counts = statistics.domination(tests.better)
    deviation = statistics.against_reference(result.deviation, 0, alpha, seed=seed)
    r_ca = statistics.against_reference(result.r_ca, 0, alpha, lower_is_better=False, seed=seed)
    rows = []
    for index, configuration in enumerate(result.configurations):
        columns = navigation.summary(navigation.NavigationMetrics(
            result.n_matched[index], result.n_correct[index], result.n_incorrect[index],
            result.shift[index], result.deviation[index]))
        verdict = ("better" if tests.better[index, 0] else
                   "worse" if tests.better[0, index] else "")
        against = {}
        for name, test in (("deviation", deviation), ("r_ca", r_ca)):
            against |= {
                f"{name}_difference": float(test.difference[index]),
                f"{name}_ci_low": float(test.low[index]),
                f"{name}_ci_high": float(test.high[index]),
                f"p_{name}": float(test.pvalue[index]),
                f"p_{name}_holm": float(test.adjusted[index]),
                f"{name}_vs_baseline": ("better" if test.better[index] else
                                        "worse" if test.worse[index] else "")}
        rows.append({
            "model": configuration.model, "parameter": configuration.parameter,
            "strategy": configuration.strategy,
            "strategy_parameter": configuration.strategy_parameter,
            "selected": float(result.selected[index].mean()),
            **{key: columns[key] for key in ("n_matched", "n_correct", "n_incorrect", "r_ca",
                                             "r_ci", "mean_deviation", "median_deviation")},
            "share_under_35": float(np.mean(result.deviation[index] < GOOD_DEVIATION)),
            "n_d": int(counts.n_d[index]), "n_s": int(counts.n_s[index]),
            "delta": int(counts.delta[index]),
            "p_vs_baseline": float(tests.pvalue[index, 0]), "vs_baseline": verdict,
            **against,
        })
    return Summary(rows, tests, counts, deviation, r_ca)
