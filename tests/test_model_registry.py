"""The model registry: every model module declares itself, and the library, the command line and
the contract suite derive from the declarations, so a new model is one new file."""
import os
import pkgutil
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import tempjax as tj
from tempjax.models import registry
from tempjax.models.registry import ModelSpec, Option

CONTRACT_SUITE = Path(__file__).with_name("test_model_contract.py")

# A whole model in one file: the fraction of +1 states, shrunk towards a prior by one pseudo-count.
THROWAWAY = '''
"""A model that exists only for the registry's test."""
import jax.numpy as jnp

from .base import Kernel, make_model
from .registry import ModelSpec, Option, number, register

__all__ = ["throwaway"]


def throwaway(prior: float = 0.5):
    if not 0.0 <= prior <= 1.0:
        raise ValueError(f"prior must be in [0, 1], got {prior!r}")

    def init(num_features):
        return jnp.zeros((2, num_features), jnp.float32)

    def update(counts, obs):
        valid = obs.feature_mask
        return counts + jnp.stack([jnp.sum(valid & (obs.states == 1), axis=1),
                                   jnp.sum(valid, axis=1)]).astype(jnp.float32)

    def predict(counts, offsets):
        score = (counts[0] + prior) / (counts[1] + 1.0)
        return jnp.broadcast_to(score[:, None], (len(score), len(offsets)))

    return make_model("throwaway", {"prior": prior}, Kernel(init, update, predict))


register(ModelSpec("throwaway", throwaway,
                   options=(Option("prior", number, "score of a feature never observed"),),
                   examples={"throwaway": {"prior": 0.25}}, invalid=({"prior": 1.5},)))
'''


def model_modules():
    package = Path(tj.models.__file__).parent
    return [info.name for info in pkgutil.iter_modules([str(package)])
            if info.name not in ("base", "registry") and not info.name.startswith("_")]


def test_every_model_module_registers_a_model_and_exports_its_constructors():
    by_module = {}
    for spec in registry.specs():
        by_module.setdefault(spec.build.__module__, []).append(spec.name)
    for module in model_modules():
        assert by_module.get(f"tempjax.models.{module}"), f"{module}.py registers no model"
    for spec in registry.specs():
        assert getattr(tj.models, spec.build.__name__) is spec.build
        assert spec.build(**spec.examples[next(iter(spec.examples))]).name == spec.name
    assert {"fremen", "periodic", "persistence", "sliding_average", "static", "sum",
            "weighted_sum", "time_histogram"} <= set(registry.names())
    assert [example.name for example in registry.examples()].count("periodic_shared") == 1
    assert tj.models.fremen_components is not None and "fremen_spectrum" in tj.models.__all__


def test_declarations_are_checked():
    def model(order: int = 2):
        return tj.models.fremen(order=order)

    with pytest.raises(TypeError, match="ModelSpec"):
        registry.register({"name": "x"})
    with pytest.raises(ValueError, match="option 'tau' .* not a parameter"):
        registry.register(ModelSpec("checked", model, options=(Option("tau", float, "?"),)))
    with pytest.raises(ValueError, match=r"examples\['checked'\] .* sets 'tau'"):
        registry.register(ModelSpec("checked", model, examples={"checked": {"tau": 1.0}}))
    with pytest.raises(ValueError, match=r"invalid\[0\] .* sets 'w'"):
        registry.register(ModelSpec("checked", model, invalid=({"w": 1.0},)))
    with pytest.raises(ValueError, match="tolerance"):
        registry.register(ModelSpec("checked", model, tolerance=0.0))
    with pytest.raises(ValueError, match="already registered"):
        registry.register(ModelSpec("fremen", model))
    with pytest.raises(ValueError, match="'periodic_shared' .* already an example of model "
                                         "'periodic'"):
        registry.register(ModelSpec("checked", model, examples={"periodic_shared": {}}))
    with pytest.raises(ValueError, match="repeat an option"):
        registry.register(ModelSpec("checked", model, options=(Option("order", int, "a"),
                                                               Option("order", int, "b"))))
    assert "checked" not in registry.names()
    with pytest.raises(ValueError, match="unknown model 'checked'"):
        registry.spec("checked")


