"""tj.evaluation.predictive: models scored against later observations, offline and online."""
import numpy as np
import pytest

import tempjax as tj


@pytest.fixture
def series():
    rng = np.random.default_rng(0)
    times = np.sort(rng.uniform(0, 10 * 86400, (3, 60)), axis=1)
    states = rng.choice([0, 1], (3, 60))
    training = tj.History.from_events(times[:, :40], states[:, :40])
    later = tj.History.from_events(times[:, 40:], states[:, 40:], mask=rng.random((3, 20)) < 0.8)
    return training, later


def test_scores_are_the_metrics_of_the_predictions(series):
    training, later = series
    models = {"mean": tj.models.fremen(order=0), "histogram": tj.models.time_histogram(86400.0,
                                                                                       3600.0)}
    result = tj.evaluation.predictive(models, training, later)
    assert [row.model for row in result.rows] == ["mean", "histogram"]
    for row in result.rows:
        model = models[row.model]
        state = tj.fit(model, training)
        expected = np.zeros(later.times.shape, np.float32)
        for f in range(3):
            valid = later.mask[f]
            expected[f, valid] = np.asarray(model.predict(state, later.times[f, valid]))[f]
        np.testing.assert_allclose(result.predictions[row.model], expected, atol=1e-6)
        outcomes = later.states == 1
        assert row.brier == pytest.approx(tj.evaluation.brier_score(expected, outcomes,
                                                                    later.mask), abs=1e-6)
        assert row.log_loss == pytest.approx(tj.evaluation.log_loss(expected, outcomes,
                                                                     later.mask), abs=1e-6)
        assert row.roc_auc == pytest.approx(tj.evaluation.roc_auc(expected, outcomes,
                                                                  later.mask), abs=1e-6)
        assert row.targets == later.num_observations
    assert result.best("brier") in models
    assert "| mean |" in result.table()


def test_online_updates_with_the_observations_before_each_step(series):
    training, later = series
    model = tj.models.sliding_average(3600.0)
    step = 86400.0
    result = tj.evaluation.predictive([model], training, later, observations=later, step=step)
    start = later.times[later.mask].min()
    for f, t in zip(*np.nonzero(later.mask)):
        time = later.times[f, t]
        seen = later.before(start + step * np.floor((time - start) / step))
        state = tj.fit(model, training)
        if seen.num_observations:
            state = model.update(state, seen)
        expected = float(model.predict(state, time)[f])
        assert result.predictions["sliding_average"][f, t] == pytest.approx(expected, abs=1e-6)


def _step_by_step(model, training, targets, observations, step):
    """The online predictions the plain way: at every step, the whole history windowed, each
    target of the step predicted on its own from the state before the step's observations."""
    state = tj.fit(model, training)
    start = min(targets.times[targets.mask].min(), observations.times[observations.mask].min())
    stop = max(targets.times[targets.mask].max(), observations.times[observations.mask].max())
    predicted = np.zeros(targets.times.shape, np.float32)
    for low in np.arange(start, stop + step, step):
        inside = targets.mask & (targets.times >= low) & (targets.times < low + step)
        for f, t in zip(*np.nonzero(inside)):
            predicted[f, t] = np.asarray(model.predict(state, targets.times[f, t]))[f]
        chunk = observations.window(low, low + step)
        if chunk.num_observations:
            state = model.update(state, chunk)
    return predicted


def test_online_steps_match_the_plain_loop_over_many_blocks(series):
    training, later = series
    rng = np.random.default_rng(1)
    begin = training.times[training.mask].max()
    # More steps than one block of cut observations, several observations and targets per step.
    step = (later.times[later.mask].max() - begin) / 150
    times = np.sort(rng.uniform(begin + 1.0, begin + 150 * step, (3, 400)), axis=1)
    observed = tj.History.from_events(times, rng.choice([-1, 1], (3, 400)),
                                      mask=rng.random((3, 400)) < 0.9)
    models = {"sliding": tj.models.sliding_average(3 * 3600.0),
              "persistence": tj.models.persistence(), "fremen": tj.models.fremen(order=2),
              "histogram": tj.models.time_histogram(86400.0, 3600.0)}
    result = tj.evaluation.predictive(models, training, later, observations=observed, step=step)
    for name, model in models.items():
        np.testing.assert_allclose(result.predictions[name],
                                   _step_by_step(model, training, later, observed, step),
                                   atol=1e-6, err_msg=name)


