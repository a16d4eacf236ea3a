import numpy as np
import pytest

from imaging import grief_folder
from tempjax.datasets.grief import DAY, load_grief
from tempjax.datasets.traversals import match_traversals
from tempjax.vision import FeatureSettings


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    root = tmp_path_factory.mktemp("grief")
    shifts = np.array([[0, 12, -20, 25], [0, -8, 15, 30]])
    grief_folder(root, num_places=2, num_sessions=4, shifts=shifts)
    dataset = load_grief(root)
    traversals = match_traversals(dataset, map_session=2, settings=FeatureSettings(num_features=300),
                                  cache=root / "cache", show_progress=False)
    return dataset, traversals, shifts


def test_every_other_session_is_a_traversal(recorded):
    dataset, traversals, shifts = recorded
    np.testing.assert_array_equal(traversals.sessions, [1, 3, 4])
    np.testing.assert_array_equal(traversals.times, [30 * DAY, 90 * DAY, 120 * DAY])
    assert traversals.map_session == 2
    sizes = traversals.map_sizes
    assert len(sizes) == 2 and sizes.min() > 100
    np.testing.assert_array_equal(traversals.feature_map, np.repeat([0, 1], sizes))
    assert traversals.dx.shape == traversals.matched.shape == (3, sizes.sum())
    # The dx of a correct match is minus the offset of the view relative to the map.
    np.testing.assert_array_equal(traversals.expected,
                                  -(shifts[:, [0, 2, 3]] - shifts[:, [1]]))


def test_matches_agree_with_the_ground_truth(recorded):
    _, traversals, _ = recorded
    expected = traversals.expected[traversals.feature_map].T
    close = np.abs(traversals.dx - expected) < 3
    assert (close & traversals.matched).sum(axis=1).min() > 50
    assert (close[traversals.matched]).mean() > 0.9


def test_truth_labels(recorded):
    _, traversals, _ = recorded
    states = traversals.truth_labels(tolerance=30)
    assert states.shape == (traversals.num_features, 3) and states.dtype == np.int8
    expected = traversals.expected[traversals.feature_map]  # [F, T]
    matched, dx = traversals.matched.T, traversals.dx.T
    np.testing.assert_array_equal(states == 0, ~matched)
    np.testing.assert_array_equal(states == 1, matched & (np.abs(dx - expected) < 30))
    np.testing.assert_array_equal(states == -1, matched & (np.abs(dx - expected) >= 30))
    strict = traversals.truth_labels(tolerance=0.5)
    assert (strict == 1).sum() < (states == 1).sum()
    assert ((strict != 0) == (states != 0)).all()


def test_history_in_the_map_layout(recorded):
    _, traversals, _ = recorded
    states = traversals.truth_labels()
    history = traversals.history(states)
    assert history.layout == "maps" and history.num_maps == 2 and history.num_steps == 3
    np.testing.assert_array_equal(history.states, states)
    np.testing.assert_array_equal(history.visit_times, np.tile(traversals.times, (2, 1)))
    np.testing.assert_array_equal(history.keypoints, traversals.keypoints)
    assert history.ids[0] == "02:01:0" and history.ids[-1] == f"02:02:{traversals.map_sizes[1] - 1}"
    training = history.before(100 * DAY)
    assert training.num_steps == 2
    with pytest.raises(ValueError, match=r"states must have shape"):
        traversals.history(states[:, :2])


def test_vote_labels(recorded):
    _, traversals, _ = recorded
    states = traversals.vote_labels()
    assert states.shape == (traversals.num_features, 3)
    np.testing.assert_array_equal(states == 0, ~traversals.matched.T)
    # The synthetic views are mostly correct matches, so the vote finds the true shift and its
    # inliers are the ground truth's correct matches.
    truth = traversals.truth_labels()
    assert np.mean(states[truth != 0] == truth[truth != 0]) > 0.97
    # Inliers of one map agree with each other within twice the vote's tolerance.
    for map_index in range(traversals.num_maps):
        chosen = traversals.feature_map == map_index
        for step in range(3):
            inliers = traversals.dx[step, chosen][states[chosen, step] == 1]
            assert np.ptp(inliers) < 60


def test_select_sessions(recorded):
    _, traversals, _ = recorded
    later = traversals.select([3, 4])
    np.testing.assert_array_equal(later.sessions, [3, 4])
    np.testing.assert_array_equal(later.dx, traversals.dx[1:])
    np.testing.assert_array_equal(later.expected, traversals.expected[:, 1:])
    with pytest.raises(ValueError, match="session 2 is not a traversal"):
        traversals.select([2])


def test_unknown_map_session(recorded):
    dataset, _, _ = recorded
    with pytest.raises(ValueError, match="session 9 is not in"):
        match_traversals(dataset, map_session=9, show_progress=False)


def test_no_ground_truth_has_no_truth_labels(tmp_path):
    grief_folder(tmp_path, num_places=1, num_sessions=2, height=60, width=120)
    (tmp_path / "ground_truth" / "angles.txt").unlink()
    traversals = match_traversals(load_grief(tmp_path), settings=FeatureSettings(num_features=50),
                                  cache=False, show_progress=False)
    assert traversals.expected is None
    with pytest.raises(ValueError, match="no ground truth"):
        traversals.truth_labels()
