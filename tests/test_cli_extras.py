"""The README's first command (`pip install '.[all]'`) installs every optional package that the
commands, the benchmarks and the notebooks it documents import; every optional package the code
asks for names the extra that holds it."""
import ast
import importlib.metadata as metadata
import json
import re
import sys
import tomllib
from pathlib import Path

import pytest
from packaging.requirements import Requirement
from packaging.utils import canonicalize_name

from tempjax import _optional

ROOT = Path(__file__).parents[1]
PROJECT = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]


def first_commands() -> list:
    """The lines of the README's first code block."""
    text = (ROOT / "README.md").read_text()
    block = re.search(r"```bash\n(.*?)```", text, re.S)
    assert block, "the README opens with no bash block"
    return block.group(1).strip().splitlines()


def extras_of(words: str) -> set:
    """The tempjax extras of `.[a,b]` or `tempjax[a,b]`, self-references resolved."""
    found, pending = set(), {word.strip() for word in words.split(",")}
    while pending:
        extra = pending.pop()
        assert extra in PROJECT["optional-dependencies"], f"no extra {extra!r} in pyproject.toml"
        found.add(extra)
        for requirement in map(Requirement, PROJECT["optional-dependencies"][extra]):
            if canonicalize_name(requirement.name) == "tempjax":
                pending |= set(requirement.extras) - found
    return found


def distributions(extras: set) -> set:
    """Canonical names of the distributions tempjax with `extras` installs: its own requirements
    from pyproject.toml, theirs from the installed metadata, recursively."""
    wanted = [Requirement(text) for text in PROJECT["dependencies"]]
    for extra in extras:
        wanted += [Requirement(text) for text in PROJECT["optional-dependencies"][extra]
                   if canonicalize_name(Requirement(text).name) != "tempjax"]
    found = set()
    while wanted:
        requirement = wanted.pop()
        name = canonicalize_name(requirement.name)
        key = (name, frozenset(requirement.extras))
        if key in found:
            continue
        found.add(key)
        try:
            requires = metadata.requires(requirement.name) or []
        except metadata.PackageNotFoundError:
            continue  # not installed here: its own dependencies are not known
        for text in requires:
            nested = Requirement(text)
            environment = [{"extra": extra} for extra in requirement.extras] or [{"extra": ""}]
            if nested.marker is None or any(nested.marker.evaluate(env) for env in environment):
                wanted.append(nested)
    return {name for name, _ in found}


def readme_install() -> set:
    install = re.search(r"pip install '\.\[([^\]]+)\]'", first_commands()[0])
    assert install, first_commands()[0]
    return extras_of(install.group(1))


def test_the_first_command_installs_every_extra_and_runs_the_demo():
    assert first_commands()[0].endswith("tempjax demo")
    assert readme_install() == set(PROJECT["optional-dependencies"]) - {"test"}
    second = re.search(r"pip install -e '\.\[([^\]]+)\]'", first_commands()[1])
    assert second and extras_of(second.group(1)) >= readme_install() - {"all"}


def test_the_notebooks_extra_runs_the_notebooks_with_nbconvert_and_widgets():
    names = {canonicalize_name(Requirement(text).name)
             for text in PROJECT["optional-dependencies"]["notebooks"]}
    assert {"nbconvert", "ipywidgets", "nbclient", "ipykernel", "matplotlib"} <= names


def required_modules() -> set:
    """Top-level modules that the package asks for through require(...) or the command line's
    (module, purpose) needs."""
    modules = set()
    for path in (ROOT / "tempjax").rglob("*.py"):
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if (isinstance(node, ast.Call) and getattr(node.func, "id", None) == "require"
                    and node.args and isinstance(node.args[0], ast.Constant)):
                modules.add(node.args[0].value.split(".")[0])
            if (path.parent.name == "cli" and isinstance(node, ast.Tuple) and len(node.elts) == 2
                    and all(isinstance(e, ast.Constant) and isinstance(e.value, str)
                            for e in node.elts)
                    and re.fullmatch(r"[a-z_]+", node.elts[0].value)
                    and " " in node.elts[1].value):  # ("zarr", "a history store")
                modules.add(node.elts[0].value)
    return modules


def test_every_optional_module_names_an_extra_that_installs_it():
    modules = required_modules()
    assert {"matplotlib", "scipy", "tqdm", "zarr", "distributed", "rosbags"} <= modules
    for module in modules | set(_optional.EXTRAS):
        assert module in _optional.EXTRAS, f"{module} is required but names no extra"
        extra = _optional.EXTRAS[module]
        installed = metadata.packages_distributions().get(module, [module])
        assert {canonicalize_name(name) for name in installed} & distributions({extra}), (
            f"the {extra!r} extra does not install {module}")
        assert extra in readme_install()


def imported_modules(sources) -> set:
    modules = set()
    for source, where in sources:
        for node in ast.walk(ast.parse(source, where)):
            if isinstance(node, ast.Import):
                modules |= {alias.name.split(".")[0] for alias in node.names}
            elif isinstance(node, ast.ImportFrom) and node.level == 0:
                modules.add(node.module.split(".")[0])
    return modules - set(sys.stdlib_module_names) - {"tempjax", "benchmarks", "__future__"}


def ros_modules() -> set:
    """The ROS 1 modules that the README installs from Debian packages for the ROS nodes and
    their benchmark (`apt-get install python3-rospy ...`): not pip extras."""
    install = re.search(r"apt-get install ([^`]+)`", " ".join((ROOT / "README.md").read_text()
                                                                .split()))
    assert install, "the README names no Debian packages for the ROS nodes"
    return {word[len("python3-"):].replace("-", "_") for word in install.group(1).split()
            if word.startswith("python3-")}


def notebook_sources():
    for path in sorted((ROOT / "notebooks").glob("*.ipynb")):
        for index, cell in enumerate(json.loads(path.read_text())["cells"]):
            if cell["cell_type"] == "code":
                # Cell magics and shell lines are not Python.
                lines = [line for line in "".join(cell["source"]).splitlines()
                         if not line.lstrip().startswith(("%", "!"))]
                yield "\n".join(lines), f"{path.name} cell {index}"


@pytest.mark.parametrize("what, sources", [
    ("notebooks", notebook_sources),
    ("benchmarks", lambda: ((path.read_text(), str(path))
                            for path in sorted((ROOT / "benchmarks").glob("*.py")))),
])
def test_what_the_readme_runs_imports_only_what_the_first_command_installs(what, sources):
    installed = distributions(readme_install())
    packages = metadata.packages_distributions()
    for module in sorted(imported_modules(sources()) - ros_modules()):
        names = {canonicalize_name(name) for name in packages.get(module, [module])}
        assert names & installed, f"{what} import {module}, which '.[all]' does not install"
