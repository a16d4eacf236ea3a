"""JAX's persistent compilation cache in tempjax's cache folder: each case runs `import tempjax` in
a fresh process (the cache is chosen once per process, before its first compilation)."""
import json
import os
import subprocess
import sys
import textwrap

import pytest

# A first fit and predict, reporting the compilations it asked for and those the cache served
# (JAX's monitoring events), the cache folder tempjax chose, and the scores. JAX is loaded first,
# so that tempjax finds it loaded (TEMPJAX_FIRST: after tempjax, which then sets its options
# through JAX's environment variables).
FIT_AND_PREDICT = textwrap.dedent("""
    import collections, json, os, sys, warnings
    warnings.simplefilter("always")
    if os.environ.get("TEMPJAX_FIRST"):
        import tempjax
    import jax
    events = collections.Counter()
    jax.monitoring.register_event_listener(lambda event, *args, **kwargs: events.update([event]))
    with warnings.catch_warnings(record=True) as caught:
        import numpy as np
        import tempjax as tj
        history = tj.History.from_maps([[0.0, 3600.0, 7200.0]], [[1, 0, 1], [1, 1, -1]], [0, 0])
        model = tj.models.sliding_average(3600.0)
        scores = np.asarray(model.predict(tj.fit(model, history), [9000.0, 12600.0]))
    print(json.dumps({
        "folder": jax.config.jax_compilation_cache_dir,
        "requests": events["/jax/compilation_cache/compile_requests_use_cache"],
        "hits": events["/jax/compilation_cache/cache_hits"],
        "scores": scores.tolist(),
        "warnings": [str(warning.message) for warning in caught]}))
""")


def run(code, cache, **environment):
    env = {"PATH": os.environ.get("PATH", "/usr/bin:/bin"), "JAX_PLATFORMS": "cpu",
           "HOME": str(cache / "home"), "TEMPJAX_CACHE": str(cache / "tempjax"), **environment}
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                            timeout=300, env=env)
    assert result.returncode == 0, result.stderr
    return json.loads(result.stdout.strip().splitlines()[-1])


@pytest.fixture
def cache(tmp_path):
    (tmp_path / "home").mkdir()
    return tmp_path


def entries(folder):
    return sorted(path for path in folder.iterdir() if path.is_file())


@pytest.mark.parametrize("first", ["jax", "tempjax"])
def test_a_second_process_compiles_nothing(cache, first):
    environment = {"TEMPJAX_FIRST": "1"} if first == "tempjax" else {}
    first = run(FIT_AND_PREDICT, cache, **environment)
    folder = cache / "tempjax" / "xla"
    assert first["folder"] == str(folder)
    assert first["requests"] > 0 and first["warnings"] == []
    assert entries(folder), "no program was written to the cache"
    assert oct(folder.stat().st_mode & 0o777) == oct(0o700)
    second = run(FIT_AND_PREDICT, cache, **environment)
    assert second["requests"] == first["requests"]
    assert second["hits"] == second["requests"], second
    assert second["scores"] == first["scores"]


def test_a_fresh_home_gets_a_cache(cache):
    # No ~/.cache yet (a new user, a fresh container): the folders are made.
    result = run(FIT_AND_PREDICT, cache, TEMPJAX_CACHE="")
    folder = cache / "home" / ".cache" / "tempjax" / "xla"
    assert result["folder"] == str(folder) and result["warnings"] == []
    assert entries(folder)
    assert oct(folder.parent.stat().st_mode & 0o777) == oct(0o700)


def test_a_damaged_entry_is_compiled_again(cache):
    first = run(FIT_AND_PREDICT, cache)
    for path in entries(cache / "tempjax" / "xla"):
        size = path.stat().st_size
        with open(path, "r+b") as file:
            file.truncate(size // 2)
    second = run(FIT_AND_PREDICT, cache)
    assert second["scores"] == first["scores"]
    assert second["hits"] < second["requests"], second
    assert any("persistent compilation cache" in text for text in second["warnings"]), second


@pytest.mark.parametrize("value", ["0", ""])
def test_opting_out(cache, value):
    result = run(FIT_AND_PREDICT, cache, TEMPJAX_COMPILATION_CACHE=value)
    assert result["folder"] is None
    assert result["hits"] == 0 and result["warnings"] == []
    assert not (cache / "tempjax" / "xla").exists()


def test_the_users_own_cache_is_left_alone(cache):
    own = cache / "mine"
    result = run(FIT_AND_PREDICT, cache, JAX_COMPILATION_CACHE_DIR=str(own))
    assert result["folder"] == str(own)
    assert not (cache / "tempjax" / "xla").exists()


@pytest.mark.skipif(not hasattr(os, "getuid"), reason="POSIX permissions")
def test_a_folder_other_users_can_write_is_not_used(cache):
    shared = cache / "tempjax"
    shared.mkdir()
    shared.chmod(0o777)
    result = run(FIT_AND_PREDICT, cache)
    assert result["folder"] is None
    assert result["hits"] == 0
    assert len(result["warnings"]) == 1, result["warnings"]
    assert "without JAX's persistent compilation cache" in result["warnings"][0]
    assert "can be written by other users" in result["warnings"][0]
    assert not (shared / "xla").exists() or not entries(shared / "xla")
