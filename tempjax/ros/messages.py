"""stroll_bearnav's messages (Feature, FeatureArray, NavigationInfo) as Python classes.

The `.msg` files shipped in `tempjax/ros/msg` copy stroll_bearnav's field for field and keep its
package name, so the generated classes have the same md5sums and the node talks to stroll_bearnav's
navigator unchanged. The classes are generated with genpy (Debian: python3-genpy) at first use into
the tempjax cache folder, one entry per content of the definitions; an entry that does not import,
or whose files differ from what its manifest recorded, is generated again.
"""
from __future__ import annotations

import hashlib
import importlib
import json
import os
import shutil
import sys
import tempfile
from pathlib import Path

from .._cache import check_private, default_cache_folder
from . import environment

PACKAGE = "stroll_bearnav"
MESSAGES = ("Feature", "FeatureArray", "NavigationInfo")
DEFINITIONS = Path(__file__).with_name("msg")
_MANIFEST = "manifest.json"


def message_module(cache=None):
    """The module `stroll_bearnav.msg` with Feature, FeatureArray and NavigationInfo; generated
    into `cache` (default: the tempjax cache folder) when missing or damaged."""
    environment.require_ros("the stroll_bearnav messages")
    loaded = sys.modules.get(f"{PACKAGE}.msg")
    if loaded is not None and all(hasattr(loaded, name) for name in MESSAGES):
        return loaded
    entry = _entry(cache)
    if not _intact(entry):
        _generate(entry)
    return _import(entry)


def _entry(cache) -> Path:
    digest = hashlib.sha256()
    for name in MESSAGES:
        digest.update(name.encode())
        digest.update((DEFINITIONS / f"{name}.msg").read_bytes())
    digest.update(environment.header_definition().read_bytes())
    import genpy
    digest.update(getattr(genpy, "__version__", "").encode())
    folder = Path(cache) if cache is not None else default_cache_folder()
    return folder / "ros_messages" / digest.hexdigest()[:24]


def _intact(entry: Path) -> bool:
    try:
        recorded = json.loads((entry / _MANIFEST).read_text())
        return all(hashlib.sha256((entry / name).read_bytes()).hexdigest() == digest
                   for name, digest in recorded.items()) and len(recorded) == len(MESSAGES) + 2
    except (OSError, ValueError, TypeError, AttributeError):
        return False


def _generate(entry: Path) -> None:
    from genpy.generate_initpy import write_modules
    from genpy.generator import MsgGenerator

    entry.parent.mkdir(parents=True, exist_ok=True)
    # Generated beside the entry and renamed into place, so that a process importing at the same
    # time never sees half an entry.
    staging = Path(tempfile.mkdtemp(dir=entry.parent, prefix=".partial-"))
    try:
        out = staging / PACKAGE / "msg"
        search_path = {PACKAGE: [str(DEFINITIONS)],
                       "std_msgs": [str(environment.header_definition().parent)]}
        files = [str(DEFINITIONS / f"{name}.msg") for name in MESSAGES]
        if MsgGenerator().generate_messages(PACKAGE, files, str(out), search_path) != 0:
            raise RuntimeError(f"genpy could not generate the messages of {DEFINITIONS}")
        write_modules(str(out))
        (staging / PACKAGE / "__init__.py").write_text("")
        names = [f"{PACKAGE}/msg/_{name}.py" for name in MESSAGES]
        names += [f"{PACKAGE}/msg/__init__.py", f"{PACKAGE}/__init__.py"]
        manifest = {name: hashlib.sha256((staging / name).read_bytes()).hexdigest()
                    for name in names}
        (staging / _MANIFEST).write_text(json.dumps(manifest, indent=1))
        shutil.rmtree(entry, ignore_errors=True)
        try:
            os.replace(staging, entry)
        except OSError:
            if not _intact(entry):  # another process won the race only if its entry is whole
                raise
    finally:
        shutil.rmtree(staging, ignore_errors=True)


def _import(entry: Path):
    # The entry is Python code run in this process: only from a folder no one else can write.
    check_private(entry)
    path = str(entry)
    if path not in sys.path:
        sys.path.insert(0, path)
    importlib.invalidate_caches()
    # First on the path, so that tempjax's definitions are the ones imported.
    return importlib.import_module(f"{PACKAGE}.msg")
