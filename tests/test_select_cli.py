"""`tempjax select`: the written selection is the strategy applied to the model's scores."""
import json
import re

import jax
import numpy as np
import pytest

import tempjax as tj
from tempjax.cli import main


@pytest.fixture(scope="module")
def history_file(tmp_path_factory):
    route = tj.datasets.simulate_route(num_maps=4, features_per_map=15, days=3, seed=5)
    path = tmp_path_factory.mktemp("select") / "route.npz"
    route.history.save(path)
    return path, route.history


@pytest.mark.parametrize("spec", ["n_best:4", "quantile:0.5", "monte_carlo:3", "all"])
def test_selection_is_the_strategy_on_the_scores(history_file, tmp_path, spec):
    path, history = history_file
    out = tmp_path / "selected.npz"
    at = "2024-04-04T09:30"
    assert main(["select", str(path), "--model", "sliding_average", "--tau", "3600",
                 "--strategy", spec, "--at", at, "--seed", "2", "--out", str(out)]) == 0
    model = tj.models.sliding_average(tau=3600.0)
    scores = np.asarray(model.predict(tj.fit(model, history), tj._time.parse_time(at)))
    expected = tj.strategies.parse(spec).select(scores, history.feature_map, history.num_maps,
                                                jax.random.key(2))
    with np.load(out) as written:
        np.testing.assert_array_equal(written["selected"], np.asarray(expected))
        np.testing.assert_allclose(written["scores"], scores)
        np.testing.assert_array_equal(written["feature_map"], history.feature_map)
        np.testing.assert_array_equal(written["ids"], history.ids)
        assert str(written["strategy"]) == tj.strategies.parse(spec).label
        assert json.loads(str(written["params"])) == {"tau": 3600.0}


@pytest.mark.parametrize("arguments, message", [
    (["--strategy", "best:3"], "must be one of"),
    (["--strategy", "quantile:1.5"], r"in \[0, 1\]"),
    (["--strategy", "n_best:3", "--out", "x.csv"], "must end in .npz"),
    (["--strategy", "n_best:3", "--order", "2", "--model", "sum"], "not a parameter"),
])
def test_bad_arguments_are_clean_errors(history_file, tmp_path, capsys, arguments, message):
    path, _ = history_file
    command = ["select", str(path), "--at", "0", "--out", str(tmp_path / "s.npz"), *arguments]
    if "--model" not in arguments:
        command += ["--model", "sum"]
    assert main(command) == 2
    assert re.search(message, capsys.readouterr().err)
    assert not (tmp_path / "s.npz").exists()


def test_quantile_with_ties_broken_keeps_exactly_its_share(history_file, tmp_path, capsys):
    path, history = history_file
    out = tmp_path / "selected.npz"
    assert main(["select", str(path), "--model", "sum", "--strategy", "quantile:0.75",
                 "--ties", "break", "--at", "2024-04-04T09:30", "--out", str(out)]) == 0
    model = tj.models.sum()
    scores = np.asarray(model.predict(tj.fit(model, history), tj._time.parse_time(
        "2024-04-04T09:30")))
    response = None if history.keypoints is None else history.keypoints[:, 4]
    expected = tj.strategies.quantile(scores, 0.75, history.feature_map, history.num_maps,
                                      ties="break", response=response)
    with np.load(out) as written:
        np.testing.assert_array_equal(written["selected"], np.asarray(expected))
        assert np.bincount(history.feature_map[written["selected"]]).tolist() == [4] * 4
        assert str(written["strategy"]) == "quantile(p=0.75, ties=break)"
    assert main(["select", str(path), "--model", "sum", "--strategy", "n_best:3", "--ties",
                 "break", "--at", "2024-04-04T09:30", "--out", str(out)]) == 2
    assert "--ties is an option of the quantile strategy" in capsys.readouterr().err
