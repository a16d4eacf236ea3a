import os
import tempfile
from pathlib import Path

import jax
import pytest

ROOT = Path(__file__).resolve().parents[1]


def data_dir() -> Path:
    """The third-party data: $TEMPJAX_DATA, else ../shared/data beside the project."""
    configured = os.environ.get("TEMPJAX_DATA")
    return Path(configured) if configured else ROOT.parent / "shared" / "data"


def reference_dir() -> Path:
    """Outputs of the original implementations: $TEMPJAX_REFERENCE, else ../shared/reference."""
    configured = os.environ.get("TEMPJAX_REFERENCE")
    return Path(configured) if configured else ROOT.parent / "shared" / "reference"


@pytest.fixture
def data():
    path = data_dir()
    if not path.is_dir():
        pytest.skip(f"the shared data set is not at {path} (set TEMPJAX_DATA to its folder)")
    return path


@pytest.fixture
def reference():
    path = reference_dir()
    if not path.is_dir():
        pytest.skip(f"the reference outputs are not at {path} (set TEMPJAX_REFERENCE)")
    return path


def pytest_configure(config):
    # One persistent compilation cache for the whole run, shared by the pytest-xdist workers (they
    # compile the same model kernels, and XLA compiles take most of the suite's time) and by later
    # runs. JAX keys entries by jax, jaxlib, flags and platform, and recompiles an unreadable one.
    folder = os.environ.get("TEMPJAX_TEST_JAX_CACHE") or str(
        Path(tempfile.gettempdir()) / f"tempjax-tests-{os.getuid()}" / "jax")
    jax.config.update("jax_compilation_cache_dir", folder)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.2)
