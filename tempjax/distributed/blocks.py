"""The work of one task: fit (or update) and predict a run of whole blocks, write its results.

A task takes blocks [first, stop) of the route (`blocks_per_task` of them, from the model's
`fit_features`) and reads them with one read, all their chunks in flight at once, straight into
the History's buffers. It fits them in units of at most `fit_features` features of whole maps
(all the task's blocks together, or pieces of one block for a model with large statistics), one
compiled call per unit: the same call per shape bucket on every worker.

Everything a task writes is whole chunks of its own blocks, the same bytes however often it
runs: a task that Dask re-runs after a worker died rewrites what the first run may have written,
so nothing is lost or counted twice. Model states (one per unit) are written as a new version
and then committed by one attribute write, so a task killed in between leaves the previous state
in force.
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
    key_data: np.ndarray | None  # of the Monte-Carlo key, folded with the unit's first slot
    states_url: str | None
    fit_features: int  # at most, per compiled fit call (a map larger than that is one call)
    token: str  # of this fit_predict call: what a worker keeps open for its tasks


class Unit(NamedTuple):
    """Features fitted in one call: runs of real slots holding exactly the maps `rows`."""

    runs: list
    rows: slice

    @property
    def name(self) -> str:
        return f"slots-{self.runs[0].start}-{self.runs[-1].stop}"


_MODELS: dict = {}
_ROUTES: dict = {}
_OUTPUTS: dict = {}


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


def _outputs_of(job: Job) -> dict:
    """The output store's arrays, opened once per process and call."""
    import zarr

    if job.token not in _OUTPUTS:
        _OUTPUTS.clear()
        group = zarr.open_group(store=job.out_url, mode="r+",
                                storage_options=job.storage_options)
        keys = ["scores", "done"] + (["selected"] if job.strategy is not None else [])
        _OUTPUTS[job.token] = {key: group[key] for key in keys}
    return _OUTPUTS[job.token]


def run_task(job: Job, first: int, stop: int) -> int:
    """Score blocks first .. stop - 1 of the job's route; returns the number of features scored."""
    route = _route_of(job)
    model = model_of(job.model, job.params)
    outputs = _outputs_of(job)
    slots = slice(route.block_slots(first).start, route.block_slots(stop - 1).stop)
    queries = len(job.times)
    scores = np.zeros((slots.stop - slots.start, queries), np.float32)
    selected = None if job.strategy is None else np.zeros(scores.shape, bool)
    scored = 0
    for unit in units(route, first, stop, job.fit_features):
        state, groups = _fitted_state(job, route, model, unit)
        unit_scores = np.asarray(model.predict(state, job.times), np.float32).reshape(
            state.num_features, queries)
        where = np.concatenate([np.arange(run.start, run.stop) for run in unit.runs]) - slots.start
        scores[where] = unit_scores
        if selected is not None:
            key = None
            if job.key_data is not None:
                key = jax.random.fold_in(jax.random.wrap_key_data(job.key_data),
                                         unit.runs[0].start)
            num_rows = unit.rows.stop - unit.rows.start
            selected[where] = np.asarray(job.strategy.select(unit_scores.T, groups, num_rows,
                                                             key)).T
        scored += state.num_features
    outputs["scores"][slots] = scores
    if selected is not None:
        outputs["selected"][slots] = selected
    outputs["done"][first:stop] = True  # after the scores: a task killed before is re-run
    return scored


def units(route, first: int, stop: int, fit_features: int) -> list[Unit]:
    """The fit calls of blocks first .. stop - 1: all of them together where they hold at most
    `fit_features` features, else every block alone, cut between maps into pieces of at most
    `fit_features` features (a larger map is a piece of its own)."""
    blocks = [(route.block_slots(block), route.block_rows(block)) for block in range(first, stop)]
    runs = [route.real_runs(slots) for slots, _ in blocks]
    features = sum(run.stop - run.start for block in runs for run in block)
    if features == 0:
        return []
    if features <= fit_features:
        return [Unit([run for block in runs for run in block],
                     slice(blocks[0][1].start, blocks[-1][1].stop))]
    return [piece for block in runs for piece in _pieces(route, block, fit_features)]


