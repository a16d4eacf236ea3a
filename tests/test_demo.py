"""`tempjax demo` end to end on a tiny route, and its parts."""
import contextlib
import io

import numpy as np
import pytest

import tempjax as tj
from tempjax.cli import demo, main

TINY = ["--maps", "6", "--features-per-map", "40", "--days", "10", "--train-days", "7",
        "--seed", "1", "--quiet"]


def table_rows(printed: str) -> dict:
    """{model label: [cells]} of the printed model table."""
    lines = printed.splitlines()
    header = next(i for i, line in enumerate(lines) if line.startswith("model "))
    rows = {}
    for line in lines[header + 2:]:
        if not line.strip():
            break
        cells = line.rsplit(maxsplit=5)
        rows[cells[0].strip()] = cells[1:]
    return rows


@pytest.fixture(scope="module")
def printed():
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        assert main(["demo", *TINY]) == 0
    return out.getvalue()


def test_demo_prints_every_model(printed):
    rows = table_rows(printed)
    assert list(rows) == [entry.label for entry in demo.MODELS] + ["(true probability)"]
    assert "6 maps, 240 features" in printed and "last 3 days" in printed


def test_temporal_models_beat_static(printed):
    rows = table_rows(printed)
    auc = {label: float(cells[0]) for label, cells in rows.items()}
    precision = {label: float(cells[1]) for label, cells in rows.items()}
    assert auc["static"] == 0.5  # constant scores: every pair tied
    for label in ("sum", "weighted_sum(w=2)", "sliding_average(tau=43200)"):
        assert auc[label] > 0.65, label
        assert precision[label] > precision["static"] + 0.1, label
    assert auc["(true probability)"] > max(auc["static"], auc["sum"])
    # Only probabilities get a Brier score and a log loss.
    assert rows["sum"][2] == rows["sum"][3] == "-"
    assert 0 < float(rows["(true probability)"][2]) < 0.25


def test_experiment_scores_the_later_traversals():
    route = tj.datasets.simulate_route(num_maps=4, features_per_map=10, days=6, seed=2)
    entries = demo.MODELS[:2]
    experiment = demo.prepare(route, 4, entries, show_progress=False)
    split = route.settings["start"] + 4 * 86400
    assert experiment.train.num_steps == 16 and len(experiment.test_columns) == 8
    assert (experiment.train.times[experiment.train.mask] < split).all()
    assert (experiment.query_times >= split).all()
    np.testing.assert_array_equal(experiment.outcomes,
                                  route.history.states[:, experiment.test_columns] == 1)
    assert set(experiment.scores) == {"static", "sum"}
    assert experiment.scores["sum"].shape == (40, 8)
    table = demo.model_table(experiment)
    assert [row[0] for row in table.rows] == ["static", "sum", "(true probability)"]
    text = demo.format_table(table)
    assert text.splitlines()[0] == table.title and "top-half precision" in text


def test_bad_split_is_a_clean_error(capsys):
    assert main(["demo", "--days", "5", "--train-days", "5", "--maps", "2", "--quiet"]) == 2
    assert "train_days must be in [1, 4]" in capsys.readouterr().err
