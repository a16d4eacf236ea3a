"""The seasonal experiment end to end on small synthetic GRIEF folders, the report files and the
`tempjax evaluate` command (bad input included)."""
import csv

import numpy as np
import pytest

from imaging import grief_folder
from tempjax.cli import main
from tempjax.datasets.grief import load_grief
from tempjax.datasets.traversals import match_traversals
from tempjax.evaluation import grid, report, seasonal
from tempjax.vision import FeatureSettings

SETTINGS = FeatureSettings(num_features=300)
SMALL_GRID = (("n_best", (100,)), ("quantile", (0.5,)), ("monte_carlo", (100,)))


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    root = tmp_path_factory.mktemp("seasons")
    shifts = np.array([[0, 10, -15, 22, 5, -30], [0, -12, 18, 25, -8, 14]])
    grief_folder(root, num_places=2, num_sessions=6, shifts=shifts, seed=3)
    return root


@pytest.fixture(scope="module")
def experiment(folder):
    specs = [grid.ModelSpec("sum", None, {}),
             grid.ModelSpec("sliding_average", 43200.0, {"tau": 43200.0})]
    return seasonal.seasonal_evaluation(load_grief(folder), settings=SETTINGS,
                                        cache=folder / "cache", model_specs=specs,
                                        strategy_grid=SMALL_GRID, show_progress=False)


def test_parse_sessions():
    assert seasonal.parse_sessions("2-5") == [2, 3, 4, 5]
    assert seasonal.parse_sessions("2,4, 7") == [2, 4, 7]
    assert seasonal.parse_sessions("3") == [3]
    assert seasonal.parse_sessions("1-2,6-7") == [1, 2, 6, 7]
    for bad in ("5-2", "x", "2-", ""):
        with pytest.raises(ValueError, match="expected a range like 2-6"):
            seasonal.parse_sessions(bad)


def test_split_sessions(folder):
    traversals = match_traversals(load_grief(folder), map_session=1, settings=SETTINGS,
                                  cache=folder / "cache", show_progress=False)
    train, test = seasonal.split_sessions(traversals)
    np.testing.assert_array_equal(train, [2, 3])
    np.testing.assert_array_equal(test, [4, 5, 6])
    train, test = seasonal.split_sessions(traversals, train=[1, 2, 3, 4], test=None)
    np.testing.assert_array_equal(train, [2, 3, 4])  # the map session is skipped
    np.testing.assert_array_equal(test, [5, 6])
    train, test = seasonal.split_sessions(traversals, train=None, test=[6])
    np.testing.assert_array_equal(train, [2, 3, 4, 5])
    with pytest.raises(ValueError, match="must all come before the test sessions"):
        seasonal.split_sessions(traversals, train=[2, 5], test=[3, 4])
    with pytest.raises(ValueError, match="test session 9 is not in the data set"):
        seasonal.split_sessions(traversals, train=[2], test=[9])
    with pytest.raises(ValueError, match="no training sessions"):
        seasonal.split_sessions(traversals, train=[1], test=[3])


def test_experiment(experiment):
    assert experiment.traversals.map_session == 1
    np.testing.assert_array_equal(experiment.train_sessions, [2, 3])
    np.testing.assert_array_equal(experiment.test_sessions, [4, 5, 6])
    assert experiment.training.num_steps == 2
    # The History holds the ground-truth labels of the training traversals.
    np.testing.assert_array_equal(experiment.training.states,
                                  experiment.traversals.select([2, 3]).truth_labels())
    result = experiment.result
    assert result.labels == ["static all", "sum n_best(100)", "sum quantile(0.5)",
                             "sum monte_carlo(100)", "sliding_average(43200) n_best(100)",
                             "sliding_average(43200) quantile(0.5)",
                             "sliding_average(43200) monte_carlo(100)"]
    assert result.deviation.shape == (7, 3 * 2)
    # The synthetic views are the same scene shifted: the baseline finds every heading.
    assert result.deviation[0].max() < 3
    rows = experiment.summary.rows
    assert rows[0]["model"] == "static" and rows[0]["strategy"] == "all"
    assert all(row["selected"] <= 100 for row in rows[1:2])
    assert experiment.description()["training sessions"] == "2, 3"


def test_vote_labels_train_the_models(folder):
    specs = [grid.ModelSpec("sum", None, {})]
    experiment = seasonal.seasonal_evaluation(load_grief(folder), settings=SETTINGS,
                                              cache=folder / "cache", labels="vote",
                                              model_specs=specs,
                                              strategy_grid=(("n_best", (50,)),),
                                              show_progress=False)
    seen = experiment.traversals.select([2, 3])
    np.testing.assert_array_equal(experiment.training.states, seen.vote_labels())
    assert "heading vote" in experiment.description()["training labels"]


def test_report_files(experiment, tmp_path):
    out = tmp_path / "report"
    with report.staged_folder(out) as staging:
        report.write_report(staging, experiment.result, experiment.summary,
                            experiment.description())
        assert not out.exists()
    names = {path.name for path in out.iterdir()}
    assert names == {"results.csv", "domination.csv", "pairwise.csv", "cases.csv", "results.md",
                     "deviation_cdf.png", "r_ca.png"}
    with open(out / "results.csv", newline="") as file:
        table = list(csv.DictReader(file))
    assert len(table) == 7
    for column in ("model", "parameter", "strategy", "strategy_parameter", "n_matched",
                   "n_correct", "n_incorrect", "r_ca", "r_ci", "mean_deviation",
                   "median_deviation"):
        assert column in table[0]
    assert (table[0]["model"], table[0]["strategy"], table[0]["parameter"]) == ("static", "all", "")
    assert table[1]["strategy_parameter"] == "100"
    assert float(table[0]["mean_deviation"]) == pytest.approx(
        experiment.summary.rows[0]["mean_deviation"], rel=1e-5)
    with open(out / "pairwise.csv", newline="") as file:
        assert len(list(csv.DictReader(file))) == 7 * 6
    with open(out / "cases.csv", newline="") as file:
        assert len(list(csv.DictReader(file))) == 7 * 6
    text = (out / "results.md").read_text()
    assert "## Against the baseline" in text and "| **static all** (baseline)" in text
    assert (out / "deviation_cdf.png").read_bytes()[:4] == b"\x89PNG"


