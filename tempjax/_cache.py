"""Where tempjax keeps files it can recompute (image features, compiled CPU kernels)."""
from __future__ import annotations

import os
import stat
from pathlib import Path


def default_cache_folder() -> Path:
    """$TEMPJAX_CACHE, else $XDG_CACHE_HOME/tempjax, else ~/.cache/tempjax."""
    configured = os.environ.get("TEMPJAX_CACHE")
    if configured:
        return Path(configured)
    base = os.environ.get("XDG_CACHE_HOME")
    return (Path(base) if base else Path.home() / ".cache") / "tempjax"


def check_private(folder) -> Path:
    """`folder` (and every folder above it up to the first one not in the cache folder) if only
    the caller can write it; a ValueError naming the folder otherwise. Code (a module, a library)
    may be loaded from the cache only after this: from a folder another user can write, it would
    run that user's code in the caller's process."""
    folder = Path(folder)
    root = default_cache_folder()
    current = folder
    while True:
        info = current.stat()
        if hasattr(os, "getuid") and info.st_uid != os.getuid():
            raise ValueError(f"{current} is owned by another user (uid {info.st_uid}); tempjax "
                             "loads no code from it")
        if info.st_mode & (stat.S_IWGRP | stat.S_IWOTH):
            raise ValueError(f"{current} can be written by other users (mode "
                             f"{stat.S_IMODE(info.st_mode):o}); tempjax loads no code from it")
        if current == root or root not in current.parents or current.parent == current:
            return folder
        current = current.parent
