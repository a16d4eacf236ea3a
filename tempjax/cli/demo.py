"""tempjax demo: simulate a route, fit every model on the first weeks, score the later visits,
then repeat the later traversals with every model x selection strategy.

The demo is a list of tables (`TABLES`), each a function of one `Experiment` (the route, the
train/test split and every model's scores at the later visits); models are listed in `MODELS`.
"""
from __future__ import annotations

import textwrap
import time
from typing import Callable, NamedTuple

import numpy as np

import jax

from .. import _checks, evaluation, models, strategies
from .._progress import progress
from ..datasets.simulate import DAY, SimulatedRoute
from ..history import History
from ..models import TemporalModel, fit
from ..repeat import Visits, replay
from . import _options
from .simulate import add_route_arguments, describe, route_from_args


class DemoModel(NamedTuple):
    """A model of the demo: its label, a builder, and whether its scores are probabilities (then
    the Brier score and log loss are reported too)."""

    label: str
    build: Callable[[], TemporalModel]
    probabilistic: bool = False


MODELS = [
    DemoModel("static", models.static),
    DemoModel("sum", models.sum),
    DemoModel("weighted_sum(w=2)", lambda: models.weighted_sum(2.0)),
    DemoModel("sliding_average(tau=43200)", lambda: models.sliding_average(43200.0)),
    DemoModel("fremen(order=2)", lambda: models.fremen(order=2), probabilistic=True),
    DemoModel("persistence", models.persistence),
]


class Experiment(NamedTuple):
    """The route split after `train_days`: models fitted on `train`, scored at the later traversals.

    entries: the DemoModels scored. split_time: absolute seconds.
    test_columns: [Q] traversals (columns of the route's history) after the split.
    query_times: [Q] absolute seconds each later traversal is scored at (the median time of its
        map visits; a traversal takes minutes).
    outcomes: [F, Q] bool, matched correctly then. mask: [F, Q] bool, the feature's map was visited.
    scores: {label: [F, Q] numpy}. seconds: {label: fit and predict seconds, compilation included}.
    show_progress: whether the tables' long work shows a progress bar.
    fitted: {label: (TemporalModel, ModelState)} every model and its state fitted on `train`, for
        the later tables (their compiled functions are reused); a table fits a model missing here.
    """

    route: SimulatedRoute
    entries: list
    train_days: int
    split_time: float
    train: History
    test_columns: np.ndarray
    query_times: np.ndarray
    outcomes: np.ndarray
    mask: np.ndarray
    scores: dict
    seconds: dict
    show_progress: bool = True
    fitted: dict | None = None


class Table(NamedTuple):
    title: str
    header: list
    rows: list
    notes: tuple = ()


def register(parser) -> None:
    parser.description = (
        "Simulate a teach-and-repeat route, fit every temporal model on the first --train-days, "
        "predict the later traversals and print how well each model's scores pick the features "
        "that were then matched correctly.")
    add_route_arguments(parser)
    parser.add_argument("--train-days", type=int,
                        help="days used for fitting; the later days are predicted (default: "
                             "three quarters of --days, rounded down)")
    quiet = parser.add_argument("--quiet", dest="no_progress", action="store_true",
                                help="no progress bars")
    _options.alias(parser, quiet, "--no-progress")
    parser.set_defaults(run=_checked_run)


def _checked_run(args) -> int:
    _options.require(*_options.progress_bars(args.no_progress))
    return run(args)


def run(args) -> int:
    started = time.perf_counter()
    route = route_from_args(args)
    print(describe(route))
    train_days = args.days * 3 // 4 if args.train_days is None else args.train_days
    experiment = prepare(route, train_days, MODELS, show_progress=not args.no_progress)
    for make_table in TABLES:
        print()
        print(format_table(make_table(experiment)))
    print(f"\ndemo took {time.perf_counter() - started:.1f} s (JAX compilation, or loading its "
          "programs from the persistent compilation cache, included)")
    return 0


