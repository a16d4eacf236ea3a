"""The command line's failures are one line `tempjax COMMAND: error: ...` and a non-zero exit,
never a traceback: outputs and extras checked before any work, OS errors naming the path, output
files written all or nothing, Ctrl-C, seeds beyond what the code keeps, damaged inputs."""
import errno
import os
import subprocess
import sys

import numpy as np
import pytest

import tempjax as tj
import tempjax.datasets.simulate as simulation
from tempjax.cli import main

SMALL = ["--maps", "2", "--features-per-map", "3", "--days", "2"]


def one_error_line(capsys, command: str) -> str:
    err = capsys.readouterr().err
    lines = [line for line in err.splitlines() if line.startswith(f"tempjax {command}: error:")]
    assert len(lines) == 1 and "Traceback" not in err, err
    return lines[0]


@pytest.fixture
def no_work(monkeypatch):
    """Make the simulation (the work of `simulate`) fail the test if it is reached."""
    def reached(**kwargs):
        raise AssertionError("the command started its work before checking its outputs")
    monkeypatch.setattr(simulation, "simulate_route", reached)


@pytest.fixture
def history_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("history") / "history.npz"
    tj.datasets.simulate_route(num_maps=2, features_per_map=3, days=2, seed=0).history.save(path)
    return path


@pytest.mark.parametrize("seed", [str(2**70), str(2**32), "-1", "1.5", "x"])
def test_a_seed_the_code_cannot_keep_is_refused(tmp_path, capsys, no_work, seed):
    with pytest.raises(SystemExit) as exit:
        main(["simulate", "--out", str(tmp_path / "r.npz"), "--seed", seed, *SMALL])
    assert exit.value.code == 2
    line = one_error_line(capsys, "simulate")
    assert "--seed" in line and repr(seed) in line and "4294967295" in line


def test_the_largest_seed_runs(tmp_path):
    out = tmp_path / "r.npz"
    assert main(["simulate", "--out", str(out), "--seed", str(2**32 - 1), *SMALL]) == 0
    assert tj.datasets.SimulatedRoute.load(out).settings["seed"] == 2**32 - 1


@pytest.mark.parametrize("out, message", [
    (lambda tmp: tmp, "is a folder"),
    (lambda tmp: tmp / "absent" / "r.npz", "does not exist"),
    (lambda tmp: tmp / "r.csv", "must end in .npz"),
])
def test_outputs_are_checked_before_any_work(tmp_path, capsys, no_work, out, message):
    assert main(["simulate", "--out", str(out(tmp_path)), *SMALL]) == 2
    line = one_error_line(capsys, "simulate")
    assert "--out" in line and message in line


def test_an_unwritable_folder_is_refused_before_any_work(tmp_path, capsys, monkeypatch, no_work):
    # access(2) answers both a permission and a read-only file system; as root it may not deny.
    folder = tmp_path / "locked"
    folder.mkdir()
    real = os.access
    monkeypatch.setattr(os, "access", lambda path, mode: (
        False if os.fspath(path) == str(folder) else real(path, mode)))
    assert main(["simulate", "--out", str(folder / "r.npz"), *SMALL]) == 2
    line = one_error_line(capsys, "simulate")
    assert str(folder) in line and "cannot be written" in line


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes into any folder")
def test_a_folder_without_write_permission_is_refused(tmp_path, capsys, no_work):
    folder = tmp_path / "locked"
    folder.mkdir()
    folder.chmod(0o500)
    try:
        assert main(["simulate", "--out", str(folder / "r.npz"), *SMALL]) == 2
    finally:
        folder.chmod(0o700)
    assert "cannot be written" in one_error_line(capsys, "simulate")