def test_choosing_models_and_strategies():
    specs = grid.thesis_models()
    assert [(s.name, s.parameter) for s in grid.choose_models(specs, "fremen:2,sum")] == [
        ("fremen", 2.0), ("sum", None)]
    assert len(grid.choose_models(specs, "sliding_average")) == 2
    with pytest.raises(ValueError, match=r"model 'fremen:7' is not in the grid \(choose from "):
        grid.choose_models(specs, "fremen:7")
    assert grid.parse_strategies("n_best:250,quantile:0.5,n_best:500,all") == (
        ("n_best", (250, 500)), ("quantile", (0.5,)), ("all", (None,)))
    with pytest.raises(ValueError, match="the kind must be one of"):
        grid.parse_strategies("best:3")


def test_staged_folder_is_all_or_nothing(tmp_path):
    out = tmp_path / "out"
    with pytest.raises(RuntimeError, match="half way"):
        with report.staged_folder(out) as staging:
            (staging / "results.csv").write_text("partial")
            raise RuntimeError("half way")
    assert not out.exists() and list(tmp_path.iterdir()) == []
    with report.staged_folder(out) as staging:
        (staging / "results.csv").write_text("first")
    with pytest.raises(RuntimeError):
        with report.staged_folder(out) as staging:
            (staging / "results.csv").write_text("second")
            raise RuntimeError("failed")
    assert (out / "results.csv").read_text() == "first"  # the earlier report is untouched
    with report.staged_folder(out) as staging:
        (staging / "results.csv").write_text("third")
    assert (out / "results.csv").read_text() == "third"
    assert sorted(path.name for path in tmp_path.iterdir()) == ["out"]
    other = tmp_path / "notes"
    other.mkdir()
    (other / "mine.txt").write_text("keep")
    with pytest.raises(ValueError, match="not an earlier report"):
        with report.staged_folder(other):
            pass
    assert (other / "mine.txt").read_text() == "keep"


def test_evaluate_command(folder, tmp_path, capsys):
    out = tmp_path / "out"
    code = main(["evaluate", str(folder), "--out", str(out), "--features", "300", "--cache",
                 str(folder / "cache"), "--map-session", "2", "--train", "3-4", "--test", "5-6",
                 "--models", "sum", "--strategies", "n_best:100,quantile:0.5,monte_carlo:100",
                 "--quiet"])
    assert code == 0
    printed = capsys.readouterr().out
    assert "4 configurations x 4 cases" in printed and "baseline (static all)" in printed
    assert (out / "results.md").is_file() and (out / "r_ca.png").is_file()
    # The closing line names every file written.
    wrote = printed.splitlines()[-1]
    assert wrote.startswith(f"wrote {out}/: ")
    assert sorted(wrote.split(": ", 1)[1].split(", ")) == sorted(p.name for p in out.iterdir())
    text = (out / "results.md").read_text()
    assert "- map session: 2" in text and "- test sessions: 5, 6" in text


@pytest.mark.parametrize("damage, message", [
    (lambda root: (root / "images" / "0302.png").unlink(), r"0302\.png: missing image"),
    (lambda root: (root / "ground_truth" / "angles.txt").write_text("0 1 2\n0 one 2\n"),
     r"angles\.txt, line 2, column 2: 'one' is not a number"),
    (lambda root: (root / "images" / "0201.png").write_text("not a picture"),
     r"0201\.png: not an image OpenCV can read"),
])
def test_evaluate_bad_input_names_the_file_and_writes_nothing(tmp_path, capsys, damage, message):
    root = tmp_path / "data"
    grief_folder(root, num_places=2, num_sessions=3, height=60, width=120)
    damage(root)
    out = tmp_path / "out"
    code = main(["evaluate", str(root), "--out", str(out), "--no-cache", "--quiet"])
    assert code == 2
    error = capsys.readouterr().err
    assert "tempjax evaluate: error:" in error
    assert pytest.importorskip("re").search(message, error)
    assert not out.exists()
    assert sorted(path.name for path in tmp_path.iterdir()) == ["data"]


def test_evaluate_needs_ground_truth(tmp_path, capsys):
    root = tmp_path / "data"
    grief_folder(root, num_places=1, num_sessions=3, height=60, width=120)
    (root / "ground_truth" / "angles.txt").unlink()
    assert main(["evaluate", str(root), "--out", str(tmp_path / "out"), "--no-cache",
                 "--quiet"]) == 2
    assert "no ground truth" in capsys.readouterr().err


def test_evaluate_refuses_a_folder_that_is_not_a_report_before_working(tmp_path, capsys):
    out = tmp_path / "mine"
    out.mkdir()
    (out / "thesis.tex").write_text("keep")
    missing = tmp_path / "no-such-data"
    assert main(["evaluate", str(missing), "--out", str(out), "--quiet"]) == 2
    assert "not an earlier report" in capsys.readouterr().err  # checked before the data set
    assert (out / "thesis.tex").read_text() == "keep"
