"""Out of core: a history store scored on a local Dask cluster against the in-memory path.

History: map layout, F features x 128 visits, 200 features per map (bench_counting's histories),
written to a store (zarr v3, blocks of 65536 slots by VISIT_CHUNK visits, states uncompressed).
Per size and model (FreMEn order 2, sliding average tau = 12 h):

- `in-memory`: `tj.fit(model, history)` + `model.predict(state, t)` in this process (all cores);
- `dask N workers`: `tj.distributed.fit_predict(route, model, t, out=...)` on a LocalCluster of N
  worker processes of one thread (N = 1, 2), its client and scheduler in a fresh process of their
  own (this one holds the in-memory history), after a warm-up run that compiles the kernels on
  every worker; its scores are checked against the in-memory ones.
- `append`: `route.append` of one traversal to a route of 1e6 features (median of >= 3), with
  visit chunks of 16 and of VISIT_CHUNK.
- `saved states`: on a route of 1e6 features and one worker, the sliding average's
  `fit_predict(..., states=)` fitting all visits and saving the states, then after each appended
  traversal the call that updates the saved states with it only (after a warm-up of each).

Throughput: features x visits per second of wall time. Per core: the in-memory path's over the
cores its process kept busy (CPU seconds / wall seconds), the Dask path's over its worker
processes; `cpu_ratio_to_in_memory` compares features x visits per CPU second of the workers
with those of the in-memory process (what the load of other processes changes least).
Notes give the peak RSS (VmHWM) of this process, of the client + scheduler process and of every
worker (while scoring, after the warm-up; and with the warm-up's compilation), the states'
bytes, and the split of one task's work between reading its blocks (zarr I/O), fitting +
predicting, and writing its scores, next to the cluster's own overhead (wall x
workers - task compute) and the pickled size of a task's arguments.

Run: python -m benchmarks scale --sizes 1e7 --repeats 1
"""
from __future__ import annotations

import json
import os
import pickle
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

import tempjax as tj

from ._harness import Row, median
from .bench_counting import EPOCH, STEPS, make_history

BLOCK = 1 << 16
VISIT_CHUNK = 64  # 2 chunks of states per block read instead of 8: each chunk costs ~1 ms of CPU
COMPRESS = False  # raw int8 chunks: about twice as fast to read here as zstd, 4x the bytes
MODELS = {"fremen(order=2)": lambda: tj.models.fremen(order=2),
          "sliding_average(tau=43200)": lambda: tj.models.sliding_average(43200.0)}
WORKERS = (1, 2)
APPEND_FEATURES = 10**6
# FreMEn's in-memory fit of 1e7 x 128 needs more than the memory of this machine, and its Dask
# path is bound by its compute (a fixed cost per feature x visit): both run at 1e6.
SIZE_LIMIT = {"fremen(order=2)": 10**6}


def run(sizes, repeats) -> list[Row]:
    rows = []
    folder = Path(tempfile.mkdtemp(prefix="tempjax-scale-"))
    try:
        for features in sizes:
            rows += _size(features, repeats, folder / f"{features}")
        for chunk in sorted({16, VISIT_CHUNK}):
            rows.append(_append(folder / f"append-{chunk}.zarr", APPEND_FEATURES, repeats, chunk))
        rows += _saved_states(folder / "update", APPEND_FEATURES, repeats)
    finally:
        shutil.rmtree(folder, ignore_errors=True)
    return rows


