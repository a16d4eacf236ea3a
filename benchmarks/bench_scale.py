"""Out of core: a history store scored on a local Dask cluster against the in-memory path.

History: map layout, F features x 128 visits, 200 features per map (bench_counting's histories),
written to a store (zarr v3, blocks of 65536 slots by 16 visits, states uncompressed). Per size
and model (FreMEn order 2, sliding average tau = 12 h):

- `in-memory`: `tj.fit(model, history)` + `model.predict(state, t)` in this process (all cores);
- `dask N workers`: `tj.distributed.fit_predict(route, model, t, out=...)` on a LocalCluster of N
  worker processes of one thread (N = 1, 2), after a warm-up run that compiles the kernels on every
  worker; its scores are checked against the in-memory ones.
- `append`: `route.append` of one traversal to a route of 1e6 features (median of >= 3).

Notes give peak RSS of this process and of every worker (ru_maxrss), the states' bytes, and the
split of one block's work between reading it (zarr I/O and decompression), fitting + predicting,
and writing its scores, next to the cluster's per-task overhead (wall x workers - task compute)
and the pickled size of a task's arguments. Throughput: features x visits per second.

Run: python -m benchmarks scale --sizes 1e7 --repeats 1
"""
from __future__ import annotations

import pickle
import resource
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

import tempjax as tj

from ._harness import Row, median
from .bench_counting import EPOCH, STEPS, make_history

BLOCK = 1 << 16
COMPRESS = False  # raw int8 chunks: about twice as fast to read here as zstd, 4x the bytes
MODELS = {"fremen(order=2)": lambda: tj.models.fremen(order=2),
          "sliding_average(tau=43200)": lambda: tj.models.sliding_average(43200.0)}
WORKERS = (1, 2)
APPEND_FEATURES = 10**6
# FreMEn's in-memory fit of 1e7 x 128 needs more than the 18 GB this machine could give it: the
# in-memory reference runs at 1e6 (throughput per feature x visit compared).
IN_MEMORY_LIMIT = {"fremen(order=2)": 10**6}


def run(sizes, repeats) -> list[Row]:
    rows = []
    folder = Path(tempfile.mkdtemp(prefix="tempjax-scale-"))
    try:
        for features in sizes:
            rows += _size(features, repeats, folder / f"{features}")
        rows.append(_append(folder / "append.zarr", APPEND_FEATURES, repeats))
    finally:
        shutil.rmtree(folder, ignore_errors=True)
    return rows


def _size(features: int, repeats: int, folder: Path) -> list[Row]:
    history, arrays = make_history(features)
    query = float(arrays[0].max() + 3600)
    states_bytes = history.states.nbytes
    start = time.perf_counter()
    route = tj.store.open(folder / "fleet.zarr", mode="w").create(
        "route", history, block_features=BLOCK, compress=COMPRESS)
    write_s = time.perf_counter() - start
    # The warm-up route: a first and a last block of the shapes of the route's, so that every
    # worker has compiled the kernels of both before the timed runs.
    index = route.feature_index()
    last = int((index[route.block_slots(route.num_blocks - 1)] >= 0).sum())
    first = int((index[route.block_slots(0)] >= 0).sum())
    warm = tj.store.open(folder / "warm.zarr", mode="w").create(
        "route", make_history(first + last if route.num_blocks > 1 else first)[0],
        block_features=BLOCK)
    base = {"steps": STEPS, "states_bytes": states_bytes, "block_features": BLOCK,
            "compressed": COMPRESS,
            "blocks": route.num_blocks, "store_write_s": write_s}
    rows, expected = [], {}
    for name, build in MODELS.items():
        model = build()
        size = min(features, IN_MEMORY_LIMIT.get(name, features))
        data = history if size == features else make_history(size)[0]
        np.asarray(model.predict(tj.fit(model, data), query))  # compiles
        seconds = []
        for _ in range(repeats):
            start = time.perf_counter()
            scores = np.asarray(model.predict(tj.fit(model, data), query))
            seconds.append(time.perf_counter() - start)
        if size == features:
            expected[name] = scores
        del data, scores
        rows.append(Row("scale", f"{name} in-memory", size, STEPS, 0.0, median(seconds),
                        None, seconds, [], dict(base, peak_rss=_peak_rss())))
    breakdown, first_block = {}, {}
    for name, build in MODELS.items():
        breakdown[name], first_block[name] = _one_block(route, build(), query, folder)
    main_peak = _peak_rss()
    del history, arrays
    for workers in WORKERS:
        rows += _dask(route, warm, workers, query, expected, first_block, repeats, folder, base,
                      breakdown, main_peak)
    in_memory = {row.case.split(" in-memory")[0]: row for row in rows if "in-memory" in row.case}
    for row in rows:
        if "dask" in row.case:
            reference = in_memory[row.case.split(" dask")[0]]
            row.notes["ratio_to_in_memory"] = row.throughput / reference.throughput
    return rows


