"""Output folders written all or nothing: staged beside their destination, renamed into place."""
from __future__ import annotations

import contextlib
import glob
import os
import shutil
import time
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
    remove_stale(out)
    # The writer's process id in the name tells a later run whether the writer is gone.
    tag = f"{os.getpid()}-{uuid.uuid4().hex[:12]}"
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


_UNNAMED_STALE_AFTER = 86400.0  # seconds


def remove_stale(out) -> None:
    """Remove the staging folders beside `out` left by runs that were killed (their process is
    gone); those of running processes are left alone."""
    out = Path(out)
    if not out.parent.is_dir():
        return
    for kind in ("partial", "previous"):
        for folder in out.parent.glob(f".{glob.escape(out.name)}.{kind}-*"):
            tag = folder.name.rsplit(f".{kind}-", 1)[1]
            pid, _, rest = tag.partition("-")
            if not folder.is_dir():
                continue
            if rest and pid.isdigit():
                stale = not _running(int(pid))
            else:  # named without the writer's process id: stale after a day
                stale = time.time() - folder.stat().st_mtime > _UNNAMED_STALE_AFTER
            if stale:
                shutil.rmtree(folder, ignore_errors=True)


def _running(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except (ProcessLookupError, OverflowError):
        return False
    except PermissionError:  # another user's process
        return True
    return True
