"""Every registered model on the published data sets, against the published figures.

- `door`: the greg door of the FreMEn benchmarks (data/greg_door, one state a minute): fitted on the
  70 training days, scored on test weeks 1-4 (FreMEn's published MSE of orders 0-5 on them:
  `FREMEN_DOOR_MSE`).
- `room`: Perpetua's room (data/perpetua_room; Saavedra-Ruiz et al.): 8 landmarks, noisy
  detections every 0.5 s. The models are fitted on the training sequence, then run online over the
  test sequence (put after the training on one clock): updated with the test detections `step`
  seconds at a time, each ground-truth instant of the 10-s grid predicted from the detections
  before its step. Scored against the true presence with Perpetua's metrics (accuracy, precision,
  recall, F1 at 0.5) plus Brier, log loss and ROC AUC. Where the reference outputs of the original
  Perpetua are given (perpetua_reference.npz), its grid predictions on the same test sequence
  (filter started at the test's first instant, each grid point predicted from the detections at or
  before it) are scored on the same targets as one more row.

Models are the registry's (`registered_models`): a model module registered later appears here too.
"""
from __future__ import annotations

from pathlib import Path
from typing import Mapping

import numpy as np

from ..datasets.perpetua import read_presence_sequence
from ..history import History
from ..models import registry
from ..models.base import TemporalModel
from .comparison import PredictiveComparison, _named, predictive, scores_of

FREMEN_DOOR_MSE = (0.0839, 0.0755, 0.0715, 0.0684, 0.0685, 0.0687)  # orders 0..5, weeks 1-4
ROOM_GRID = 10.0  # seconds between the ground-truth instants scored (the reference's grid)
REFERENCE_ROW = "Perpetua (original)"


def registered_models(overrides: Mapping[str, dict] | None = None) -> dict:
    """{name: model} of every registered model with its default parameters, those of
    `overrides[name]` replacing them (e.g. {"fremen": {"order": 3}})."""
    overrides = dict(overrides or {})
    names = registry.names()
    unknown = sorted(set(overrides) - set(names))
    if unknown:
        raise ValueError(f"overrides names unknown model {unknown[0]!r}; registered: "
                         f"{', '.join(names)}")
    return {name: registry.build(name, **overrides.get(name, {})) for name in names}


def door(folder, models: Mapping[str, TemporalModel] | None = None, weeks=(1, 2, 3, 4),
         thin: int = 1) -> PredictiveComparison:
    """Every model fitted on the door's training minutes (every `thin`-th) and scored on the test
    `weeks`; models: {name: model} (default: `registered_models()`)."""
    folder = Path(folder)
    thin = int(thin)
    if thin < 1:
        raise ValueError(f"thin must be >= 1, got {thin}")
    weeks = tuple(int(week) for week in weeks)
    bad = [week for week in weeks if not 1 <= week <= 4]
    if not weeks or bad:
        raise ValueError(f"weeks must be among 1..4, got {weeks}")
    training = _door_minutes(folder / "training_data.txt")[::thin]
    test = np.concatenate([_door_minutes(folder / f"test_week_{week}.txt") for week in weeks])
    history = History.from_events(training[None, :, 0], training[None, :, 1])
    targets = History.from_events(test[None, :, 0], test[None, :, 1])
    return predictive(registered_models() if models is None else models, history, targets)


def room(folder, models: Mapping[str, TemporalModel] | None = None, reference=None,
         step: float = ROOM_GRID, test_duration: float | None = None,
         steps: Mapping[str, float] | None = None) -> PredictiveComparison:
    """Every model on the room's test sequence online (module notes); `reference`: the path of
    perpetua_reference.npz, whose original-Perpetua row is added; `test_duration`: seconds of the
    test scored (default: all of it); `steps`: {name: seconds} of the models updated at another
    step than `step`.

    Cost: a step is one update per model. Models that refit on all their observations at every
    update (periodic, hypertime: no finite statistics) cost a fit of the whole history per step;
    at the 10-s step, 1080 fits of up to ~22,000 observations per landmark each (seconds per fit on
    a CPU), so a longer step for them (`steps`) bounds the run."""
    folder = Path(folder)
    training = read_presence_sequence(folder / "train_3h.npz")
    duration = float(np.max(training.truth.times[training.truth.mask])) + 0.5
    testing = read_presence_sequence(folder / "test_3h.npz", shift=duration)
    truth, detections = testing.truth, testing.detections
    grid = np.abs(np.mod(truth.times - duration, ROOM_GRID)) < 1e-6
    if test_duration is not None:
        if not test_duration > 0:
            raise ValueError(f"test_duration must be > 0 s, got {test_duration!r}")
        grid &= truth.times < duration + test_duration
        detections = detections.before(duration + test_duration)
    targets = History.from_events(np.where(grid & truth.mask, truth.times, 0.0), truth.states,
                                  mask=grid & truth.mask)
    models = _named(registered_models() if models is None else models)
    steps = dict(steps or {})
    unknown = sorted(set(steps) - set(models))
    if unknown:
        raise ValueError(f"steps names {unknown[0]!r}, which is not among the models "
                         f"({', '.join(map(str, models))})")
    result = predictive(models, training.detections, targets, observations=detections,
                        step={name: steps.get(name, step) for name in models})
    if reference is None:
        return result
    original = _reference_predictions(reference, targets, duration)
    row = scores_of(REFERENCE_ROW, original, targets.states == 1, targets.mask)
    return PredictiveComparison(result.rows + [row],
                                {**result.predictions, REFERENCE_ROW: original})


def _reference_predictions(path, targets: History, shift: float) -> np.ndarray:
    """The original Perpetua's best-pair beliefs at every target (the reference's test grid)."""
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as data:
            grid, best = data["room_grid_t"], data["room_test_grid_best"]
            truth = data["room_test_gt_on_grid"]
    except (OSError, ValueError, KeyError) as error:
        raise ValueError(f"{path}: not a Perpetua reference file with the room's test grid "
                         f"({error})") from None
    predicted = np.zeros(targets.times.shape, np.float32)
    for row in range(targets.num_features):
        valid = targets.mask[row]
        position = np.searchsorted(grid + shift, targets.times[row, valid])
        if best.shape[0] <= row or (position >= len(grid)).any():
            raise ValueError(f"{path}: its grid does not cover landmark row {row}'s targets")
        if not np.allclose(grid[position] + shift, targets.times[row, valid]):
            raise ValueError(f"{path}: its grid is not the room's 10-s grid")
        if not np.array_equal(truth[row, position] == 1, targets.states[row, valid] == 1):
            raise ValueError(f"{path}: its ground truth differs from the data's at row {row}")
        predicted[row, valid] = best[row, position]
    return predicted


def _door_minutes(path: Path) -> np.ndarray:
    """[N, 2] int64 (unix seconds, state) of a door file."""
    try:
        minutes = np.loadtxt(path, dtype=np.int64, ndmin=2)
    except (OSError, ValueError) as error:
        raise ValueError(f"{path}: not a readable door file of 'seconds state' lines "
                         f"({error})") from None
    if minutes.shape[1] != 2:
        raise ValueError(f"{path}: expected 2 columns (seconds, state), got {minutes.shape[1]}")
    return minutes
