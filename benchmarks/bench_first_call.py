"""First calls: what a new process pays before its first scores, with an empty and a warm cache.

For every registered model (built with its defaults) and both layouts, a fresh Python process with
an empty tempjax cache folder (TEMPJAX_CACHE, which holds JAX's persistent compilation cache), then
a second fresh process with the cache that the first one left, each timing:

- `import`: `import tempjax.models` (JAX, optax and every model module);
- `first`: `tj.fit(model, history)` then `model.predict(state, times)` at 4 times, compilation
  included; `second`: the same on another history of the same shape (every program compiled);
  `compile = first - second`, in wall seconds and in CPU seconds of the process
  (`time.process_time`, all threads), which load on a shared machine changes far less;
- `backend`: the seconds JAX reported spending in XLA's compiler (or loading from the cache) during
  the first call, `trace`: tracing and lowering, and `hits/req`: the programs the persistent cache
  served of those requested;
- `process`: wall and CPU seconds (user + system, `resource.getrusage(RUSAGE_CHILDREN)`) of the
  whole process, start-up and exit included.

Histories: map layout, F features x 32 visits, 50 features per map, 90% of the visits made; event
layout, F features x 32 observations at their own times; states -1/0/+1 at random, unix-second
times over eight weeks. Then `tempjax demo --quiet` (the default route) as a whole process, empty
cache and warm. Each repeat is a new pair of processes with a new empty folder; figures are
medians, every run is in the JSON. The load average is printed with each case.

Run: python -m benchmarks first-call --sizes 1e3 --repeats 3
"""
from __future__ import annotations

import json
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import textwrap
import time

from ._harness import Row, median

STEPS = 32
FEATURES_PER_MAP = 50
QUERIES = 4
LAYOUTS = ("map", "event")
CACHES = ("empty", "warm")
TIMEOUT_S = 1800
# Settings that would make the processes use another cache, or none.
_CACHE_ENVIRONMENT = ("JAX_COMPILATION_CACHE_DIR", "JAX_ENABLE_COMPILATION_CACHE",
                      "TEMPJAX_COMPILATION_CACHE", "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS",
                      "JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES")

# The measured process: argv = model name, layout, features, steps, features per map, queries.
# It prints one JSON line. JAX's monitoring events are recorded from the first call only.
FIRST_CALL = textwrap.dedent("""
    import time
    started, started_cpu = time.perf_counter(), time.process_time()
    import tempjax as tj
    import tempjax.models
    import_s = time.perf_counter() - started
    import_cpu_s = time.process_time() - started_cpu

    import collections, json, sys
    import jax
    import numpy as np
    from tempjax.models import registry

    name, layout = sys.argv[1], sys.argv[2]
    features, steps, per_map, queries = map(int, sys.argv[3:7])
    EPOCH, SPAN = 1_700_000_000, 56 * 86400

    def history(seed):
        rng = np.random.default_rng(seed)
        states = rng.integers(-1, 2, (features, steps), dtype=np.int8)
        if layout == "map":
            maps = max(1, features // per_map)
            times = EPOCH + np.sort(rng.integers(0, SPAN, (maps, steps)), axis=1)
            mask = rng.random((maps, steps)) < 0.9
            mask[:, 0] = True
            feature_map = np.minimum(np.arange(features) // per_map, maps - 1)
            states = np.where(mask[feature_map], states, 0).astype(np.int8)
            return tj.History.from_maps(times, states, feature_map, visit_mask=mask)
        times = EPOCH + np.sort(rng.integers(0, SPAN, (features, steps)), axis=1)
        return tj.History.from_events(times, states)

    recording = [False]
    events = collections.Counter()
    seconds = collections.Counter()
    programs = collections.Counter()

    def on_event(event, **kwargs):
        if recording[0]:
            events[event] += 1

    def on_duration(event, duration, **kwargs):
        if recording[0]:
            seconds[event] += duration
            if event.endswith("backend_compile_duration"):
                programs[kwargs.get("fun_name", "?")] += duration

    jax.monitoring.register_event_listener(on_event)
    jax.monitoring.register_event_duration_secs_listener(on_duration)
    model = registry.build(name)
    query = EPOCH + SPAN + 3600.0 * np.arange(1, queries + 1)
    timings, cpu = [], []
    for seed in (0, 1):
        data = history(seed)
        recording[0] = seed == 0
        start, start_cpu = time.perf_counter(), time.process_time()
        scores = np.asarray(model.predict(tj.fit(model, data), query))
        timings.append(time.perf_counter() - start)
        cpu.append(time.process_time() - start_cpu)
        recording[0] = False
        if not np.isfinite(scores).all():
            raise SystemExit(f"{name} gave non-finite scores")
    print(json.dumps({
        "import_s": import_s, "import_cpu_s": import_cpu_s,
        "first_s": timings[0], "second_s": timings[1],
        "first_cpu_s": cpu[0], "second_cpu_s": cpu[1],
        "trace_s": seconds["/jax/core/compile/jaxpr_trace_duration"]
                   + seconds["/jax/core/compile/jaxpr_to_mlir_module_duration"],
        "backend_s": seconds["/jax/core/compile/backend_compile_duration"],
        "requests": events["/jax/compilation_cache/compile_requests_use_cache"],
        "hits": events["/jax/compilation_cache/cache_hits"],
        "programs": programs.most_common(5)}))
""")


def _environment(cache: str) -> dict:
    environment = {name: value for name, value in os.environ.items()
                   if name not in _CACHE_ENVIRONMENT}
    environment["TEMPJAX_CACHE"] = cache
    return environment