def test_evaluate_checks_its_output_before_reading_the_data(tmp_path, capsys, monkeypatch):
    import tempjax.datasets.grief as grief

    monkeypatch.setattr(grief, "load_grief", lambda *a, **k: pytest.fail("data set read"))
    folder = tmp_path / "reports"
    folder.mkdir()
    real = os.access
    monkeypatch.setattr(os, "access", lambda path, mode: (
        False if os.fspath(path) == str(folder) else real(path, mode)))
    assert main(["evaluate", str(tmp_path), "--out", str(folder / "new"), "--quiet"]) == 2
    assert "cannot be written" in one_error_line(capsys, "evaluate")
    (tmp_path / "file").write_text("mine")
    assert main(["evaluate", str(tmp_path), "--out", str(tmp_path / "file"), "--quiet"]) == 2
    assert "exists and is not a folder" in one_error_line(capsys, "evaluate")
    assert (tmp_path / "file").read_text() == "mine"


def fail_writing(monkeypatch, error):
    """np.savez_compressed writes a few bytes, then raises `error` (as a full disk does)."""
    def write(file, **arrays):
        file.write(b"PK\x03\x04 partial")
        raise error
    monkeypatch.setattr(np, "savez_compressed", write)


@pytest.mark.parametrize("error, reason", [
    (OSError(errno.ENOSPC, "No space left on device"), "No space left on device"),
    (PermissionError(errno.EACCES, "Permission denied"), "Permission denied"),
    (OSError(errno.EROFS, "Read-only file system"), "Read-only file system"),
])
def test_a_failed_write_names_the_file_and_leaves_nothing(tmp_path, capsys, monkeypatch,
                                                          error, reason):
    out = tmp_path / "r.npz"
    out.write_bytes(b"an earlier file")
    fail_writing(monkeypatch, error)
    assert main(["simulate", "--out", str(out), *SMALL]) == 2
    assert one_error_line(capsys, "simulate") == f"tempjax simulate: error: {out}: {reason}"
    assert out.read_bytes() == b"an earlier file"
    assert sorted(path.name for path in tmp_path.iterdir()) == ["r.npz"]


def test_a_full_disk_while_writing_a_selection(history_file, tmp_path, capsys, monkeypatch):
    def write(path, **arrays):
        with open(path, "wb") as file:
            file.write(b"PK")
        raise OSError(errno.ENOSPC, "No space left on device")
    monkeypatch.setattr(np, "savez", write)
    out = tmp_path / "selected.npz"
    assert main(["select", str(history_file), "--model", "sum", "--strategy", "n_best:1",
                 "--at", "1712000000", "--out", str(out)]) == 2
    assert one_error_line(capsys, "select").endswith(f"{out}: No space left on device")
    assert list(tmp_path.iterdir()) == []


def test_ctrl_c_is_one_line_and_exit_130(tmp_path, capsys, monkeypatch):
    def interrupted(**kwargs):
        raise KeyboardInterrupt
    monkeypatch.setattr(simulation, "simulate_route", interrupted)
    assert main(["simulate", "--out", str(tmp_path / "r.npz"), *SMALL]) == 130
    err = capsys.readouterr().err
    assert err.strip() == "tempjax simulate: interrupted"
    assert list(tmp_path.iterdir()) == []


def test_ctrl_c_while_writing_leaves_no_partial_file(tmp_path, capsys, monkeypatch):
    fail_writing(monkeypatch, KeyboardInterrupt())
    assert main(["simulate", "--out", str(tmp_path / "r.npz"), *SMALL]) == 130
    assert capsys.readouterr().err.strip() == "tempjax simulate: interrupted"
    assert list(tmp_path.iterdir()) == []


def test_a_truncated_history_is_one_line(history_file, tmp_path, capsys):
    damaged = tmp_path / "damaged.npz"
    damaged.write_bytes(history_file.read_bytes()[:200])
    assert main(["predict", str(damaged), "--model", "sum", "--at", "0"]) == 2
    assert str(damaged) in one_error_line(capsys, "predict")


def test_reading_a_folder_as_a_history_is_one_line(tmp_path, capsys):
    folder = tmp_path / "history.npz"
    folder.mkdir()
    assert main(["predict", str(folder), "--model", "sum", "--at", "0"]) == 2
    assert str(folder) in one_error_line(capsys, "predict")


