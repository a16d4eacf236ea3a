"""The grid runner on hand-made traversals, where the right answers are known."""
import numpy as np
import pytest

from tempjax.datasets.traversals import Traversals
from tempjax.evaluation import grid
from tempjax.evaluation.grid import BASELINE, Configuration, ModelSpec

DAY = 86400


def hand_made(num_test=4, good=12, bad=20, seed=0):
    """Two local maps of `good` + `bad` features. In training the good features were matched
    correctly and the bad ones incorrectly; at every test traversal the good ones match at the true
    shift and the bad ones agree on one wrong shift (so they win an unfiltered vote)."""
    rng = np.random.default_rng(seed)
    per_map = good + bad
    num_maps, num_train = 2, 3
    feature_map = np.repeat(np.arange(num_maps, dtype=np.int32), per_map)
    is_good = np.tile(np.r_[np.ones(good, bool), np.zeros(bad, bool)], num_maps)
    steps = num_train + num_test
    expected = rng.integers(-60, 60, (num_maps, steps)).astype(np.float32)
    wrong = expected + rng.choice([-1, 1], (num_maps, steps)) * rng.integers(80, 200, (num_maps, steps))
    dx = np.where(is_good[None, :], expected.T[:, feature_map], wrong.T[:, feature_map])
    dx = (dx + rng.uniform(-3, 3, dx.shape)).astype(np.float32)
    matched = np.ones(dx.shape, bool)
    times = (np.arange(steps) + 2) * 30 * DAY
    traversals = Traversals(np.arange(2, steps + 2), times, 1, np.array([1, 2]), feature_map,
                            np.zeros((len(feature_map), 6)), dx, matched, expected)
    training = traversals.select(traversals.sessions[:num_train])
    return training.history(training.truth_labels()), traversals.select(
        traversals.sessions[num_train:]), is_good


SPECS = [ModelSpec("sum", None, {}), ModelSpec("sliding_average", 43200.0, {"tau": 43200.0})]


def test_baseline_counts_and_vote():
    history, test, is_good = hand_made()
    result = grid.run_grid(history, test, [BASELINE], SPECS)
    assert result.deviation.shape == (1, test.num_traversals * test.num_maps)
    np.testing.assert_array_equal(result.selected, 32)
    np.testing.assert_array_equal(result.n_matched, 32)
    np.testing.assert_array_equal(result.n_correct, 12)
    np.testing.assert_array_equal(result.n_incorrect, 20)
    # The wrong cluster wins: the deviation is the distance of the wrong shift from the truth.
    assert result.deviation.min() > 70
    np.testing.assert_array_equal(result.sessions, np.repeat(test.sessions, 2))
    np.testing.assert_array_equal(result.places, np.tile([1, 2], test.num_traversals))


def test_temporal_selection_recovers_the_heading():
    history, test, _ = hand_made()
    configurations = [BASELINE, Configuration("sum", None, "n_best", 12),
                      Configuration("sum", None, "n_best", 40),
                      Configuration("sliding_average", 43200.0, "quantile", 0.75)]
    result = grid.run_grid(history, test, configurations, SPECS)
    np.testing.assert_array_equal(result.selected[1], 12)
    np.testing.assert_array_equal(result.n_correct[1], 12)
    np.testing.assert_array_equal(result.n_incorrect[1], 0)
    assert result.deviation[1].max() < 3.5  # the mean of the good matches, noise of +-3 px
    np.testing.assert_array_equal(result.deviation[2], result.deviation[0])  # 40 >= map size
    # 20 of the 32 scores of a map are -1 (bad), 12 are +1: the 0.75-quantile is +1.
    np.testing.assert_array_equal(result.n_incorrect[3], 0)
    summary = grid.summarise(result)
    assert [row["vs_baseline"] for row in summary.rows] == ["", "better", "", "better"]
    assert summary.rows[0]["model"] == "static" and summary.rows[0]["strategy"] == "all"
    np.testing.assert_array_equal(summary.domination.n_d, [0, 2, 0, 2])
    np.testing.assert_array_equal(summary.domination.n_s, [2, 0, 2, 0])
    assert summary.rows[1]["r_ca"] == 1.0 and summary.rows[0]["r_ca"] == pytest.approx(12 / 32)
    assert summary.rows[1]["share_under_35"] == 1.0 and summary.rows[0]["share_under_35"] == 0.0


def test_monte_carlo_selection_does_not_depend_on_the_grid():
    history, test, _ = hand_made()
    chosen = Configuration("sum", None, "monte_carlo", 10)
    alone = grid.selections(history, test, [chosen], SPECS, seed=3, show_progress=False)
    among = grid.selections(history, test, [BASELINE, Configuration("sum", None, "n_best", 5),
                                            chosen], SPECS, seed=3, show_progress=False)
    np.testing.assert_array_equal(alone[0], among[2])
    other = grid.selections(history, test, [chosen], SPECS, seed=4, show_progress=False)
    assert not np.array_equal(alone, other)
    assert (alone.reshape(test.num_traversals, 2, -1).sum(axis=2) == 10).all()


def test_thesis_grid_layout():
    specs = grid.thesis_models(spacing=30 * DAY)
    names = [(spec.name, spec.parameter) for spec in specs]
    assert ("weighted_sum", 2.0) in names and ("sliding_average", 43200.0) in names
    assert ("fremen", 2.0) in names
    fremen = dict((spec.name, spec) for spec in specs)["fremen"]
    np.testing.assert_array_equal(fremen.params["periods"], [360 * DAY // k for k in range(1, 7)])
    configurations = grid.thesis_grid(specs)
    assert configurations[0] == BASELINE
    assert len(configurations) == 1 + 9 * len(specs)
    assert Configuration("sum", None, "n_best", 500) in configurations
    assert Configuration("sum", None, "quantile", 0.75) in configurations
    assert configurations[1].label == "sum n_best(250)"
    assert Configuration("sliding_average", 43200.0, "all", None).label == \
        "sliding_average(43200) all"
    for spec in specs:
        spec.build()  # every model of the grid exists in the registry


def test_bad_configurations():
    history, test, _ = hand_made()
    with pytest.raises(ValueError, match=r"no model 'fremen' with parameter 3"):
        grid.run_grid(history, test, [Configuration("fremen", 3.0, "all", None)], SPECS)
    with pytest.raises(ValueError, match="no ground truth"):
        grid.run_grid(history, test._replace(expected=None), [BASELINE], SPECS)
    with pytest.raises(ValueError, match="strategy must be one of"):
        grid.thesis_grid(SPECS, (("best", (3,)),))