def prepare(route: SimulatedRoute, train_days: int, entries=MODELS,
            show_progress: bool = True) -> Experiment:
    """Split the route after `train_days` days, fit every model on the first part and score every
    feature at every later traversal."""
    train_days = _checks.count("train_days", train_days)
    days = route.settings["days"]
    if not 1 <= train_days < days:
        raise ValueError(f"train_days must be in [1, {days - 1}] for a route of {days} days, "
                         f"got {train_days}")
    history = route.history
    split_time = route.settings["start"] + train_days * DAY
    train = history.before(split_time)
    visit_times = np.where(history.visit_mask, history.visit_times, np.nan)
    test_columns = np.flatnonzero(np.nanmin(visit_times, axis=0) >= split_time)
    query_times = np.nanmedian(visit_times[:, test_columns], axis=0)
    outcomes = history.states[:, test_columns] == 1
    mask = history.mask[:, test_columns]
    scores, seconds, fitted = {}, {}, {}
    # One model at a time, so that each one's seconds are its own.
    bar = progress(entries, desc="fit and predict", enabled=show_progress)
    for entry in bar:
        bar.set_postfix_str(entry.label)
        started = time.perf_counter()
        model = entry.build()
        state = fit(model, train)
        scores[entry.label] = np.asarray(model.predict(state, query_times))
        seconds[entry.label] = time.perf_counter() - started
        fitted[entry.label] = (model, state)
    return Experiment(route, list(entries), train_days, split_time, train, test_columns,
                      query_times, outcomes, mask, scores, seconds, show_progress, fitted)


def model_table(experiment: Experiment) -> Table:
    """AUC, precision of the top half per map visit, Brier score and log loss of every model, and of
    the simulation's true match probability as the best any model can do."""
    rows = [[entry.label,
             *_predictive_metrics(experiment, experiment.scores[entry.label], entry.probabilistic),
             f"{experiment.seconds[entry.label]:.2f}"] for entry in experiment.entries]
    truth = experiment.route.match_probability[:, experiment.test_columns]
    rows.append(["(true probability)", *_predictive_metrics(experiment, truth, True), "-"])
    base_rate = experiment.outcomes[experiment.mask].mean()
    test_days = experiment.route.settings["days"] - experiment.train_days
    return Table(
        title=(f"Scores at the {len(experiment.test_columns)} traversals of the last {test_days} "
               f"days, models fitted on the first {experiment.train_days} days "
               f"({experiment.train.num_steps} traversals)"),
        header=["model", "AUC", "top-half precision", "Brier", "log loss", "fit+predict s"],
        rows=rows,
        notes=("AUC: of the score vs 'matched correctly' over all (feature, later visit) pairs; "
               "top-half precision: share matched correctly among the better-scored half of each "
               f"map at each visit (the share over all features is {base_rate:.3f}); Brier and log "
               "loss for models whose scores are probabilities; fit+predict s: wall time, JAX "
               "compilation (or loading its programs from the persistent compilation cache) "
               "included.",))


def _predictive_metrics(experiment: Experiment, scores, probabilistic: bool) -> list:
    outcomes, mask = experiment.outcomes, experiment.mask
    groups = experiment.route.history.feature_map
    values = [evaluation.roc_auc(scores, outcomes, mask),
              evaluation.precision_at_fraction(scores, outcomes, 0.5, groups=groups, mask=mask)]
    if probabilistic:
        values += [evaluation.brier_score(scores, outcomes, mask),
                   evaluation.log_loss(scores, outcomes, mask)]
    return [f"{value:.3f}" for value in values] + ["-"] * (4 - len(values))


def format_table(table: Table) -> str:
    """The table as aligned text: a title, a header, a rule, the rows, a blank line, the notes."""
    cells = [table.header, *table.rows]
    widths = [max(len(str(row[column])) for row in cells) for column in range(len(table.header))]

    def line(row):
        first = str(row[0]).ljust(widths[0])
        rest = (str(cell).rjust(width) for cell, width in zip(row[1:], widths[1:]))
        return "  ".join([first, *rest]).rstrip()

    rule = "  ".join("-" * width for width in widths)
    notes = [textwrap.fill(note, width=max(len(rule), 72)) for note in table.notes]
    return "\n".join([table.title, line(table.header), rule, *map(line, table.rows),
                      *([""] + notes if notes else [])])


# The strategy parameters of the thesis tables; its N are scaled to the demo's maps as if meant
# for maps of THESIS_MAP_SIZE features (so that N = 1000 keeps half a map).
THESIS_N = (250, 500, 1000)
THESIS_MAP_SIZE = 2000
QUANTILES = (0.25, 0.5, 0.75)


def scaled_n(map_size: float) -> list[int]:
    """The thesis' N best / Monte-Carlo N scaled to maps of `map_size` features (N = 1000 keeps
    half of a map)."""
    return [max(1, round(n * map_size / THESIS_MAP_SIZE)) for n in THESIS_N]


