"""The work of one task: fit (or update) and predict one block of whole maps, write its results.

Everything a task writes is a whole chunk of its own block, the same bytes however often it runs:
a task that Dask re-runs after a worker died rewrites what the first run may have written, so
nothing is lost or counted twice. Model states are written as a new version and then committed by
one attribute write, so a task killed in between leaves the previous state in force.
"""
from __future__ import annotations

import json
from typing import NamedTuple

import jax
import numpy as np

from .. import fit
from ..models import ModelState, registry


class Job(NamedTuple):
    """What every task of one `fit_predict` needs, small and picklable."""

    store_url: str
    storage_options: dict | None
    route: str
    num_steps: int  # the route's committed length when the job started: every task reads as far
    model: str
    params: dict
    times: np.ndarray  # [Q] float64 absolute seconds
    out_url: str
    strategy: object  # a tempjax Strategy or None
    key_data: np.ndarray | None  # of the Monte-Carlo key, folded with the block index per block
    states_url: str | None


_MODELS: dict = {}
_ROUTES: dict = {}


def model_of(name: str, params: dict):
    """The model, built once per process: every task of a worker shares its compiled kernels."""
    cache_key = (name, json.dumps(params, sort_keys=True, default=_plain))
    if cache_key not in _MODELS:
        _MODELS[cache_key] = registry.build(name, **params)
    return _MODELS[cache_key]


def _route_of(job: Job):
    """The job's route, opened once per process (its layout is read once)."""
    from .. import store as history_store

    cache_key = (job.store_url, job.route, job.num_steps)
    if cache_key not in _ROUTES:
        _ROUTES.clear()
        _ROUTES[cache_key] = history_store.open(
            job.store_url, storage_options=job.storage_options)[job.route]
    return _ROUTES[cache_key]


def run_block(job: Job, block: int) -> int:
    """Score block `block` of the job's route; returns the number of features scored."""
    import zarr

    route = _route_of(job)
    model = model_of(job.model, job.params)
    state = _fitted_state(job, route, model, block)
    scores = np.asarray(model.predict(state, job.times), np.float32).reshape(state.num_features, -1)
    out = zarr.open_group(store=job.out_url, mode="r+", storage_options=job.storage_options)
    slots = route.block_slots(block)
    real = route.feature_index()[slots] >= 0
    out["scores"][slots] = _by_slot(scores, real)
    if job.strategy is not None:
        history, _ = route.read_block(block, steps=slice(0, 0))
        key = None
        if job.key_data is not None:
            key = jax.random.fold_in(jax.random.wrap_key_data(job.key_data), block)
        groups = history.feature_map
        selected = np.asarray(job.strategy.select(scores.T, groups, history.num_maps, key)).T
        out["selected"][slots] = _by_slot(selected, real)
    out["done"][block] = True
    return int(real.sum())


def _fitted_state(job: Job, route, model, block: int) -> ModelState:
    """The block's state on the route's first `job.num_steps` visits: the saved state updated with
    the visits after it, else a fit from scratch; saved when the job keeps states."""
    saved = None if job.states_url is None else _load_state(job, model, block)
    if saved is None:
        history, _ = route.read_block(block, steps=slice(0, job.num_steps))
        state, fitted = fit(model, history), 0
    else:
        state, fitted = saved
        if fitted < job.num_steps:
            history, _ = route.read_block(block, steps=slice(fitted, job.num_steps))
            state = model.update(state, history)
    if job.states_url is not None and (saved is None or fitted != job.num_steps):
        _save_state(job, block, state)
    return state


def _states_group(job: Job, mode: str):
    import zarr

    return zarr.open_group(store=job.states_url, mode=mode, storage_options=job.storage_options)


def _load_state(job: Job, model, block: int):
    """(state, visits it has seen) of the block, or None where none was saved."""
    group = _states_group(job, "r")
    name = f"block-{block}"
    if name not in group:
        return None
    entry = group[name]
    attrs = dict(entry.attrs)
    if "steps" not in attrs:
        return None
    if attrs["steps"] > job.num_steps:
        raise ValueError(f"{job.states_url}: the state of block {block} has seen "
                         f"{attrs['steps']} visits, more than the route's {job.num_steps}")
    version = entry[f"steps-{attrs['steps']}"]
    num_features = int(attrs["num_features"])
    structure = jax.tree_util.tree_structure(model.init(num_features).stats)
    leaves = [jax.numpy.asarray(version[f"leaf-{i}"][...])
              for i in range(structure.num_leaves)]
    stats = jax.tree_util.tree_unflatten(structure, leaves)
    return ModelState(stats, int(attrs["reference"]), num_features), int(attrs["steps"])


def _save_state(job: Job, block: int, state: ModelState) -> None:
    group = _states_group(job, "a")
    name = f"block-{block}"
    entry = group[name] if name in group else group.create_group(name)
    previous = dict(entry.attrs).get("steps")
    version_name = f"steps-{job.num_steps}"
    if version_name in entry:  # left by a run that died before its commit
        del entry[version_name]
    version = entry.create_group(version_name)
    for index, leaf in enumerate(jax.tree_util.tree_leaves(state.stats)):
        leaf = np.asarray(leaf)
        version.create_array(f"leaf-{index}", shape=leaf.shape, dtype=leaf.dtype,
                             chunks=leaf.shape or None)[...] = leaf
    entry.attrs.update(steps=job.num_steps, num_features=state.num_features,
                       reference=str(state.reference))  # the commit
    if previous is not None and previous != job.num_steps and f"steps-{previous}" in entry:
        del entry[f"steps-{previous}"]


def _by_slot(values: np.ndarray, real: np.ndarray) -> np.ndarray:
    """Rows of `values` at the block's real slots, zeros at its padding slots."""
    out = np.zeros((len(real),) + values.shape[1:], values.dtype)
    out[real] = values
    return out


def _plain(value):
    return np.asarray(value).tolist()