def test_option_readers_say_what_they_expected():
    assert registry.numbers("86400, 43200") == (86400.0, 43200.0)
    assert registry.numbers("3600") == (3600.0,)
    assert registry.number_or_numbers("0.1") == 0.1
    assert registry.number_or_numbers("0.1,0.2") == (0.1, 0.2)
    assert registry.or_none(registry.numbers)("None") is None
    assert registry.flag("true") is True and registry.flag("No") is False
    assert registry.integer("-2") == -2
    for reader, text, message in [(registry.integer, "2.5", "an integer"),
                                  (registry.number, "x", "a number"),
                                  (registry.numbers, "1,,2", "comma-separated numbers"),
                                  (registry.flag, "maybe", "true/false, yes/no, on/off or 1/0"),
                                  (registry.or_none(registry.numbers), "x", "or 'none'")]:
        with pytest.raises(ValueError, match=message):
            reader(text)


def test_a_new_model_file_joins_the_library_the_command_line_and_the_contract(tmp_path):
    """One new file under tempjax/models/ (in a copy of the package, so that the suite's other
    processes collect the real models)."""
    package = Path(tj.__file__).parent
    shutil.copytree(package, tmp_path / "tempjax",
                    ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
    (tmp_path / "tempjax" / "models" / "throwaway.py").write_text(THROWAWAY)
    history = tj.History.from_maps(1.7e9 + np.arange(24.0).reshape(3, 8) * 3600,
                                   np.random.default_rng(0).integers(-1, 2, (12, 8)),
                                   np.arange(12) % 3)
    history.save(tmp_path / "history.npz")
    # The nested pytest is a run of its own, not one more worker of this one (pytest-xdist).
    env = {key: value for key, value in os.environ.items()
           if not key.startswith(("PYTEST_XDIST", "PYTEST_CURRENT_TEST"))}
    env.update(PYTHONPATH=os.pathsep.join([str(tmp_path), *filter(None, [env.get("PYTHONPATH")])]),
               PYTHONDONTWRITEBYTECODE="1")

    def run(*argv):
        # From tmp_path, so that the copy, not the checkout, is the package on the path.
        return subprocess.run([sys.executable, *argv], cwd=tmp_path, env=env,
                              capture_output=True, text=True, timeout=600)

    library = run("-c", "import tempjax as tj; m = tj.models.throwaway(prior=0.25); "
                        "print(tj.__file__, m.name, tj.models.registry.names())")
    assert library.returncode == 0, library.stderr
    assert library.stdout.startswith(str(tmp_path)) and "throwaway" in library.stdout

    predicted = run("-m", "tempjax", "predict", "history.npz", "--model", "throwaway",
                    "--prior", "0.25", "--at", "1700100000", "--out", "scores.npz")
    assert predicted.returncode == 0, predicted.stderr
    positives = ((history.states == 1) & history.mask).sum(axis=1)
    expected = (positives + 0.25) / (history.mask.sum(axis=1) + 1.0)
    with np.load(tmp_path / "scores.npz") as written:
        np.testing.assert_allclose(written["scores"][:, 0], expected, rtol=1e-6)
        assert str(written["model"]) == "throwaway"
    refused = run("-m", "tempjax", "predict", "history.npz", "--model", "throwaway",
                  "--order", "2", "--at", "0")
    assert refused.returncode == 2 and "its parameters: --prior" in refused.stderr

    contract = run("-m", "pytest", "-q", "-p", "no:cacheprovider", str(CONTRACT_SUITE),
                   "-k", "throwaway")
    assert contract.returncode == 0, contract.stdout + contract.stderr
    passed = re.search(r"(\d+) passed", contract.stdout)
    assert passed and int(passed.group(1)) >= 10, contract.stdout
    assert re.search(r"\d+ deselected", contract.stdout), contract.stdout  # only the new model's