def _run(arguments: list[str], cache: str) -> tuple[float, float, float, str]:
    """(wall seconds, CPU seconds, load average at the start, stdout) of one fresh process."""
    load = os.getloadavg()[0]
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    start = time.perf_counter()
    result = subprocess.run([sys.executable, *arguments], capture_output=True, text=True,
                            env=_environment(cache), timeout=TIMEOUT_S)
    wall = time.perf_counter() - start
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if result.returncode != 0:
        raise RuntimeError(f"{' '.join(arguments[:4])} failed ({result.returncode}):\n"
                           f"{result.stderr[-4000:]}")
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return wall, cpu, load, result.stdout


def _model_runs(name: str, layout: str, features: int, repeats: int) -> dict:
    """{cache: [measurement per repeat]} of one model and layout."""
    arguments = ["-c", FIRST_CALL, name, layout, str(features), str(STEPS),
                 str(FEATURES_PER_MAP), str(QUERIES)]
    runs = {cache: [] for cache in CACHES}
    for _ in range(repeats):
        folder = tempfile.mkdtemp(prefix="tempjax-first-call-")
        try:
            for cache in CACHES:
                wall, cpu, load, out = _run(arguments, folder)
                measured = json.loads(out.strip().splitlines()[-1])
                runs[cache].append({**measured, "wall_s": wall, "cpu_s": cpu, "load": load})
        finally:
            shutil.rmtree(folder, ignore_errors=True)
    return runs


def _demo_runs(repeats: int) -> dict:
    runs = {cache: [] for cache in CACHES}
    for _ in range(repeats):
        folder = tempfile.mkdtemp(prefix="tempjax-first-call-")
        try:
            for cache in CACHES:
                wall, cpu, load, _ = _run(["-m", "tempjax", "demo", "--quiet"], folder)
                runs[cache].append({"wall_s": wall, "cpu_s": cpu, "load": load})
        finally:
            shutil.rmtree(folder, ignore_errors=True)
    return runs


def _summary(runs: list[dict], key: str) -> float:
    return median([run[key] for run in runs])


def _compile(runs: list[dict], clock: str = "") -> float:
    """Median of first - second call seconds (`clock` "_cpu": CPU seconds)."""
    return median([run[f"first{clock}_s"] - run[f"second{clock}_s"] for run in runs])


def _line(case: str, runs: list[dict]) -> tuple:
    def seconds(key):
        return f"{_summary(runs, key):.2f}" if key in runs[0] else "-"

    call = "first_s" in runs[0]
    hits = f"{runs[0]['hits']}/{runs[0]['requests']}" if call else "-"
    return (case, seconds("import_s"), seconds("import_cpu_s"), seconds("first_s"),
            seconds("second_s"), f"{_compile(runs):.2f}" if call else "-",
            f"{_compile(runs, '_cpu'):.2f}" if call else "-", seconds("backend_s"),
            seconds("trace_s"), hits, seconds("wall_s"), seconds("cpu_s"),
            f"{_summary(runs, 'load'):.1f}")


HEADER = ("case", "import s", "import cpu", "first s", "second s", "compile s", "compile cpu",
          "backend s", "trace s", "hits/req", "process s", "process cpu", "load")


def _print_table(lines: list[tuple]) -> None:
    lines = [HEADER, *lines]
    widths = [max(len(line[i]) for line in lines) for i in range(len(HEADER))]
    for line in lines:
        print("  ".join(cell.ljust(w) if i == 0 else cell.rjust(w)
                        for i, (cell, w) in enumerate(zip(line, widths))), flush=True)


def run(sizes, repeats) -> list[Row]:
    from tempjax.cli._names import ROUTE_DEFAULTS
    from tempjax.models import registry

    rows, lines = [], []
    for features in sizes:
        for name in registry.names():
            for layout in LAYOUTS:
                runs = _model_runs(name, layout, features, repeats)
                for cache in CACHES:
                    case = f"{name} {layout} {cache} cache"
                    measured = runs[cache]
                    rows.append(Row(
                        "first-call", case, features, STEPS, _compile(measured),
                        _summary(measured, "second_s"),
                        runs_s=[run["second_s"] for run in measured],
                        notes={"runs": measured, "features_per_map": FEATURES_PER_MAP,
                               "queries": QUERIES, "repeats": repeats}))
                    lines.append(_line(case, measured))
                    # As it goes (a run takes minutes): one line per case on stderr.
                    print("  ".join(lines[-1]), file=sys.stderr, flush=True)
    demo = _demo_runs(repeats)
    features = ROUTE_DEFAULTS["num_maps"] * ROUTE_DEFAULTS["features_per_map"]
    traversals = ROUTE_DEFAULTS["days"] * ROUTE_DEFAULTS["traversals_per_day"]
    for cache in CACHES:
        case = f"tempjax demo {cache} cache"
        measured = demo[cache]
        # The whole process is the run; the compilation is what the empty cache costs beyond
        # the warm one.
        compile_s = (_summary(demo["empty"], "wall_s") - _summary(demo["warm"], "wall_s")
                     if cache == "empty" else 0.0)
        rows.append(Row("first-call", case, features, traversals, compile_s,
                        _summary(measured, "wall_s"), runs_s=[run["wall_s"] for run in measured],
                        notes={"runs": measured, "repeats": repeats}))
        lines.append(_line(case, measured))
    print(f"\nfirst calls (medians of {repeats} runs; a new process per run, python "
          f"{sys.version.split()[0]}, {os.cpu_count()} CPUs)", flush=True)
    _print_table(lines)
    print(flush=True)
    return rows