def _size(features: int, repeats: int, folder: Path) -> list[Row]:
    folder.mkdir(parents=True)
    rows, routes, expected = [], {}, {}
    for name, build in MODELS.items():
        model = build()
        size = min(features, SIZE_LIMIT.get(name, features))
        history, arrays = make_history(size)
        query = float(arrays[0].max() + 3600)
        url = folder / f"fleet-{size}.zarr"
        if size not in routes:
            start = time.perf_counter()
            tj.store.open(url, mode="w").create("route", history, block_features=BLOCK,
                                                visit_chunk=VISIT_CHUNK, compress=COMPRESS)
            routes[size] = (str(url), time.perf_counter() - start, history.states.nbytes)
        np.asarray(model.predict(tj.fit(model, history), query))  # compiles
        seconds, cpu = [], []
        for _ in range(repeats):
            start, used = time.perf_counter(), time.process_time()
            scores = np.asarray(model.predict(tj.fit(model, history), query))
            seconds.append(time.perf_counter() - start)
            cpu.append(time.process_time() - used)
        expected[name] = folder / f"expected-{len(expected)}.npy"
        np.save(expected[name], scores)
        del history, arrays, scores
        url, write_s, states_bytes = routes[size]
        notes = {"steps": STEPS, "states_bytes": states_bytes, "block_features": BLOCK,
                 "visit_chunk": VISIT_CHUNK, "compressed": COMPRESS, "store_write_s": write_s,
                 "cpu_s": median(cpu), "cores_used": median(cpu) / median(seconds),
                 "peak_rss": _peak_rss(), "query": query, "url": url}
        rows.append(Row("scale", f"{name} in-memory", size, STEPS, 0.0, median(seconds),
                        None, seconds, [], notes))
    for row in list(rows):
        name = row.case.split(" in-memory")[0]
        notes = row.notes
        route = tj.store.open(notes["url"])["route"]
        split = _one_task(route, MODELS[name](), notes["query"], folder)
        for workers in WORKERS:
            result = _dask_in_a_process(notes["url"], name, notes["query"], workers, repeats,
                                        folder / f"scores-{workers}.zarr", expected[name])
            wall = median(result["seconds"])
            in_memory_per_core = row.throughput / notes["cores_used"]
            throughput = row.features * STEPS / wall
            worker_cpu = median(result["worker_cpu_s"])
            dask_notes = dict(
                {key: notes[key] for key in ("steps", "states_bytes", "block_features",
                                             "visit_chunk", "compressed")},
                workers=workers, **{key: value for key, value in result.items()
                                    if key not in ("seconds",)},
                cluster_overhead_s=wall * workers - median(result["task_compute_s"]),
                ratio_per_core=throughput / workers / in_memory_per_core,
                cpu_ratio_to_in_memory=notes["cpu_s"] / worker_cpu,
                quarter_of_states_bytes=notes["states_bytes"] / 4, **split)
            rows.append(Row("scale", f"{name} dask {workers} worker(s)", row.features, STEPS,
                            0.0, wall, None, result["seconds"], [], dask_notes))
    return rows


def _dask_in_a_process(url, name, query, workers, repeats, out, expected) -> dict:
    """`_dask` in a fresh Python process (client and scheduler), its results as a dict."""
    arguments = json.dumps([url, name, query, workers, repeats, str(out), str(expected)])
    code = ("import json; from benchmarks.bench_scale import _dask; "
            f"_dask(*json.loads({arguments!r}))")
    root = Path(__file__).resolve().parents[1]
    done = subprocess.run([sys.executable, "-c", code], cwd=root, capture_output=True,
                          text=True, check=False)
    if done.returncode != 0:
        raise RuntimeError(f"the Dask run failed:\n{done.stderr[-4000:]}")
    return json.loads(done.stdout.strip().splitlines()[-1])


def _dask(url, name, query, workers, repeats, out, expected) -> None:
    """Time fit_predict on a LocalCluster of `workers` processes; prints a JSON line."""
    import distributed

    route = tj.store.open(url)["route"]
    model = MODELS[name]()
    with distributed.LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                                  dashboard_address=None) as cluster, \
            distributed.Client(cluster) as client:
        imported = client.run(_imported_rss)
        tj.distributed.fit_predict(route, model, query, out=out, client=client)  # compiles
        compiling = client.run(_peak_rss)
        client.run(_reset_peak)
        seconds, compute, worker_cpu, tasks = [], [], [], 0
        for _ in range(repeats):
            used = client.run(time.process_time)
            with distributed.get_task_stream(client) as stream:
                start = time.perf_counter()
                tj.distributed.fit_predict(route, model, query, out=out, client=client)
                seconds.append(time.perf_counter() - start)
            after = client.run(time.process_time)
            worker_cpu.append(sum(after[worker] - used[worker] for worker in after))
            compute.append(sum(part["stop"] - part["start"] for task in stream.data
                               for part in task["startstops"] if part["action"] == "compute"))
            tasks = len(stream.data)
        scores, _ = tj.distributed.read_scores(out)
        identical = bool(np.array_equal(scores[:, 0], np.load(expected)))
        peaks = client.run(_peak_rss)
    print(json.dumps({"seconds": seconds, "task_compute_s": compute, "worker_cpu_s": worker_cpu,
                      "tasks": tasks, "identical": identical,
                      "worker_peak_rss": sorted(peaks.values()),
                      "worker_peak_rss_with_compilation": sorted(compiling.values()),
                      "worker_rss_after_import": sorted(imported.values()),
                      "client_scheduler_peak_rss": _peak_rss()}))