def test_an_interrupted_process_prints_no_traceback(tmp_path):
    # A real SIGINT, in a process of its own, while the command works. Its Ctrl-C is a
    # terminal's (a process started in the background inherits SIGINT ignored), and it waits in
    # short sleeps: the signal may reach one of JAX's threads, and the main thread raises
    # KeyboardInterrupt only when it next runs Python code.
    code = ("import signal, time, os\n"
            "signal.signal(signal.SIGINT, signal.default_int_handler)\n"
            "import tempjax.datasets.simulate as s\n"
            "def slow(**kwargs):\n"
            "    os.kill(os.getpid(), signal.SIGINT)\n"
            "    for _ in range(300):\n"
            "        time.sleep(0.1)\n"
            "s.simulate_route = slow\n"
            "from tempjax.cli import main\n"
            f"raise SystemExit(main(['simulate', '--out', {str(tmp_path / 'r.npz')!r}]))\n")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                            timeout=120, env={"PATH": "/usr/bin:/bin", "JAX_PLATFORMS": "cpu",
                                              "TEMPJAX_COMPILATION_CACHE": "0"})
    assert result.returncode == 130
    assert result.stderr.strip() == "tempjax simulate: interrupted"


# -- optional extras, checked before any work ---------------------------------------------------


@pytest.fixture
def without(monkeypatch):
    """without(*modules): importing them raises ImportError (as when the extra is missing)."""
    import tempjax._optional as optional

    real = optional.importlib.import_module

    def hide(*modules):
        def import_module(name, *args):
            if name.split(".")[0] in modules:
                raise ImportError(f"No module named {name!r}")
            return real(name, *args)
        monkeypatch.setattr(optional.importlib, "import_module", import_module)
    return hide


@pytest.mark.parametrize("module, extra", [("matplotlib", "plot"), ("scipy", "stats"),
                                           ("tqdm", "progress")])
def test_evaluate_names_a_missing_extra_before_any_work(tmp_path, capsys, monkeypatch, without,
                                                        module, extra):
    import tempjax.datasets.grief as grief

    monkeypatch.setattr(grief, "load_grief", lambda *a, **k: pytest.fail("data set read"))
    without(module)
    assert main(["evaluate", str(tmp_path), "--out", str(tmp_path / "out")]) == 2
    line = one_error_line(capsys, "evaluate")
    assert f"'{module}'" in line and f"tempjax[{extra}]" in line


def test_progress_bars_need_no_extra_with_quiet(tmp_path, monkeypatch, without):
    import tempjax.cli.demo as demo

    monkeypatch.setattr(demo, "run", lambda args: 0)
    without("tqdm")
    assert main(["demo", "--quiet"]) == 0
    assert main(["demo"]) == 2


@pytest.mark.parametrize("argv, module, extra", [
    (["store", "import", "{history}", "{tmp}/fleet.zarr"], "zarr", "scale"),
    (["store", "export", "{tmp}/fleet.zarr", "--out", "{tmp}/h.npz"], "zarr", "scale"),
    (["predict", "{tmp}/fleet.zarr", "--at", "0", "--out", "{tmp}/s.zarr"], "distributed",
     "scale"),
    (["export-bag", "{history}", "--out", "{tmp}/h.bag"], "rosbags", "ros"),
    (["import-bag", "{tmp}/a.bag", "--images", "/i", "--distance", "/d", "--spacing", "1",
      "--out", "{tmp}/set"], "rosbags", "ros"),
])
def test_commands_name_their_missing_extra(history_file, tmp_path, capsys, without, argv,
                                           module, extra):
    without(module)
    argv = [word.format(tmp=tmp_path, history=history_file) for word in argv]
    assert main(argv) == 2
    line = one_error_line(capsys, argv[0])
    assert f"'{module}'" in line and f"tempjax[{extra}]" in line
    assert not any(tmp_path.iterdir())
