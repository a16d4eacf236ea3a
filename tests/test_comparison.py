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
