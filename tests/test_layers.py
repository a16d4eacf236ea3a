"""The package's layers: core -> harness -> cli, imports never running upward.

Every module of tempjax belongs to the layer of the longest prefix below that names it; a module
that none names fails the test, so a new module has to be placed in a layer before it lands.
"""
import ast
import subprocess
import sys
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "tempjax"

CORE, HARNESS, CLI = 0, 1, 2
LAYER_NAMES = {CORE: "core", HARNESS: "harness", CLI: "cli"}
LAYERS = {
    "tempjax": CORE, "tempjax.history": CORE, "tempjax.io": CORE, "tempjax.models": CORE,
    "tempjax.strategies": CORE, "tempjax.heading": CORE, "tempjax.repeat": CORE,
    "tempjax.navigation": CORE, "tempjax._checks": CORE, "tempjax._time": CORE,
    "tempjax._phase": CORE, "tempjax._special": CORE, "tempjax._aligned": CORE,
    "tempjax._native": CORE, "tempjax._sharding": CORE, "tempjax._cache": CORE,
    "tempjax._compilation_cache": CORE,
    "tempjax.vision": HARNESS, "tempjax.datasets": HARNESS, "tempjax.evaluation": HARNESS,
    "tempjax.plot": HARNESS, "tempjax._progress": HARNESS, "tempjax._optional": HARNESS,
    "tempjax._staging": HARNESS, "tempjax.ros": HARNESS,
    "tempjax.store": HARNESS, "tempjax.distributed": HARNESS, "tempjax.features": HARNESS,
    "tempjax.cli": CLI, "tempjax.__main__": CLI,
}
# What the core may import besides the standard library and itself.
CORE_THIRD_PARTY = {"jax", "jaxlib", "numpy", "optax"}
# Never imported by `import tempjax` (nor by the core modules a user imports directly).
HEAVY = ("cv2", "matplotlib", "scipy", "tqdm", "tempjax.evaluation", "tempjax.vision",
         "tempjax.datasets", "tempjax.plot", "tempjax.cli")


def module_name(path: Path) -> str:
    parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def layer(name: str) -> int:
    prefixes = [prefix for prefix in LAYERS if name == prefix or name.startswith(prefix + ".")]
    if not prefixes:
        raise AssertionError(f"module {name} is in no layer: add it to LAYERS in {__file__}")
    return LAYERS[max(prefixes, key=len)]


def _is_module(name: str) -> bool:
    path = PACKAGE.parent / name.replace(".", "/")
    return path.is_dir() or path.with_suffix(".py").exists()


def imports(name: str, is_package: bool, source: str) -> list[tuple[str, int]]:
    """(absolute module name, line) of every import in the source of module `name`, imports
    inside functions included."""
    package = name if is_package else name.rpartition(".")[0]
    found = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            found += [(alias.name, node.lineno) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = ".".join(base[:len(base) - node.level + 1])
                target = f"{base}.{node.module}" if node.module else base
            else:
                target = node.module
            found.append((target, node.lineno))
            # `from . import heading` imports a module too
            found += [(f"{target}.{alias.name}", node.lineno) for alias in node.names
                      if _is_module(f"{target}.{alias.name}")]
    return found


def violations(name: str, is_package: bool, source: str) -> list[str]:
    """Every import of module `name` that runs upward, or that leaves the core's dependencies."""
    level = layer(name)
    found = []
    for target, line in imports(name, is_package, source):
        top = target.split(".")[0]
        if top == "tempjax":
            if layer(target) > level:
                found.append(f"line {line}: the {LAYER_NAMES[level]} module {name} imports the "
                             f"{LAYER_NAMES[layer(target)]} module {target}")
        elif level == CORE and top not in sys.stdlib_module_names | CORE_THIRD_PARTY:
            found.append(f"line {line}: the core module {name} imports {target}; the core may "
                         f"use only {', '.join(sorted(CORE_THIRD_PARTY))} and the standard "
                         f"library")
    return found


SOURCES = sorted(PACKAGE.rglob("*.py"))


def test_every_module_is_in_a_layer():
    assert len(SOURCES) > 20
    for path in SOURCES:
        layer(module_name(path))


@pytest.mark.parametrize("path", SOURCES, ids=module_name)
def test_imports_never_run_upward(path):
    found = violations(module_name(path), path.name == "__init__.py", path.read_text())
    assert not found, f"{path.relative_to(PACKAGE.parent)}: " + "; ".join(found)


def test_the_walk_reports_upward_and_foreign_imports():
    source = ("import numpy as np\nfrom . import _checks, vision\n"
              "def late():\n    from .evaluation import grid\n    import cv2\n")
    found = violations("tempjax.strategies", False, source)
    text = "\n".join(found)
    assert "line 1" not in text and "_checks" not in text, found
    assert "line 2" in text and "tempjax.vision" in text, found
    assert "line 4" in text and "tempjax.evaluation" in text, found
    assert "line 5" in text and "imports cv2" in text, found
    assert violations("tempjax.evaluation.grid", False, "import cv2\nfrom ... import x\n") == []
    assert violations("tempjax.datasets", True, "from ..cli import demo\n") != []


def test_importing_tempjax_loads_no_harness():
    code = ("import sys\n"
            "import tempjax, tempjax.models, tempjax.strategies, tempjax.heading, tempjax.repeat\n"
            f"heavy = {HEAVY!r}\n"
            "print(sorted(m for m in sys.modules if any(m == h or m.startswith(h + '.') "
            "for h in heavy)))\n")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                            timeout=300, env={"JAX_PLATFORMS": "cpu", "PATH": "/usr/bin:/bin"})
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "[]", result.stdout


def test_the_harness_loads_on_first_use():
    code = ("import sys, tempjax as tj\n"
            "assert 'tempjax.evaluation' not in sys.modules\n"
            "assert tj.evaluation.navigation is tj.navigation\n"
            "assert 'tempjax.evaluation' in sys.modules\n"
            "try:\n"
            "    tj.no_such_module\n"
            "except AttributeError as error:\n"
            "    print(error)\n")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                            timeout=300, env={"JAX_PLATFORMS": "cpu", "PATH": "/usr/bin:/bin"})
    assert result.returncode == 0, result.stderr
    assert "no attribute 'no_such_module'" in result.stdout