def _dask(route, warm, workers, query, expected, first_block, repeats, folder, base, breakdown,
          main_peak):
    import distributed

    rows = []
    with distributed.LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                                  dashboard_address=None) as cluster, \
            distributed.Client(cluster) as client:
        imported = client.run(_imported_rss)
        for name, build in MODELS.items():
            model = build()
            out = folder / f"scores-{workers}.zarr"
            tj.distributed.fit_predict(warm, model, query, out=out, client=client)
            seconds, compute = [], []
            for _ in range(repeats):
                with distributed.get_task_stream(client) as stream:
                    start = time.perf_counter()
                    tj.distributed.fit_predict(route, model, query, out=out, client=client)
                    seconds.append(time.perf_counter() - start)
                compute.append(sum(part["stop"] - part["start"] for task in stream.data
                                   for part in task["startstops"] if part["action"] == "compute"))
            scores, _ = tj.distributed.read_scores(out)
            features, block_scores = first_block[name]
            identical = bool(np.array_equal(scores[features, 0], block_scores))
            if name in expected:
                identical = bool(np.array_equal(scores[:, 0], expected[name]))
            peaks = client.run(_peak_rss)
            wall = median(seconds)
            notes = dict(base, workers=workers, worker_peak_rss=sorted(peaks.values()),
                         worker_rss_after_import=sorted(imported.values()),
                         main_peak_rss=main_peak, task_compute_s=median(compute),
                         cluster_overhead_s=wall * workers - median(compute),
                         identical=identical, checked="all" if name in expected else "block 0",
                         **breakdown[name])
            rows.append(Row("scale", f"{name} dask {workers} worker(s)", route.num_features,
                            STEPS, 0.0, wall, None, seconds, [], notes))
    return rows


def _one_block(route, model, query, folder) -> dict:
    """Seconds of one block's read, fit + predict and write, in this process."""
    import zarr

    from tempjax.distributed.blocks import Job

    history, _ = route.read_block(0)
    np.asarray(model.predict(tj.fit(model, history), query))  # compiles
    start = time.perf_counter()
    history, _ = route.read_block(0)
    read_s = time.perf_counter() - start
    start = time.perf_counter()
    scores = np.asarray(model.predict(tj.fit(model, history), query))
    compute_s = time.perf_counter() - start
    out = zarr.open_group(store=str(folder / "one.zarr"), mode="w")
    array = out.create_array("scores", shape=(BLOCK, 1), dtype="float32", chunks=(BLOCK, 1))
    start = time.perf_counter()
    array[: len(scores)] = scores[:, None]
    write_s = time.perf_counter() - start
    job = Job(route.store_url, None, route.name, route.num_steps, model.name, dict(model.params),
              np.array([query]), "out", None, None, None)
    start = time.perf_counter()
    pickled = pickle.dumps(job)
    pickle.loads(pickled)
    pickle_s = time.perf_counter() - start
    times = {"block_read_s": read_s, "block_compute_s": compute_s, "block_write_s": write_s,
             "task_pickle_s": pickle_s, "task_pickled_bytes": len(pickled)}
    return times, (route.read_block(0)[1], scores)


def _append(url, features: int, repeats: int) -> Row:
    """Latency of appending one traversal to a route of `features` features."""
    writable = tj.store.open(url, mode="w").create("route", make_history(features)[0],
                                                   block_features=BLOCK, compress=COMPRESS)
    rng = np.random.default_rng(1)
    seconds = []
    for step in range(max(repeats, 3)):
        times = EPOCH + 60 * 86400 + step * 3600 + rng.integers(0, 600, writable.num_maps)
        states = rng.integers(-1, 2, writable.num_features).astype(np.int8)
        start = time.perf_counter()
        writable.append(times, states)
        seconds.append(time.perf_counter() - start)
    return Row("scale", "append one traversal", writable.num_features, 1, 0.0, median(seconds),
               None, seconds, [], {"visit_chunk": tj.store.DEFAULT_VISIT_CHUNK})


def _imported_rss() -> int:
    """Resident bytes of a worker once tempjax and jax are imported, before any task."""
    import tempjax  # noqa: F401

    return _current_rss()


def _current_rss() -> int:
    with open("/proc/self/status") as status:
        for line in status:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) * 1024
    return 0


def _peak_rss() -> int:
    """Peak resident bytes of this process: VmHWM (ru_maxrss would carry the parent's peak
    across the fork that starts a worker)."""
    with open("/proc/self/status") as status:
        for line in status:
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) * 1024
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
