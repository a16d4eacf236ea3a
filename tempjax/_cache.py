"""Where tempjax keeps files it can recompute (image features, compiled CPU kernels)."""
from __future__ import annotations

import os
from pathlib import Path


def default_cache_folder() -> Path:
    """$TEMPJAX_CACHE, else $XDG_CACHE_HOME/tempjax, else ~/.cache/tempjax."""
    configured = os.environ.get("TEMPJAX_CACHE")
    if configured:
        return Path(configured)
    base = os.environ.get("XDG_CACHE_HOME")
    return (Path(base) if base else Path.home() / ".cache") / "tempjax"
