import numpy as np
import pytest

import tempjax as tj
from helpers import random_map_history, random_maps


def test_map_layout_views():
    visit_times, states, feature_map, visit_mask = random_maps(0, num_features=10, num_maps=3)
    history = tj.History.from_maps(visit_times, states, feature_map, visit_mask)
    assert history.layout == "maps"
    assert (history.num_features, history.num_steps, history.num_maps) == (10, 9, 3)
    np.testing.assert_array_equal(history.mask, visit_mask[feature_map])
    np.testing.assert_array_equal(history.states, np.where(visit_mask[feature_map], states, 0))
    np.testing.assert_allclose(history.visit_times[visit_mask], visit_times[visit_mask])
    np.testing.assert_allclose(history.times[history.mask],
                               visit_times[feature_map][history.mask])
    assert history.num_observations == visit_mask[feature_map].sum()
    assert history.origin == int(np.floor(visit_times[visit_mask].min()))


def test_event_layout_views():
    times = np.array([[5.5, 7.0], [1.0, 2.0]])
    history = tj.History.from_events(times, [[1, -1], [0, 1]], mask=[[1, 1], [1, 0]])
    assert history.layout == "events" and history.num_maps is None
    assert history.origin == 1
    np.testing.assert_array_equal(history.mask, [[True, True], [True, False]])
    np.testing.assert_array_equal(history.states, [[1, -1], [0, 0]])
    assert history.times[0, 0] == 5.5


def test_epoch_times_keep_full_precision():
    times = np.array([[1_700_000_000.25, 1_700_086_400.75]])
    history = tj.History.from_events(times, [[1, 1]])
    assert history.origin == 1_700_000_000
    np.testing.assert_array_equal(history.times, times)
    integer = tj.History.from_events(np.array([[1_700_000_001, 1_715_000_001]], np.int64), [[1, 1]])
    np.testing.assert_array_equal(integer.times, [[1_700_000_001, 1_715_000_001]])


@pytest.mark.parametrize("change, message", [
    (dict(visit_times=np.array([[0.0, np.nan]])), r"visit_times\[0, 1\] = nan is not finite"),
    (dict(visit_times=np.array([[0.0, np.inf]])), r"visit_times\[0, 1\] = inf is not finite"),
    (dict(states=np.array([[1, 2], [0, 0]])), r"states\[0, 1\] = 2 is not in \{-1, 0, 1\}"),
    (dict(states=np.array([[1, 0.5], [0, 0]])), r"states\[0, 1\] = 0.5 is not in"),
    (dict(states=np.zeros((2, 3))), r"states.shape\[1\] is 3 but visit_times.shape\[1\] is 2"),
    (dict(feature_map=np.array([0, -1])), r"feature_map\[1\] = -1 is outside \[0, 1\)"),
    (dict(feature_map=np.array([0, 1])), r"feature_map\[1\] = 1 is outside \[0, 1\)"),
    (dict(feature_map=np.array([0])), r"len\(feature_map\) is 1 but states.shape\[0\] is 2"),
    (dict(visit_mask=np.ones((2, 2), bool)), r"visit_mask must have shape \(1, 2\)"),
    (dict(origin=0.5), "origin must be an integer"),
])
def test_from_maps_rejects_bad_input(change, message):
    arguments = dict(visit_times=np.array([[0.0, 10.0]]), states=np.array([[1, 0], [0, -1]]),
                     feature_map=np.array([0, 0]))
    arguments.update(change)
    with pytest.raises(ValueError, match=message):
        tj.History.from_maps(**arguments)


def test_masked_visits_may_have_no_time():
    history = tj.History.from_maps(np.array([[0.0, np.nan]]), [[1, 1]], [0],
                                   visit_mask=[[True, False]])
    np.testing.assert_array_equal(history.mask, [[True, False]])


def test_from_events_rejects_bad_input():
    with pytest.raises(ValueError, match=r"times\[1, 0\] = nan"):
        tj.History.from_events([[0.0], [np.nan]], [[1], [1]])
    with pytest.raises(ValueError, match=r"states has shape \(1, 2\) but times has \(2, 1\)"):
        tj.History.from_events([[0.0], [1.0]], [[1, 1]])
    with pytest.raises(ValueError, match=r"mask\[0, 0\] = 3 is not a boolean"):
        tj.History.from_events([[0.0]], [[1]], mask=[[3]])
    with pytest.raises(TypeError, match="times must be numeric"):
        tj.History.from_events([["a"]], [[1]])
    with pytest.raises(ValueError, match="keypoints must have shape"):
        tj.History.from_events([[0.0]], [[1]], keypoints=np.zeros((1, 3)))


def test_window_splits_by_time():
    history = random_map_history(1, num_steps=12)
    split = float(np.median(history.times[history.mask]))
    train, test = history.before(split), history.after(split)
    assert (train.times[train.mask] < split).all()
    assert (test.times[test.mask] >= split).all()
    assert train.num_observations + test.num_observations == history.num_observations
    assert train.origin == history.origin
    window = history.window(start=split, stop=split + 86400)
    assert ((window.times[window.mask] >= split) & (window.times[window.mask] < split + 86400)).all()


def test_append_visit_and_step():
    history = random_map_history(2, num_features=8, num_maps=2, num_steps=3)
    times = history.visit_times[:, -1] + 3600
    grown = history.append_visit(times, np.ones(8), visited=[True, False])
    assert grown.num_steps == 4
    np.testing.assert_array_equal(grown.visit_mask[:, -1], [True, False])
    np.testing.assert_array_equal(grown.states[:, -1], np.where(history.feature_map == 0, 1, 0))
    last = grown.step(3)
    assert last.num_steps == 1 and last.origin == history.origin
    with pytest.raises(ValueError, match="len\\(times\\) is 3"):
        history.append_visit(np.zeros(3), np.ones(8))
    with pytest.raises(ValueError, match="states\\[0\\] = 5"):
        history.append_visit(times, np.full(8, 5))


def test_save_load_round_trip(tmp_path):
    history = random_map_history(3)
    history = tj.History.from_maps(history.visit_times, history.states, history.feature_map,
                                   history.visit_mask, keypoints=np.random.rand(40, 6),
                                   ids=[f"f{i}" for i in range(40)])
    history.save(tmp_path / "h.npz")
    loaded = tj.History.load(tmp_path / "h.npz")
    assert loaded == history
    assert list(loaded.ids) == list(history.ids)
    events = tj.History.from_events(history.times, history.states, history.mask)
    events.save(tmp_path / "e.npz")
    assert tj.History.load(tmp_path / "e.npz") == events
    (tmp_path / "bad.npz").write_text("not a history")
    with pytest.raises(ValueError, match="not a tempjax history file"):
        tj.History.load(tmp_path / "bad.npz")


def test_padded_observations_keep_the_data():
    history = random_map_history(4, num_features=40, num_maps=6, num_steps=9)
    obs = history.observations(pad=True)
    assert obs.states.shape == (64, 16) and obs.times.shape == (8, 16)
    np.testing.assert_array_equal(obs.states[:40, :9], history.states)
    assert not obs.mask[:, 9:].any() and not obs.mask[6:].any()
    assert not obs.states[40:].any()
