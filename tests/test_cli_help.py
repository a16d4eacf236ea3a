"""`tempjax --help` and `tempjax COMMAND --help` parse without loading JAX or OpenCV, from the
static tables of tempjax/cli/_names.py, which must agree with the modules they copy."""
import inspect
import json
import pprint
import statistics
import subprocess
import sys
import time

import pytest

from tempjax.cli import COMMANDS, _names, build_parser, predict

HEAVY = ("jax", "jaxlib", "cv2", "matplotlib", "scipy", "zarr", "dask", "rosbags")
# demo's module holds the demo's experiment itself (models, strategies, the repeat loop).
LIGHT_COMMANDS = [name for name in COMMANDS if name != "demo"]


def loaded_after(argv: list) -> tuple[list, str]:
    """The heavy modules loaded by `python -X importtime -m tempjax ARGV`, and its stdout."""
    result = subprocess.run([sys.executable, "-X", "importtime", "-m", "tempjax", *argv],
                            capture_output=True, text=True, timeout=120,
                            env={"PATH": "/usr/bin:/bin", "TEMPJAX_COMPILATION_CACHE": "0"})
    assert result.returncode == 0, result.stderr[-2000:]
    imported = {line.split("|")[-1].strip() for line in result.stderr.splitlines()
                if line.startswith("import time:") and "|" in line}
    return sorted(name for name in imported if name.split(".")[0] in HEAVY), result.stdout


def test_tempjax_help_loads_neither_jax_nor_opencv():
    heavy, text = loaded_after(["--help"])
    assert heavy == []
    for name in COMMANDS:
        assert name in text


@pytest.mark.parametrize("command", LIGHT_COMMANDS)
def test_command_help_loads_neither_jax_nor_opencv(command):
    heavy, text = loaded_after([command, "--help"])
    assert heavy == []
    assert f"usage: tempjax {command}" in text


def _seconds(argv: list) -> float:
    start = time.perf_counter()
    subprocess.run([sys.executable, *argv], capture_output=True, check=True, timeout=120,
                   env={"PATH": "/usr/bin:/bin", "TEMPJAX_COMPILATION_CACHE": "0"})
    return time.perf_counter() - start


def test_help_is_answered_at_once():
    # Against a process importing what parsing needs (numpy, argparse), on the same loaded
    # machine, with room for the load to vary: importing JAX alone takes 6-7 s more here.
    baseline = statistics.median(_seconds(["-c", "import argparse, numpy"]) for _ in range(3))
    for argv in (["--help"], *([command, "--help"] for command in LIGHT_COMMANDS)):
        seconds = statistics.median(_seconds(["-m", "tempjax", *argv]) for _ in range(3))
        assert seconds < 2 * baseline + 1.0, (argv, seconds, baseline)


def test_help_loads_nothing_heavy_in_the_process():
    code = ("import sys\nfrom tempjax.cli import main\n"
            "try:\n    main(['predict', '--help'])\nexcept SystemExit:\n    pass\n"
            f"print(sorted(m for m in sys.modules if m.split('.')[0] in {HEAVY!r}))\n")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                            timeout=120, env={"PATH": "/usr/bin:/bin",
                                              "TEMPJAX_COMPILATION_CACHE": "0"})
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip().splitlines()[-1] == "[]"


def test_the_model_table_is_the_registry():
    expected = predict.model_options()
    assert _names.MODELS == expected, (
        "tempjax/cli/_names.py's MODELS differs from the model registry; replace it with:\n"
        "MODELS = " + pprint.pformat(expected, width=100, sort_dicts=False))


def test_the_other_tables_are_their_sources():
    from tempjax.datasets.simulate import simulate_route
    from tempjax.evaluation import protocols, seasonal
    from tempjax.vision import DESCRIPTORS, DETECTORS

    assert _names.DETECTORS == DETECTORS and _names.DESCRIPTORS == DESCRIPTORS
    assert _names.PROTOCOLS == protocols.PROTOCOLS and _names.LABELS == seasonal.LABELS
    defaults = {name: parameter.default
                for name, parameter in inspect.signature(simulate_route).parameters.items()}
    assert _names.ROUTE_DEFAULTS == {name: defaults[name] for name in _names.ROUTE_DEFAULTS}, (
        json.dumps(defaults, default=str))


@pytest.mark.parametrize("argv", [["simulate", "--out", "r.npz"], ["predict", "h.npz", "--at", "0"],
                                  ["features", "evolve", "set", "--generations", "1", "--out",
                                   "p.npz"], ["store", "export", "s.zarr", "--out", "h.npz"],
                                  ["ros", "navigator"], ["export-bag", "h.npz", "--out", "b.bag"]])
def test_every_command_module_registers_its_options(argv):
    assert callable(build_parser("all").parse_args(argv).run)
    assert callable(build_parser(argv[0]).parse_args(argv).run)