def _one_task(route, model, query, folder) -> dict:
    """Seconds of the first task's read, fit + predict and write, in this process."""
    import zarr

    from tempjax.distributed import blocks, scoring

    fit_features = scoring.default_fit_features(model)
    stop = min(route.num_blocks, scoring.blocks_per_task(fit_features, route.block_features))
    units = blocks.units(route, 0, stop, fit_features)

    def read():
        return [route.read_slots(unit.runs, unit.rows)[0] for unit in units]

    def compute(histories):
        return [np.asarray(model.predict(tj.fit(model, history), query)) for history in histories]

    compute(read())  # compiles
    start = time.perf_counter()
    histories = read()
    read_s = time.perf_counter() - start
    start = time.perf_counter()
    scores = np.concatenate(compute(histories))[:, None]
    compute_s = time.perf_counter() - start
    out = zarr.open_group(store=str(folder / "one.zarr"), mode="w")
    array = out.create_array("scores", shape=scores.shape, dtype="float32",
                             chunks=(BLOCK, 1), compressors=None)
    start = time.perf_counter()
    blocks._write([(array, scores)], slice(0, len(scores)))
    write_s = time.perf_counter() - start
    job = blocks.Job(route.store_url, None, route.name, route.num_steps, model.name,
                     dict(model.params), np.array([query]), "out", None, None, None,
                     fit_features, "token")
    start = time.perf_counter()
    pickled = pickle.dumps(job)
    pickle.loads(pickled)
    pickle_s = time.perf_counter() - start
    return {"task_blocks": stop, "task_fit_calls": len(units), "task_features": len(scores),
            "task_read_s": read_s, "task_fit_predict_s": compute_s, "task_write_s": write_s,
            "task_pickle_s": pickle_s, "task_pickled_bytes": len(pickled),
            "fit_features": fit_features}


def _append(url, features: int, repeats: int, visit_chunk: int) -> Row:
    """Latency of appending one traversal to a route of `features` features."""
    writable = tj.store.open(url, mode="w").create("route", make_history(features)[0],
                                                   block_features=BLOCK, compress=COMPRESS,
                                                   visit_chunk=visit_chunk)
    rng = np.random.default_rng(1)
    seconds = []
    for step in range(max(repeats, 3)):
        times = EPOCH + 60 * 86400 + step * 3600 + rng.integers(0, 600, writable.num_maps)
        states = rng.integers(-1, 2, writable.num_features).astype(np.int8)
        start = time.perf_counter()
        writable.append(times, states)
        seconds.append(time.perf_counter() - start)
    return Row("scale", f"append one traversal (visit chunks of {visit_chunk})",
               writable.num_features, 1, 0.0, median(seconds), None, seconds, [],
               {"visit_chunk": visit_chunk})


def _saved_states(folder: Path, features: int, repeats: int) -> list[Row]:
    """Seconds of fit_predict fitting and saving states, and of it updating them with one
    appended traversal."""
    import distributed

    history, arrays = make_history(features)
    url = folder / "fleet.zarr"
    tj.store.open(url, mode="w").create("route", history, block_features=BLOCK,
                                        visit_chunk=VISIT_CHUNK, compress=COMPRESS)
    del history
    model = MODELS["sliding_average(tau=43200)"]()
    rng = np.random.default_rng(2)
    query = float(arrays[0].max() + 86400 * 30)
    num_maps = len(arrays[0])

    def score(states):
        route = tj.store.open(url)["route"]
        start = time.perf_counter()
        tj.distributed.fit_predict(route, model, query, out=folder / "scores.zarr",
                                   client=client, states=folder / states)
        return time.perf_counter() - start

    def append(step):
        times = EPOCH + 60 * 86400 + step * 3600 + rng.integers(0, 600, num_maps)
        states = rng.integers(-1, 2, features).astype(np.int8)
        tj.store.open(url, mode="r+")["route"].append(times, states)

    with distributed.LocalCluster(n_workers=1, threads_per_worker=1, processes=True,
                                  dashboard_address=None) as cluster, \
            distributed.Client(cluster) as client:
        score("warm.zarr")
        fits = [score("timed.zarr")]
        append(0)
        score("warm.zarr")
        updates = []
        for step in range(max(repeats, 3)):
            updates.append(score("timed.zarr"))
            append(step + 1)
    notes = {"workers": 1, "visit_chunk": VISIT_CHUNK}
    return [Row("scale", "saved states: fit and save (sliding average)", features, STEPS, 0.0,
                median(fits), None, fits, [], notes),
            Row("scale", "saved states: update with one traversal (sliding average)", features,
                1, 0.0, median(updates), None, updates, [], notes)]


def _imported_rss() -> int:
    """Resident bytes of a worker once tempjax and jax are imported, before any task."""
    import tempjax  # noqa: F401

    return _status("VmRSS")


def _reset_peak() -> None:
    """Start this process's VmHWM again from its present RSS (Linux: clear_refs 5)."""
    with open(f"/proc/{os.getpid()}/clear_refs", "w") as refs:
        refs.write("5")


def _peak_rss() -> int:
    """Peak resident bytes of this process (VmHWM)."""
    return _status("VmHWM")


def _status(field: str) -> int:
    with open(f"/proc/{os.getpid()}/status") as status:
        for line in status:
            if line.startswith(field + ":"):
                return int(line.split()[1]) * 1024
    return 0
