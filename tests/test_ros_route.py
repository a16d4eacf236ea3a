"""The live node's work without ROS: its parameters, its history file and the route model."""
from __future__ import annotations

import numpy as np
import pytest

import tempjax as tj
from tempjax.datasets.local_maps import write_local_map
from tempjax.ros.history_file import HistoryFile, feature_key
from tempjax.ros.parameters import configuration
from tempjax.ros.temporal_route import TemporalRoute
from tempjax.vision import ImageFeatures


def test_stroll_bearnav_names_map_onto_tempjax_models_and_strategies():
    chosen = configuration({"stc_model_type": "Fremen", "stc_model_param": 2,
                            "stc_strategy_type": "Quantile", "stc_strategy_param": 0.25})
    assert chosen.model.name == "fremen" and chosen.model.params["order"] == 2
    assert chosen.strategy.kind == "quantile"
    assert float(chosen.strategy.parameter) == pytest.approx(0.25)
    chosen = configuration({"stc_model_type": "W_Sum", "stc_model_param": 3.0,
                            "stc_strategy_type": "Monte_Carlo", "stc_strategy_param": 250})
    assert chosen.model.name == "weighted_sum" and chosen.model.params["w"] == 3.0
    assert chosen.strategy.kind == "monte_carlo"
    assert configuration({}).model.name == "sum"  # stroll_bearnav's defaults: Sum, Best 100
    assert configuration({}).strategy.label == "n_best(n=100)"


def test_tempjax_names_take_precedence_and_read_options_as_the_command_line_does():
    chosen = configuration({"stc_model_type": "Sum", "model": "sliding_average",
                            "model_params": {"tau": "3600"}, "strategy": "n_best:7"})
    assert chosen.model.name == "sliding_average" and chosen.model.params["tau"] == 3600.0
    assert chosen.strategy.label == "n_best(n=7)"


@pytest.mark.parametrize("params, named", [
    ({"stc_model_type": "Histogramm"}, "stc_model_type"),
    ({"stc_model_type": "Fremen", "stc_model_param": 1.5}, "stc_model_param"),
    ({"stc_model_type": "Mov_Avg", "stc_model_param": -1}, "stc_model_param"),
    ({"stc_strategy_type": "First"}, "stc_strategy_type"),
    ({"stc_strategy_param": 2.5}, "stc_strategy_param"),
    ({"stc_strategy_param": "many"}, "stc_strategy_param"),
    ({"model": "nonesuch"}, "model"),
    ({"model": "sum", "model_params": {"order": 2}}, "model_params"),
    ({"strategy": "best:3"}, "strategy"),
])
def test_unusable_parameters_are_refused_by_name(params, named):
    with pytest.raises(ValueError, match=named):
        configuration(params)


def test_history_file_appends_exactly_what_write_history_writes(tmp_path):
    path = tmp_path / "history.txt"
    start = tj.History.from_events([[10.0, 20.0], [10.0, 0.0]], [[1, -1], [0, 0]],
                                   mask=[[True, True], [True, False]],
                                   keypoints=[[1.5, 2, 3, 4, 5, 0], [6, 7, 8, 9, 10, 1]],
                                   ids=["0_/maps/a_0.000.yaml", "1_/maps/a_0.000.yaml"])
    tj.write_history(start, path)
    store = HistoryFile(path)
    # The same route under another folder finds its lines; a new feature gets a new line.
    rows = store.rows(["1_/elsewhere/a_0.000.yaml", "0_/elsewhere/a_0.000.yaml",
                       "2_/elsewhere/a_0.000.yaml"], np.zeros((3, 6)))
    assert rows.tolist() == [1, 0, 2]
    store.append(rows, 30, [1, -1, 1])
    expected = tj.History.from_events(
        [[10.0, 20, 30], [10, 30, 0], [30, 0, 0]], [[1, -1, -1], [0, 1, 0], [1, 0, 0]],
        mask=[[1, 1, 1], [1, 1, 0], [1, 0, 0]],
        keypoints=[[1.5, 2, 3, 4, 5, 0], [6, 7, 8, 9, 10, 1], [0, 0, 0, 0, 0, 0]],
        ids=["0_/maps/a_0.000.yaml", "1_/maps/a_0.000.yaml", "2_/elsewhere/a_0.000.yaml"])
    tj.write_history(expected, tmp_path / "expected.txt")
    assert path.read_text() == (tmp_path / "expected.txt").read_text()
    # A write cut short leaves its temporary file beside the history, never a half history.
    (tmp_path / ".history.txt.writing").write_text("0_/maps/a_0.000.yaml 1 2")
    assert HistoryFile(path).num_observations == 3 + 3
    assert feature_key("12_/x/y/a_1.500.yaml") == (12, "a_1.500.yaml")
    assert feature_key("not-an-id") is None


def _route(folder, num_maps=3, per_map=40, seed=0):
    generator = np.random.default_rng(seed)
    for m in range(num_maps):
        keypoints = np.column_stack([generator.uniform(0, 1000, (per_map, 2)),
                                     np.full((per_map, 1), 31.0),
                                     generator.uniform(0, 360, (per_map, 1)),
                                     generator.uniform(0, 1, (per_map, 1)),
                                     np.zeros((per_map, 1))])
        descriptors = generator.integers(0, 256, (per_map, 32), dtype=np.uint8)
        write_local_map(folder / f"park_{float(m):.3f}.yaml", ImageFeatures(keypoints,
                                                                           descriptors))


def test_route_learns_online_as_a_fit_on_its_history_file_and_resumes(tmp_path):
    _route(tmp_path)
    history = tmp_path / "history.txt"
    chosen = configuration({"stc_model_type": "Mov_Avg", "stc_model_param": 86400,
                            "stc_strategy_type": "Best", "stc_strategy_param": 10})
    route = TemporalRoute(tmp_path, "park", history, chosen)
    assert route.num_maps == 3 and route.map_at(1.4) == 1 and route.map_at(7) == 2
    generator = np.random.default_rng(1)
    for step in range(4):
        selection = route.select(1, 1000.0 * step)
        assert len(selection.features) == 10
        route.observe(1, selection.features, generator.integers(-1, 2, 10), 1000 * step)
    assert tj.read_history(history).num_observations == 40
    resumed = TemporalRoute(tmp_path, "park", history, chosen)
    batch = tj.fit(chosen.model, tj.read_history(history))
    ids = [str(i) for i in tj.read_history(history).ids]
    scores = np.asarray(chosen.model.predict(batch, 5000.0))
    for m in range(3):
        online = route.scores(m, 5000.0)
        np.testing.assert_allclose(resumed.scores(m, 5000.0), online, atol=1e-5)
        for index in range(len(online)):
            name = f"{index}_{route.paths[m]}"
            if name in ids:
                assert online[index] == pytest.approx(scores[ids.index(name)], abs=1e-5)
    with pytest.raises(ValueError, match="not a feature of map 1"):
        route.observe(1, [40], [1], 6000)
    with pytest.raises(ValueError, match="no local maps"):
        TemporalRoute(tmp_path, "other", history, chosen)
