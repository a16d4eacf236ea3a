"""Temporal models compared as predictors: Brier score (MSE), log loss, ROC AUC and, at threshold
0.5, accuracy, precision, recall and F1 of their predictions against observations made later (e.g.
a test week, or ground-truth presence)."""
from __future__ import annotations

from typing import Mapping, NamedTuple, Sequence

import numpy as np

from .. import _checks
from ..history import History
from ..models.base import ModelState, TemporalModel, fit
from .metrics import brier_score, classification, log_loss, roc_auc

_QUERY_BLOCK = 4096  # prediction times per call (scores [F, block] at a time)
_STEP_BLOCK = 64  # online steps whose observations are cut from the whole history at once


class PredictiveScores(NamedTuple):
    """One model's scores over every target. brier, log_loss (probabilities clipped to
    [1e-7, 1 - 1e-7]), accuracy, precision, recall, f1 (decisions p > 0.5; metrics.classification):
    NaN when its scores are not all probabilities in [0, 1]; roc_auc: NaN without both outcomes
    among the targets."""

    model: str
    brier: float
    log_loss: float
    roc_auc: float
    targets: int
    accuracy: float = float("nan")
    precision: float = float("nan")
    recall: float = float("nan")
    f1: float = float("nan")


class PredictiveComparison(NamedTuple):
    """rows: one PredictiveScores per model, in the order given. predictions: {model: [F, T]
    float32} the prediction at every target (0 where the target history has no observation)."""

    rows: list
    predictions: dict

    def table(self, digits: int = 4) -> str:
        """The rows as a Markdown table."""
        lines = ["| model | MSE (Brier) | log loss | ROC AUC | accuracy | precision | recall | F1 "
                 "| targets |", "|---|---:|---:|---:|---:|---:|---:|---:|---:|"]
        for row in self.rows:
            values = [f"{value:.{digits}f}" for value in (row.brier, row.log_loss, row.roc_auc,
                                                          row.accuracy, row.precision,
                                                          row.recall, row.f1)]
            lines.append(f"| {row.model} | " + " | ".join(values) + f" | {row.targets} |")
        return "\n".join(lines)

    def best(self, metric: str = "brier") -> str:
        """The model with the best `metric` (lowest brier / log_loss, highest roc_auc, accuracy,
        precision, recall or f1)."""
        highest = ("roc_auc", "accuracy", "precision", "recall", "f1")
        if metric not in ("brier", "log_loss") + highest:
            raise ValueError(f"metric must be one of brier, log_loss, {', '.join(highest)}; got "
                             f"{metric!r}")
        values = np.array([getattr(row, metric) for row in self.rows])
        if metric in highest:
            values = -values
        return self.rows[int(np.nanargmin(values))].model


def predictive(models: Mapping[str, TemporalModel] | Sequence[TemporalModel], training: History,
               targets: History, observations: History | None = None,
               step: float | Mapping[str, float] | None = None) -> PredictiveComparison:
    """Fit every model on `training` and score its predictions of `targets`.

    targets: a History of the later outcomes (an outcome is state == +1) at their times and
    features. observations: optional History of what was observed while the targets happened
    (e.g. noisy detections, where the targets are ground truth): the models are then also updated
    with it, `step` seconds at a time, and every target is predicted from the state holding the
    observations made before its step began (online filtering). Without it, every target is
    predicted from the training fit alone. step: seconds, or {name: seconds} for every model (a
    model that refits on all its observations at every update may need longer steps).
    models: {name: model}, or a sequence of models named by model.name.
    """
    named = _named(models)
    if not isinstance(training, History) or not isinstance(targets, History):
        raise TypeError("training and targets must be tempjax Histories")
    _checks.check_same("targets.num_features", targets.num_features, "training.num_features",
                       training.num_features)
    if observations is not None:
        if not isinstance(observations, History):
            raise TypeError(f"observations must be a tempjax History, got "
                            f"{type(observations).__name__}")
        _checks.check_same("observations.num_features", observations.num_features,
                           "training.num_features", training.num_features)
        steps = _steps(step, named)
    elif step is not None:
        raise ValueError("step is used only with observations")

    mask = targets.mask
    outcomes = targets.states == 1
    rows, predictions = [], {}
    for name, model in named.items():
        state = fit(model, training)
        if observations is None:
            predicted = predict_at(model, state, targets)
        else:
            predicted = _filtered(model, state, targets, observations, steps[name])
        predictions[name] = predicted
        rows.append(scores_of(name, predicted, outcomes, mask))
    return PredictiveComparison(rows, predictions)


