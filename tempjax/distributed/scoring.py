"""fit_predict over a store on a Dask cluster: one task per run of blocks of whole maps.

The output store (zarr) holds, in the route's slot order (see `tempjax.store.layout`):
  scores [S, Q] float32, chunks (C, Q); selected [S, Q] bool with a strategy; feature_index [S]
  int64 (-1: padding slot); times [Q] float64; done [B] bool, one chunk per block.
`read_scores` gives them in the route's feature order.
"""
from __future__ import annotations

import json
import math
import os
import uuid

import jax
import numpy as np

from .. import _checks
from .._optional import require
from ..models import TemporalModel, registry
from ..strategies import Strategy
from .blocks import Job, run_task

# A fit call's statistics (the model's state, on the device) are kept within about this many
# bytes: a worker's memory stays bounded whatever the model, FreMEn's many candidate periods
# included. Cheap models' calls stop at MAX_FIT_FEATURES, beyond which a larger call gains
# nothing (the call's fixed costs are spent) and a task holds more memory.
FIT_STATS_BYTES = 24 << 20
MAX_FIT_FEATURES = 1 << 18


def fit_predict(route, model: TemporalModel, times, *, out, client=None, strategy=None, key=None,
                states=None, workers: int | None = None, progress: bool = False,
                storage_options: dict | None = None, fit_features: int | None = None) -> str:
    """Fit `model` on every block of `route` (a `tempjax.store` Route, or a Store of one route)
    and write its scores at `times` (absolute seconds, scalar or [Q]) to the zarr store `out`;
    with `strategy`, also the selections inside every local map (Monte-Carlo: `key`, folded
    with the block index). Returns `out`.

    client: a dask.distributed Client of any cluster; None starts a local cluster of `workers`
    processes (default: this machine's cores) for the call. states: a zarr store of per-block
    model states; where it holds states of earlier visits they are updated with the visits since
    (not refitted), and the new states are saved there. progress: Dask's progress bar.
    fit_features: features per compiled fit call (whole maps; a task takes as many whole blocks
    as fit in one call, or cuts a larger block between maps); default: as many as keep the
    model's statistics within FIT_STATS_BYTES, at most MAX_FIT_FEATURES. States saved with one
    fit_features are updated only with the same.
    """
    distributed = require("distributed", "distributed scoring")
    from .. import store as history_store

    if isinstance(route, history_store.Store):
        route = route.route()
    if not isinstance(route, history_store.Route):
        raise TypeError(f"route must be a tempjax.store Route, got {type(route).__name__}")
    job = _job(route, model, times, out, strategy, key, states, storage_options, fit_features)
    _prepare_out(route, job)
    if states is not None:
        _check_states(job)
    if client is None:
        workers = (os.cpu_count() or 1) if workers is None else _checks.count("workers", workers)
        if workers < 1:
            raise ValueError(f"workers must be >= 1, got {workers}")
        with distributed.LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                                      dashboard_address=None) as cluster, \
                distributed.Client(cluster) as local:
            _run(local, job, route, progress)
    else:
        if workers is not None:
            raise ValueError("give either client or workers, not both")
        _run(client, job, route, progress)
    return job.out_url


def read_scores(out, storage_options: dict | None = None):
    """(scores [F, Q] float32, selected [F, Q] bool or None) of a `fit_predict` output store, in
    the route's feature order."""
    zarr = require("zarr", "distributed scoring")
    group = zarr.open_group(store=str(out), mode="r", storage_options=storage_options)
    if "done" not in group or not bool(np.all(group["done"][:])):
        raise ValueError(f"{out}: not a finished fit_predict output")
    index = group["feature_index"][:]
    real = index >= 0
    order = np.argsort(index[real])

    def in_feature_order(key):
        return group[key][:][real][order]

    return in_feature_order("scores"), (in_feature_order("selected") if "selected" in group
                                        else None)


def _run(client, job: Job, route, progress: bool) -> None:
    distributed = require("distributed", "distributed scoring")
    step = blocks_per_task(job.fit_features, route.block_features)
    firsts = list(range(0, route.num_blocks, step))
    stops = [min(first + step, route.num_blocks) for first in firsts]
    futures = client.map(run_task, [job] * len(firsts), firsts, stops, pure=False)
    if progress:
        distributed.progress(futures)
    client.gather(futures)


