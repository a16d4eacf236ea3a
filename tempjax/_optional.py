"""Optional dependencies, with a message naming the extra that provides each."""
from __future__ import annotations

import importlib

EXTRAS = {"tqdm": "progress", "matplotlib": "plot", "scipy": "stats", "rosbags": "ros",
          "nbclient": "notebooks", "nbformat": "notebooks", "zarr": "scale", "dask": "scale",
          "distributed": "scale"}


def require(module: str, purpose: str):
    """Import `module` or raise ImportError naming the tempjax extra to install."""
    try:
        return importlib.import_module(module)
    except ImportError:
        top = module.split(".")[0]
        extra = EXTRAS.get(top, "all")
        raise ImportError(f"{purpose} needs the optional package '{top}': "
                          f"pip install 'tempjax[{extra}]'") from None