def predict_at(model: TemporalModel, state: ModelState, targets: History, where=None):
    """[F, T] float32 predictions of `model` in `state` at the time of every valid observation of
    `targets` (restricted to `where` [F, T] if given); 0 elsewhere."""
    valid = targets.mask if where is None else targets.mask & where
    features, steps = np.nonzero(valid)
    predicted = np.zeros(targets.times.shape, np.float32)
    predicted[features, steps] = _scores(model, state, features, targets.times[features, steps])
    return predicted


def _scores(model, state, features, times) -> np.ndarray:
    """[N] float32 scores of `model` in `state` for feature features[n] at times[n] (absolute
    seconds), each distinct time predicted once."""
    query, position = np.unique(times, return_inverse=True)
    scores = np.zeros(len(times), np.float32)
    for start in range(0, len(query), _QUERY_BLOCK):
        block = query[start:start + _QUERY_BLOCK]
        inside = (position >= start) & (position < start + len(block))
        predicted = np.asarray(model.predict(state, block))
        scores[inside] = predicted[features[inside], position[inside] - start]
    return scores


def _filtered(model, state, targets: History, observations: History, step: float):
    """Predictions of each target from the state updated with the observations before its step.

    Steps are [edges[k], edges[k + 1]), edges = start + k step (start: the earliest target or
    observation). Each step's targets and observations are found once, before the loop: the
    targets sorted by step, the observations cut from the history a block of steps at a time, so
    that a step costs its own observations rather than a pass over the whole history.
    """
    target_times, observed_times = targets.times[targets.mask], observations.times[
        observations.mask]
    if target_times.size == 0:
        return np.zeros(targets.times.shape, np.float32)
    start = min(target_times.min(), observed_times.min(initial=np.inf))
    stop = max(target_times.max(), observed_times.max(initial=-np.inf))
    lows = np.arange(start, stop + step, step)
    edges = np.append(lows, lows[-1] + step)
    features, columns = np.nonzero(targets.mask)
    times = targets.times[features, columns]
    # side="right": a target on an edge belongs to the step that edge begins.
    steps = np.searchsorted(edges, times, side="right") - 1
    order = np.argsort(steps, kind="stable")
    features, columns, times = features[order], columns[order], times[order]
    bounds = np.searchsorted(steps[order], np.arange(len(edges)))  # step k: bounds[k]:bounds[k+1]
    predicted = np.zeros(targets.times.shape, np.float32)
    for k in range(len(lows)):
        if k % _STEP_BLOCK == 0:
            block = observations.window(edges[k], edges[min(k + _STEP_BLOCK, len(lows))])
        here = slice(bounds[k], bounds[k + 1])
        if bounds[k] < bounds[k + 1]:
            predicted[features[here], columns[here]] = _scores(model, state, features[here],
                                                               times[here])
        if block.num_observations:
            chunk = block.window(edges[k], edges[k + 1])
            if chunk.num_observations:
                state = model.update(state, chunk)
    return predicted


def scores_of(name: str, predicted, outcomes, mask) -> PredictiveScores:
    """The PredictiveScores of predictions [F, T] of outcomes [F, T] (bool) where mask [F, T]."""
    selected = predicted[mask]
    probabilities = bool(np.all((selected >= 0) & (selected <= 1)))
    decisions = (classification(predicted, outcomes, mask) if probabilities
                 else (float("nan"),) * 4)
    return PredictiveScores(
        name,
        brier_score(predicted, outcomes, mask) if probabilities else float("nan"),
        log_loss(predicted, outcomes, mask) if probabilities else float("nan"),
        roc_auc(predicted, outcomes, mask), int(mask.sum()), *decisions)


def _steps(step, named: dict) -> dict:
    """{name: positive seconds} of every model from `step` (seconds, or {name: seconds})."""
    if step is None:
        raise ValueError("step (seconds) is needed with observations")
    if not isinstance(step, Mapping):
        step = _checks.positive("step", step)
        return {name: step for name in named}
    unknown = [name for name in step if name not in named]
    if unknown:
        raise ValueError(f"step names {unknown[0]!r}, which is not among the models "
                         f"({', '.join(map(str, named))})")
    missing = [name for name in named if name not in step]
    if missing:
        raise ValueError(f"step gives no seconds for model {missing[0]!r}")
    return {name: _checks.positive(f"step[{name!r}]", step[name]) for name in named}


def _named(models) -> dict:
    if isinstance(models, Mapping):
        named = dict(models)
    else:
        named = {}
        for model in models:
            name = getattr(model, "name", None)
            if name in named:
                raise ValueError(f"two models are named {name!r}: pass a {{name: model}} mapping")
            named[name] = model
    if not named:
        raise ValueError("models is empty")
    for name, model in named.items():
        if not isinstance(model, TemporalModel):
            raise TypeError(f"models[{name!r}] must be a TemporalModel, got "
                            f"{type(model).__name__}")
    return named
