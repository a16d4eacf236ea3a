"""Perpetua's metrics by hand, and the comparisons on the door and the room."""
import numpy as np
import pytest

import tempjax as tj


def test_classification_against_a_hand_computation():
    probabilities = np.array([[0.9, 0.2, 0.6, 0.5], [0.1, 0.8, 0.7, 0.3]])
    outcomes = np.array([[1, 0, 0, 1], [0, 1, 1, 1]])
    mask = np.array([[True, True, True, True], [True, True, False, True]])
    # Selected decisions (p > 0.5): 1 0 1 0 | 0 1 . 0; outcomes 1 0 0 1 | 0 1 . 1.
    # TP = 2 (0.9, 0.8), FP = 1 (0.6), FN = 2 (0.5, 0.3), TN = 2 (0.2, 0.1).
    scores = tj.evaluation.classification(probabilities, outcomes, mask)
    assert scores.accuracy == pytest.approx(4 / 7)
    assert scores.precision == pytest.approx(2 / 3)
    assert scores.recall == pytest.approx(2 / 4)
    assert scores.f1 == pytest.approx(2 * (2 / 3) * (1 / 2) / (2 / 3 + 1 / 2))
    nothing_positive = tj.evaluation.classification([0.1, 0.2], [1, 0])
    assert (nothing_positive.precision, nothing_positive.recall, nothing_positive.f1) == (0, 0, 0)
    assert np.isnan(tj.evaluation.classification([0.3], [1], [False]).accuracy)
    with pytest.raises(ValueError, match=r"probabilities\[1\]"):
        tj.evaluation.classification([0.3, 1.2], [1, 0])
    # Log loss clips at 1e-7: a certain miss costs -log(1e-7).
    assert tj.evaluation.log_loss([0.0], [1]) == pytest.approx(-np.log(1e-7))


def test_rows_carry_the_classification_of_their_predictions():
    rng = np.random.default_rng(0)
    times = np.sort(rng.uniform(0, 10 * 86400, (3, 60)), axis=1)
    states = rng.choice([0, 1], (3, 60))
    training = tj.History.from_events(times[:, :40], states[:, :40])
    later = tj.History.from_events(times[:, 40:], states[:, 40:])
    result = tj.evaluation.predictive({"histogram": tj.models.time_histogram(86400.0, 3600.0)},
                                      training, later)
    row = result.rows[0]
    expected = tj.evaluation.classification(result.predictions["histogram"], later.states == 1,
                                            later.mask)
    assert (row.accuracy, row.precision, row.recall, row.f1) == tuple(expected)
    assert "| accuracy |" in result.table()
    assert result.best("f1") == "histogram"


def test_registered_models_follow_the_registry():
    models = tj.evaluation.published.registered_models({"fremen": {"order": 3}})
    assert list(models) == tj.models.registry.names()
    assert models["fremen"].params["order"] == 3
    with pytest.raises(ValueError, match="unknown model 'nope'"):
        tj.evaluation.published.registered_models({"nope": {}})


def test_door_reproduces_fremens_published_mse(data):
    orders = {f"FreMEn order {order}": order for order in (0, 2)}
    models = {name: tj.models.fremen(order=order) for name, order in orders.items()}
    result = tj.evaluation.published.door(data / "greg_door", models)
    for row in result.rows:
        published = tj.evaluation.published.FREMEN_DOOR_MSE[orders[row.model]]
        assert row.brier == pytest.approx(published, abs=5e-4)


def test_room_scores_the_original_perpetua_on_the_same_targets(data, reference):
    path = reference / "perpetua_reference.npz"
    result = tj.evaluation.published.room(data / "perpetua_room",
                                          {"mean": tj.models.fremen(order=0)}, reference=path,
                                          test_duration=600.0)
    original = result.rows[-1]
    assert [row.model for row in result.rows] == ["mean", "Perpetua (original)"]
    with np.load(path) as stored:
        within = stored["room_grid_t"] < 600.0
        best = stored["room_test_grid_best"][:, within]
        truth = stored["room_test_gt_on_grid"][:, within] == 1
    assert original.targets == truth.size
    decided = best > 0.5
    assert original.accuracy == pytest.approx(np.mean(decided == truth))
    assert original.precision == pytest.approx((decided & truth).sum() / decided.sum())
    assert original.recall == pytest.approx((decided & truth).sum() / truth.sum())
    assert original.brier == pytest.approx(np.mean((best - truth) ** 2), abs=1e-6)
    clipped = np.clip(best, 1e-7, 1 - 1e-7)
    assert original.log_loss == pytest.approx(
        -np.mean(np.where(truth, np.log(clipped), np.log1p(-clipped))), abs=1e-6)


def test_room_steps_per_model(data):
    folder = data / "perpetua_room"
    models = {"fast": tj.models.sliding_average(60.0), "slow": tj.models.sliding_average(60.0)}
    result = tj.evaluation.published.room(folder, models, test_duration=300.0,
                                          steps={"slow": 100.0})
    alone = tj.evaluation.published.room(folder, {"slow": models["slow"]}, step=100.0,
                                         test_duration=300.0)
    np.testing.assert_array_equal(result.predictions["slow"], alone.predictions["slow"])
    assert not np.array_equal(result.predictions["fast"], result.predictions["slow"])
    with pytest.raises(ValueError, match="steps names 'nope'"):
        tj.evaluation.published.room(folder, models, test_duration=60.0, steps={"nope": 60.0})


def test_bad_arguments(tmp_path):
    with pytest.raises(ValueError, match="weeks"):
        tj.evaluation.published.door(tmp_path, weeks=(5,))
    with pytest.raises(ValueError, match="thin"):
        tj.evaluation.published.door(tmp_path, thin=0)
    with pytest.raises(ValueError, match="training_data.txt"):
        tj.evaluation.published.door(tmp_path)