def test_room_prefix_matches_the_plain_loop(data):
    folder = data / "perpetua_room"
    models = {"sliding": tj.models.sliding_average(60.0), "persistence": tj.models.persistence()}
    result = tj.evaluation.published.room(folder, models, test_duration=300.0)
    training = tj.datasets.read_presence_sequence(folder / "train_3h.npz")
    shift = training.truth.times[training.truth.mask].max() + 0.5
    testing = tj.datasets.read_presence_sequence(folder / "test_3h.npz", shift=shift)
    truth = testing.truth
    grid = (np.abs(np.mod(truth.times - shift, 10.0)) < 1e-6) & (truth.times < shift + 300.0)
    targets = tj.History.from_events(np.where(grid & truth.mask, truth.times, 0.0), truth.states,
                                     mask=grid & truth.mask)
    assert targets.num_observations == 8 * 30
    for name, model in models.items():
        expected = _step_by_step(model, training.detections, targets,
                                 testing.detections.before(shift + 300.0), 10.0)
        np.testing.assert_allclose(result.predictions[name], expected, atol=1e-6, err_msg=name)


def test_each_model_at_its_own_step(series):
    training, later = series
    models = {"sliding": tj.models.sliding_average(3600.0), "histogram": tj.models.time_histogram(
        86400.0, 3600.0)}
    steps = {"sliding": 3600.0, "histogram": 86400.0}
    result = tj.evaluation.predictive(models, training, later, observations=later, step=steps)
    for name, model in models.items():
        alone = tj.evaluation.predictive({name: model}, training, later, observations=later,
                                         step=steps[name])
        np.testing.assert_array_equal(result.predictions[name], alone.predictions[name])
    assert not np.array_equal(result.predictions["sliding"], tj.evaluation.predictive(
        {"sliding": models["sliding"]}, training, later, observations=later,
        step=86400.0).predictions["sliding"])
    with pytest.raises(ValueError, match="no seconds for model 'histogram'"):
        tj.evaluation.predictive(models, training, later, observations=later,
                                 step={"sliding": 3600.0})
    with pytest.raises(ValueError, match="step names 'nope'"):
        tj.evaluation.predictive(models, training, later, observations=later,
                                 step={**steps, "nope": 1.0})
    with pytest.raises(ValueError, match=r"step\['sliding'\]"):
        tj.evaluation.predictive(models, training, later, observations=later,
                                 step={**steps, "sliding": -1.0})


def test_scores_that_are_not_probabilities_get_no_brier(series):
    training, later = series
    row = tj.evaluation.predictive([tj.models.sum()], training, later).rows[0]
    assert np.isnan(row.brier) and np.isnan(row.log_loss) and np.isfinite(row.roc_auc)


def test_bad_arguments(series):
    training, later = series
    with pytest.raises(ValueError, match="num_features"):
        tj.evaluation.predictive([tj.models.sum()], training,
                                 tj.History.from_events(later.times[:2], later.states[:2]))
    with pytest.raises(ValueError, match="step"):
        tj.evaluation.predictive([tj.models.sum()], training, later, observations=later)
    with pytest.raises(ValueError, match="two models are named"):
        tj.evaluation.predictive([tj.models.sum(), tj.models.sum()], training, later)
    with pytest.raises(TypeError, match="TemporalModel"):
        tj.evaluation.predictive({"x": "fremen"}, training, later)


def test_presence_sequences(tmp_path):
    path = tmp_path / "room.npz"
    np.savez(path, l0_obs=np.array([1.0, 0.0, 1.0]), l0_obs_t=np.array([0.0, 0.5, 1.0]),
             l0_gt_obs=np.array([1.0, 1.0]), l0_gt_t=np.array([0.0, 1.0]),
             l3_obs=np.array([0.0]), l3_obs_t=np.array([2.0]),
             l3_gt_obs=np.array([0.0, 0.0]), l3_gt_t=np.array([0.0, 1.0]))
    sequence = tj.datasets.read_presence_sequence(path, shift=100.0)
    np.testing.assert_array_equal(sequence.landmarks, [0, 3])
    np.testing.assert_array_equal(sequence.detections.times[sequence.detections.mask],
                                  [100.0, 100.5, 101.0, 102.0])
    np.testing.assert_array_equal(sequence.detections.states[0], [1, 0, 1])
    np.testing.assert_array_equal(sequence.truth.states, [[1, 1], [0, 0]])
    np.savez(path, l0_obs=np.array([2.0]), l0_obs_t=np.array([0.0]), l0_gt_obs=np.array([1.0]),
             l0_gt_t=np.array([0.0]))
    with pytest.raises(ValueError, match=r"l0_obs\[0\] = 2.0 is not 0 or 1"):
        tj.datasets.read_presence_sequence(path)
