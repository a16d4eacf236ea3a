"""`tempjax predict` and the model-by-name registry behind it."""
import contextlib
import csv
import io
import json

import numpy as np
import pytest

import tempjax as tj
from helpers import random_map_history
from tempjax.cli import main
from tempjax.models import registry

TIMES = ["2024-05-01T08:00", "1714600000"]
UNIX = [1714550400.0, 1714600000.0]


@pytest.fixture
def saved(tmp_path):
    visit_times = 1714000000 + np.sort(np.random.default_rng(0).integers(0, 6 * 86400, (4, 12)),
                                       axis=1)
    history = tj.History.from_maps(visit_times, np.random.default_rng(1).integers(-1, 2, (30, 12)),
                                   np.arange(30) % 4, ids=[f"f{i}" for i in range(30)])
    path = tmp_path / "history.npz"
    history.save(path)
    return history, path


def run(*argv):
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main(["predict", *map(str, argv)])
    return code, out.getvalue(), err.getvalue()


def test_every_contract_model_is_buildable_by_name():
    for example in registry.examples():
        name = example.build().name
        assert name in registry.names(), f"the model of example {example.name!r} is {name!r}"
        assert name == example.spec.name
        assert registry.build(name).name == name


def test_build_passes_parameters_and_names_the_bad_ones():
    assert registry.build("fremen", order=1, periods=[86400, 43200]).params["order"] == 1
    assert registry.parameters("sliding_average") == {"tau": 43200.0}
    with pytest.raises(ValueError, match="unknown model 'frem'"):
        registry.build("frem")
    with pytest.raises(TypeError, match="no parameter 'tau'"):
        registry.build("fremen", tau=5.0)
    with pytest.raises(ValueError, match="order"):
        registry.build("fremen", order=-1)


def test_npz_output_equals_the_library(saved, tmp_path):
    history, path = saved
    out = tmp_path / "scores.npz"
    code, _, err = run(path, "--model", "fremen", "--order", "2", "--periods", "86400,43200",
                       "--at", TIMES[0], "--at", TIMES[1], "--out", out)
    assert code == 0 and "scored 30 features at 2 time(s)" in err
    model = tj.models.fremen(order=2, periods=[86400, 43200])
    expected = np.asarray(model.predict(tj.fit(model, history), UNIX))
    with np.load(out) as written:
        np.testing.assert_allclose(written["scores"], expected, atol=1e-6)
        np.testing.assert_array_equal(written["times"], UNIX)
        np.testing.assert_array_equal(written["ids"], history.ids)
        assert json.loads(str(written["params"]))["order"] == 2


def test_csv_from_a_bearnav_file_and_other_models(saved, tmp_path):
    history, _ = saved
    path = tmp_path / "history.txt"
    events = tj.History.from_events(history.times, history.states, history.mask,
                                    keypoints=np.zeros((30, 6)), ids=history.ids)
    tj.write_history(events, path)
    out = tmp_path / "scores.csv"
    code, _, _ = run(path, "--model", "sliding_average", "--tau", "3600", "--at", TIMES[1],
                     "--out", out)
    assert code == 0
    rows = list(csv.reader(open(out)))
    assert rows[0] == ["feature", "id", f"score@{TIMES[1]}"]
    model = tj.models.sliding_average(tau=3600)
    expected = np.asarray(model.predict(tj.fit(model, tj.read_history(path)), UNIX[1]))
    np.testing.assert_allclose([float(row[2]) for row in rows[1:]], expected, rtol=1e-5)
    assert [row[1] for row in rows[1:]] == list(history.ids)
    code, printed, _ = run(path, "--model", "sum", "--at", TIMES[0])
    assert code == 0 and len(printed.splitlines()) == 31


@pytest.mark.parametrize("argv,message", [
    (["--model", "fremen", "--tau", "5", "--at", "0"],
     "--tau is not a parameter of model 'fremen'"),
    (["--order", "x", "--at", "0"], "--order 'x': expected a number"),
    (["--order", "-2", "--at", "0"], "order must be >= 0"),
    (["--model", "periodic", "--shared", "maybe", "--at", "0"],
     "--shared 'maybe': expected true/false, yes/no, on/off or 1/0"),
    (["--periods", "86400,day", "--at", "0"],
     "--periods '86400,day': expected comma-separated numbers or 'none'"),
    (["--at", "yesterday"], "neither unix seconds nor an ISO 8601 date"),
    (["--at", "0", "--out", "scores.json"], "must end in .npz or .csv"),
])
def test_bad_arguments_are_clean_errors(saved, argv, message, tmp_path, monkeypatch):
    _, path = saved
    monkeypatch.chdir(tmp_path)
    code, _, err = run(path, *argv)
    assert code == 2 and message in err


def test_bad_history_files_are_clean_errors(tmp_path):
    code, _, err = run(tmp_path / "missing.npz", "--at", "0")
    assert code == 2 and "no such file" in err
    other = tmp_path / "history.json"
    other.write_text("{}")
    code, _, err = run(other, "--at", "0")
    assert code == 2 and "must be a .npz" in err
    broken = tmp_path / "broken.txt"
    broken.write_text("f1 1 2 3 4 5 6 0 1 7\n")
    code, _, err = run(broken, "--at", "0")
    assert code == 2 and "line 1" in err