def later_visits(experiment: Experiment) -> Visits:
    """The later traversals as the matcher saw them, with the simulated true shifts."""
    history, columns = experiment.route.history, experiment.test_columns
    return Visits(history.visit_times[:, columns].T, (history.states[:, columns] != 0).T,
                  experiment.route.dx[:, columns].T, history.feature_map,
                  visited=history.visit_mask[:, columns].T,
                  expected=experiment.route.shifts[:, columns].T, at=experiment.query_times)


def navigation_table(experiment: Experiment) -> Table:
    """Repeat the later traversals with every model x strategy x parameter (each model fitted on
    the first days and learning from its own votes as it drives) and the unfiltered baseline:
    the thesis-table columns against the simulated true shifts."""
    visits = later_visits(experiment)
    map_size = float(np.mean(np.bincount(visits.feature_map, minlength=visits.num_maps)))
    counts = scaled_n(map_size)
    kinds = [("n_best", value) for value in counts] + [("quantile", p) for p in QUANTILES] + [
        ("monte_carlo", value) for value in counts]
    configurations = [strategies.strategy(kind, value) for kind, value in kinds]
    key = jax.random.key(experiment.route.settings["seed"])
    # The baseline, then each model's configurations, a kind (three of them) per vmapped replay:
    # one compiled replay per model serves its three, and the progress bar moves with each.
    chunk = len(QUANTILES)
    runs = [(experiment.entries[0], [strategies.strategy("all")])]
    runs += [(entry, configurations[start:start + chunk]) for entry in experiment.entries[1:]
             for start in range(0, len(configurations), chunk)]
    fitted = dict(experiment.fitted or {})

    def fitted_model(entry):
        if entry.label not in fitted:
            model = entry.build()
            fitted[entry.label] = (model, fit(model, experiment.train))
        return fitted[entry.label]

    outcomes = []
    bar = progress(runs, desc="repeat the route", enabled=experiment.show_progress)
    for entry, chosen in bar:
        bar.set_postfix_str(entry.label)
        model, state = fitted_model(entry)
        outcomes.append(replay(model, state, chosen, visits, key=key)[1])
    rows, results = [], []
    for (entry, chosen), outcome in zip(runs, outcomes):
        for index, strategy in enumerate(chosen):
            metrics = type(outcome.metrics)(*(array[index] for array in outcome.metrics))
            result = evaluation.navigation.summary(metrics)
            results.append(result)
            rows.append([f"{entry.label} {_strategy_label(strategy, counts)}",
                         f"{result['n_correct']:.1f}", f"{result['n_matched']:.1f}",
                         f"{result['r_ci']:.2f}", f"{result['r_ca']:.3f}",
                         f"{result['mean_deviation']:.2f}", f"{result['median_deviation']:.2f}"])
    best = min(range(1, len(results)), key=lambda i: results[i]["mean_deviation"],
               default=None)
    notes = [f"{len(visits)} traversals x {visits.num_maps} local maps of {map_size:.0f} features; "
             f"N best and Monte-Carlo N of the thesis (250, 500, 1000) scaled to these maps as "
             f"if meant for maps of {THESIS_MAP_SIZE} features: {', '.join(map(str, counts))}. Per map visit: "
             "correctly matched and matched selected features, r_c/i = correct / (incorrect + 1), "
             "r_c/a = correct / matched (0 without matches), heading deviation |true - voted "
             "shift| (px); means over the map visits."]
    if best is not None:
        baseline = results[0]
        notes.append(f"Best temporal configuration by mean heading deviation: {rows[best][0]} "
                     f"(r_c/a {results[best]['r_ca']:.3f}, mean deviation "
                     f"{results[best]['mean_deviation']:.2f} px; baseline {baseline['r_ca']:.3f}, "
                     f"{baseline['mean_deviation']:.2f} px).")
    return Table(
        title=(f"Repeating the last {len(visits)} traversals with temporally local maps "
               "(selected features vote the heading; every matched feature is learned from)"),
        header=["configuration", "correctly matched", "matched", "r_c/i", "r_c/a",
                "mean deviation", "median deviation"],
        rows=rows, notes=tuple(notes))


def _strategy_label(strategy, counts) -> str:
    """'n_best(500->25)': the thesis' N and the scaled n."""
    if strategy.kind not in ("n_best", "monte_carlo"):
        return strategy.label
    value = int(np.asarray(strategy.parameter))
    thesis = f"{THESIS_N[counts.index(value)]}->" if value in counts else ""
    return f"{strategy.kind}({thesis}{value})"


TABLES = [model_table, navigation_table]
