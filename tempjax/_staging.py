"""Output folders written all or nothing: staged beside their destination, renamed into place."""
from __future__ import annotations

import contextlib
import shutil
import uuid
from pathlib import Path


@contextlib.contextmanager
def staged_folder(out, marker: str, what: str = "an earlier output"):
    """A fresh folder beside `out` to write into; on success it becomes `out`, on any error it is
    removed and `out` is left as it was. An existing `out` must be empty or hold `marker` (the file
    that marks `what`, which may be replaced)."""
    out = Path(out)
    check_out(out, marker, what)
    out.parent.mkdir(parents=True, exist_ok=True)
    tag = uuid.uuid4().hex[:12]
    staging = out.with_name(f".{out.name}.partial-{tag}")
    staging.mkdir()
    try:
        yield staging
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    previous = None
    if out.exists():
        previous = out.with_name(f".{out.name}.previous-{tag}")
        out.rename(previous)
    staging.rename(out)
    if previous is not None:
        shutil.rmtree(previous, ignore_errors=True)


def check_out(out, marker: str, what: str = "an earlier output") -> None:
    """Raise ValueError unless `out` is absent, an empty folder or holds `marker`."""
    out = Path(out)
    if out.exists():
        if not out.is_dir():
            raise ValueError(f"{out} exists and is not a folder")
        if any(out.iterdir()) and not (out / marker).is_file():
            raise ValueError(f"{out} is a non-empty folder that is not {what} (it has no "
                             f"{marker}); choose another --out")