def blocks_per_task(fit_features: int, block_features: int) -> int:
    """Whole blocks of one task: as many as one fit call takes (at least one)."""
    return max(1, fit_features // block_features)


def default_fit_features(model: TemporalModel) -> int:
    """Features per fit call that keep the model's statistics within FIT_STATS_BYTES (their
    shapes traced, nothing compiled), at most MAX_FIT_FEATURES, a power of two."""
    probe = 1 << 10
    stats = jax.eval_shape(lambda: model.init(probe).stats)
    per_feature = sum(math.prod(leaf.shape) * leaf.dtype.itemsize
                      for leaf in jax.tree_util.tree_leaves(stats)) / probe
    features = int(FIT_STATS_BYTES / max(per_feature, 1.0))
    return min(MAX_FIT_FEATURES, 1 << (max(features, 1).bit_length() - 1))


def _job(route, model, times, out, strategy, key, states, storage_options, fit_features) -> Job:
    if not isinstance(model, TemporalModel):
        raise TypeError(f"model must be a tempjax TemporalModel, got {type(model).__name__}")
    if model.name not in registry.names():
        raise ValueError(f"model {model.name!r} is not registered: workers rebuild models by "
                         "name from tempjax.models.registry")
    registry.build(model.name, **model.params)  # the workers' rebuild works
    times = _checks.as_numeric("times", times)
    if times.ndim > 1:
        raise ValueError(f"times must be a scalar or a 1-D array, got shape {times.shape}")
    _checks.check_finite("times", times)
    if strategy is not None:
        if not isinstance(strategy, Strategy):
            raise TypeError(f"strategy must be a tempjax Strategy, got {type(strategy).__name__}")
        if route.layout != "maps":
            raise ValueError("a strategy selects over all features of an event-layout route, "
                             "which no block holds: select in memory (History) instead")
        if strategy.kind == "monte_carlo" and key is None:
            raise ValueError("the monte_carlo strategy needs a random key")
    key_data = None if key is None else np.asarray(jax.random.key_data(key))
    if storage_options is None:
        storage_options = route.storage_options
    if fit_features is None:
        fit_features = default_fit_features(model)
    else:
        fit_features = _checks.count("fit_features", fit_features)
        if fit_features < 1:
            raise ValueError(f"fit_features must be >= 1, got {fit_features}")
    return Job(route.store_url, storage_options, route.name, route.num_steps, model.name,
               dict(model.params), np.atleast_1d(times).astype(np.float64), str(out), strategy,
               key_data, None if states is None else str(states), fit_features, uuid.uuid4().hex)


def _prepare_out(route, job: Job) -> None:
    zarr = require("zarr", "distributed scoring")
    group = zarr.open_group(store=job.out_url, mode="w", storage_options=job.storage_options)
    index = route.feature_index()
    block, queries = route.block_features, len(job.times)
    group.create_array("feature_index", shape=index.shape, dtype="int64",
                       chunks=(block,))[:] = index
    group.create_array("times", shape=(queries,), dtype="float64", chunks=(queries,))[:] = job.times
    # Scores are float32 at random: a compressor would only cost time.
    group.create_array("scores", shape=(len(index), queries), dtype="float32",
                       chunks=(block, queries), fill_value=0, compressors=None)
    if job.strategy is not None:
        group.create_array("selected", shape=(len(index), queries), dtype="bool",
                           chunks=(block, queries), fill_value=False)
    group.create_array("done", shape=(route.num_blocks,), dtype="bool", chunks=(1,),
                       fill_value=False)
    group.attrs.update(route=route.name, num_steps=job.num_steps, model=job.model,
                       params=json.dumps(job.params, default=_plain),
                       strategy=None if job.strategy is None else job.strategy.label)


def _check_states(job: Job) -> None:
    """The states store belongs to this route and model (or is new)."""
    zarr = require("zarr", "distributed scoring")
    group = zarr.open_group(store=job.states_url, mode="a", storage_options=job.storage_options)
    identity = dict(route=job.route, model=job.model,
                    params=json.dumps(job.params, sort_keys=True, default=_plain),
                    fit_features=job.fit_features)
    known = {name: group.attrs.get(name) for name in identity}
    if all(value is None for value in known.values()):
        group.attrs.update(identity)
    elif known != identity:
        raise ValueError(f"{job.states_url}: states of route {known['route']!r} with model "
                         f"{known['model']!r} {known['params']} in fits of "
                         f"{known['fit_features']} features, not of route {job.route!r} with "
                         f"{job.model!r} {identity['params']} in fits of {job.fit_features}")


def _plain(value):
    return np.asarray(value).tolist()
