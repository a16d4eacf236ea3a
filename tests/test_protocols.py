"""The evaluation protocols: their folds and case counts, no training on sessions after the test
session, the stacked fit equal to one fit per fold, and the protocols end to end on images."""
import numpy as np
import pytest

from imaging import grief_folder
from tempjax.datasets.grief import load_grief
from tempjax.datasets.traversals import Traversals
from tempjax.evaluation import grid, protocols, seasonal
from tempjax.vision import FeatureSettings

DAY = 86400
SPECS = [grid.ModelSpec("sum", None, {}),
         grid.ModelSpec("sliding_average", 43200.0, {"tau": 43200.0})]
STRATEGIES = (("n_best", (10,)), ("quantile", (0.5,)), ("monte_carlo", (10,)))


def traversals(num_sessions=6, per_map=30, seed=0):
    """Two local maps; at every traversal a random half of the features match at the true shift
    and the others at random shifts."""
    rng = np.random.default_rng(seed)
    feature_map = np.repeat(np.arange(2, dtype=np.int32), per_map)
    expected = rng.integers(-60, 60, (2, num_sessions)).astype(np.float32)
    good = rng.random((num_sessions, len(feature_map))) < 0.5
    dx = np.where(good, expected.T[:, feature_map],
                  rng.uniform(-200, 200, good.shape)).astype(np.float32)
    matched = rng.random(good.shape) < 0.8
    keypoints = np.zeros((len(feature_map), 6))
    keypoints[:, 4] = rng.random(len(feature_map))
    sessions = np.arange(2, num_sessions + 2)
    return Traversals(sessions, sessions * 30 * DAY, 1, np.array([1, 2]), feature_map, keypoints,
                      dx, matched, expected)


def test_folds_of_each_protocol():
    seen = traversals()
    loo = protocols.folds(seen, "leave-one-out")
    assert [fold.test.tolist() for fold in loo] == [[3], [4], [5], [6], [7]]
    assert [fold.train.tolist() for fold in loo][:2] == [[2], [2, 3]]
    for fold in loo:
        assert fold.train.max() < fold.test.min() and fold.map_session == 1
    split = seasonal.split_sessions(seen)
    for protocol in ("map-session", "all-pairs"):
        (fold,) = protocols.folds(seen, protocol, split)
        assert fold.train.tolist() == [2, 3, 4] and fold.test.tolist() == [5, 6, 7]
    with pytest.raises(ValueError, match="protocol must be one of"):
        protocols.folds(seen, "k-fold")


def test_leave_one_out_case_count_and_stacked_fit_equals_one_fit_per_fold():
    seen = traversals(num_sessions=4)
    configurations = grid.thesis_grid(SPECS, STRATEGIES)
    states = seen.truth_labels()
    fold_list = protocols.folds(seen, "leave-one-out")
    result = protocols.run_folds(seen, fold_list, states, configurations, SPECS,
                                 pad_features=7, show_progress=False)
    # 3 tested traversals x 2 local maps; cases fold-major.
    assert result.deviation.shape == (len(configurations), 6)
    np.testing.assert_array_equal(result.sessions, np.repeat([3, 4, 5], 2))
    np.testing.assert_array_equal(result.map_sessions, np.ones(6))
    # Monte-Carlo draws depend on a case's row in the call, so only the others compare.
    same = [i for i, c in enumerate(configurations) if c.strategy != "monte_carlo"]
    for k, fold in enumerate(fold_list):
        part = seen.select(fold.train)
        alone = grid.run_grid(part.history(part.truth_labels()), seen.select(fold.test),
                              configurations, SPECS, show_progress=False)
        for field in ("selected", "n_matched", "n_correct", "shift", "deviation"):
            np.testing.assert_allclose(getattr(result, field)[same, 2 * k:2 * k + 2],
                                       getattr(alone, field)[same], atol=1e-4, err_msg=field)


def test_no_training_on_sessions_after_the_test_session():
    """Whatever happened at later sessions, an earlier test case's result is the same."""
    seen = traversals()
    configurations = grid.thesis_grid(SPECS, STRATEGIES)
    fold_list = protocols.folds(seen, "leave-one-out")

    def run(data):
        return protocols.run_folds(data, fold_list, data.truth_labels(), configurations, SPECS,
                                   show_progress=False)

    before = run(seen)
    changed = seen._replace(matched=seen.matched.copy(), dx=seen.dx.copy())
    changed.matched[4:] = ~changed.matched[4:]          # sessions 6 and 7 rewritten
    changed.dx[4:] = -changed.dx[4:]
    after = run(changed)
    earlier = before.sessions <= 5                       # tested with sessions 2 .. 4 at most
    assert earlier.sum() == 6
    for field in ("selected", "n_matched", "shift", "deviation"):
        np.testing.assert_array_equal(getattr(after, field)[:, earlier],
                                      getattr(before, field)[:, earlier])
    assert not np.array_equal(after.deviation[:, ~earlier], before.deviation[:, ~earlier])


def test_leave_one_out_end_to_end(tmp_path):
    root = tmp_path / "seasons"
    grief_folder(root, num_places=2, num_sessions=4, height=120, width=240,
                 shifts=np.array([[0, 10, -15, 22], [0, -12, 18, 25]]), seed=3)
    dataset = load_grief(root)
    experiment = seasonal.seasonal_evaluation(
        dataset, settings=FeatureSettings(num_features=150), cache=root / "cache",
        model_specs=SPECS[:1], strategy_grid=(("n_best", (50,)),), show_progress=False,
        protocol="leave-one-out")
    # 4 maps x 2 traversals with an earlier one x 2 places.
    assert experiment.result.deviation.shape == (2, 16)
    assert len(experiment.folds) == 8
    for fold in experiment.folds:
        assert fold.train.max() < fold.test.min() and fold.map_session not in fold.train
    np.testing.assert_array_equal(np.unique(experiment.result.map_sessions), [1, 2, 3, 4])
    row = experiment.summary.rows[1]
    assert np.isnan(row["p_deviation"]) or row["p_deviation_holm"] >= row["p_deviation"]
    with pytest.raises(ValueError, match="takes every session in turn as the map"):
        seasonal.seasonal_evaluation(dataset, map_session=2, protocol="leave-one-out")