def _pieces(route, runs: list, fit_features: int) -> list[Unit]:
    """One block's runs cut between maps into units of at most `fit_features` features."""
    slots = np.concatenate([np.arange(run.start, run.stop) for run in runs] or [np.arange(0)])
    if route.layout == "maps":
        feature_map = route.slot_maps(runs)
    else:
        feature_map = slots  # every feature is its own row
    # Where each row's features begin among the block's slots (rows are in slot order).
    starts = np.flatnonzero(np.concatenate([[True], feature_map[1:] != feature_map[:-1]]))
    ends = np.append(starts[1:], len(slots))
    pieces, begin = [], 0
    for row_start, row_end in zip(starts, ends):
        if row_end - begin > fit_features and row_start > begin:
            pieces.append((begin, int(row_start)))
            begin = int(row_start)
    pieces.append((begin, len(slots)))
    result = []
    for start, end in pieces:
        if end == start:  # a block without features
            continue
        chosen = slots[start:end]
        cut = np.flatnonzero(np.diff(chosen) != 1) + 1
        piece_runs = [slice(int(part[0]), int(part[-1]) + 1) for part in np.split(chosen, cut)]
        first_row = int(feature_map[start]) if route.layout == "maps" else int(chosen[0])
        last_row = int(feature_map[end - 1]) if route.layout == "maps" else int(chosen[-1])
        result.append(Unit(piece_runs, slice(first_row, last_row + 1)))
    return result


def _fitted_state(job: Job, route, model, unit: Unit):
    """(state of the unit on the route's first `job.num_steps` visits: the saved state updated
    with the visits after it, else a fit from scratch; its feature_map from the first map);
    saved when the job keeps states."""
    saved = None if job.states_url is None else _load_state(job, model, unit)
    if saved is None:
        history, _ = route.read_slots(unit.runs, unit.rows, steps=slice(0, job.num_steps))
        state, fitted = fit(model, history), 0
    else:
        state, fitted = saved
        history, _ = route.read_slots(unit.runs, unit.rows, steps=slice(fitted, job.num_steps))
        if fitted < job.num_steps:
            state = model.update(state, history)
    if job.states_url is not None and (saved is None or fitted != job.num_steps):
        _save_state(job, unit, state)
    return state, history.feature_map


def _states_group(job: Job, mode: str):
    import zarr

    return zarr.open_group(store=job.states_url, mode=mode, storage_options=job.storage_options)


def _load_state(job: Job, model, unit: Unit):
    """(state, visits it has seen) of the unit, or None where none was saved."""
    group = _states_group(job, "r")
    name = unit.name
    if name not in group:
        return None
    entry = group[name]
    attrs = dict(entry.attrs)
    if "steps" not in attrs:
        return None
    if attrs["steps"] > job.num_steps:
        raise ValueError(f"{job.states_url}: the state of {name} has seen "
                         f"{attrs['steps']} visits, more than the route's {job.num_steps}")
    version = entry[f"steps-{attrs['steps']}"]
    num_features = int(attrs["num_features"])
    structure = jax.tree_util.tree_structure(model.init(num_features).stats)
    leaves = [jax.numpy.asarray(version[f"leaf-{i}"][...])
              for i in range(structure.num_leaves)]
    stats = jax.tree_util.tree_unflatten(structure, leaves)
    return ModelState(stats, int(attrs["reference"]), num_features), int(attrs["steps"])


def _save_state(job: Job, unit: Unit, state: ModelState) -> None:
    group = _states_group(job, "a")
    name = unit.name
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


def _plain(value):
    return np.asarray(value).tolist()
