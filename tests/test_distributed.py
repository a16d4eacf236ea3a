"""Scoring a history store on a real Dask LocalCluster (2 worker processes on loopback): the same
scores and selections as in memory, also when a worker is killed mid-run, and saved states updated
with the next traversal only."""
import os
import signal
import threading
import time

import jax
import numpy as np
import pytest

pytest.importorskip("zarr", reason="the store needs the 'scale' extra (zarr)")
distributed = pytest.importorskip("distributed", reason="needs the 'scale' extra (dask)")

import tempjax as tj  # noqa: E402
from tempjax.cli import main as cli  # noqa: E402

from helpers import random_map_history  # noqa: E402

ORIGIN = 1_700_000_000
TIMES = [ORIGIN + 15 * 86400, ORIGIN + 15 * 86400 + 3600 * 7]


@pytest.fixture(scope="module")
def client():
    # The workers compile with the tests' persistent compilation cache (they inherit the
    # environment when they start).
    saved = dict(os.environ)
    os.environ["JAX_COMPILATION_CACHE_DIR"] = jax.config.jax_compilation_cache_dir or ""
    os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = "0.2"
    try:
        cluster = distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                           host="127.0.0.1", dashboard_address=None)
    finally:
        os.environ.clear()
        os.environ.update(saved)
    with cluster, distributed.Client(cluster) as connected:
        yield connected


def make_route(path, features=600, maps=30, steps=8, block=64, seed=0):
    history = random_map_history(seed, num_features=features, num_maps=maps, num_steps=steps,
                                 origin=float(ORIGIN))
    route = tj.store.open(path, mode="w").create("route", history, block_features=block)
    return history, route


def in_memory(model, history, strategy=None):
    scores = np.asarray(model.predict(tj.fit(model, history), TIMES))
    if strategy is None:
        return scores, None
    selected = np.asarray(strategy.select(scores.T, history.feature_map, history.num_maps)).T
    return scores, selected


@pytest.mark.parametrize("model, strategy, fit_features", [
    (tj.models.sliding_average(43200.0), "n_best:3", None),  # one task of all blocks
    (tj.models.weighted_sum(2.0), "quantile:0.5", 150),  # tasks of two blocks
    (tj.models.sliding_average(43200.0), "n_best:3", 30),  # blocks cut between maps
])
def test_scores_and_selections_equal_the_in_memory_path(tmp_path, client, model, strategy,
                                                        fit_features):
    history, route = make_route(tmp_path / "s.zarr")
    assert route.num_blocks > 2
    strategy = tj.strategies.parse(strategy)
    out = tj.distributed.fit_predict(route, model, TIMES, out=tmp_path / "scores.zarr",
                                     client=client, strategy=strategy, fit_features=fit_features)
    scores, selected = tj.distributed.read_scores(out)
    expected_scores, expected_selected = in_memory(model, history, strategy)
    np.testing.assert_array_equal(scores, expected_scores)
    np.testing.assert_array_equal(selected, expected_selected)


def test_fremen_in_pieces_of_blocks_agrees_to_rounding(tmp_path, client):
    # XLA compiles FreMEn's map-layout sums per shape: fits of other feature counts round a few
    # of its float32 sums differently (as in memory, a fit of part of the maps does).
    history, route = make_route(tmp_path / "s.zarr")
    model, strategy = tj.models.fremen(order=2), tj.strategies.parse("n_best:3")
    out = tj.distributed.fit_predict(route, model, TIMES, out=tmp_path / "scores.zarr",
                                     client=client, strategy=strategy, fit_features=30)
    scores, selected = tj.distributed.read_scores(out)
    np.testing.assert_allclose(scores, in_memory(model, history)[0], rtol=1e-5, atol=1e-6)
    np.testing.assert_array_equal(selected, np.asarray(strategy.select(
        scores.T, history.feature_map, history.num_maps)).T)


def test_a_worker_killed_mid_run_loses_and_duplicates_nothing(tmp_path, client):
    history, route = make_route(tmp_path / "s.zarr", features=2400, maps=120, block=40)
    model = tj.models.sliding_average(43200.0)
    out = tmp_path / "scores.zarr"
    pids = client.run(os.getpid)
    finished = {}

    def score():
        finished["out"] = tj.distributed.fit_predict(route, model, TIMES, out=out, client=client,
                                                     fit_features=80)  # tasks of two blocks

    runner = threading.Thread(target=score)
    runner.start()
    killed = None
    deadline = time.monotonic() + 120
    while killed is None and runner.is_alive() and time.monotonic() < deadline:
        busy = [address for address, keys in client.processing().items()
                if keys and address in pids]
        if busy and (out / "done" / "zarr.json").exists():
            done = _done(out)
            if 0 < done.sum() < len(done):
                killed = busy[0]
                os.kill(pids[killed], signal.SIGKILL)  # while it holds a task of the run
                done_at_kill = done.sum()
        time.sleep(0.005)
    runner.join(timeout=180)
    assert killed is not None, "the run finished before a worker could be killed"
    assert done_at_kill < route.num_blocks
    scores, _ = tj.distributed.read_scores(finished["out"])
    np.testing.assert_array_equal(scores, in_memory(model, history)[0])
    assert _done(out).all()


def _done(out):
    import zarr

    return zarr.open_group(store=str(out), mode="r")["done"][:]


def test_saved_states_are_updated_with_the_next_traversal_only(tmp_path, client):
    history, route = make_route(tmp_path / "s.zarr", features=300, maps=12, steps=6)
    model = tj.models.sliding_average(43200.0)
    states = tmp_path / "states.zarr"
    tj.distributed.fit_predict(route, model, TIMES, out=tmp_path / "a.zarr", client=client,
                               states=states)
    times = history.visit_times[:, -1] + 86400
    new_states = np.random.default_rng(1).integers(-1, 2, history.num_features)
    writable = tj.store.open(tmp_path / "s.zarr", mode="r+")["route"]
    writable.append(times, new_states)
    grown = history.append_visit(times, new_states)
    route = tj.store.open(tmp_path / "s.zarr")["route"]
    out = tj.distributed.fit_predict(route, model, TIMES, out=tmp_path / "b.zarr", client=client,
                                     states=states)
    scores, _ = tj.distributed.read_scores(out)
    online = model.update(tj.fit(model, history), grown.step(grown.num_steps - 1))
    np.testing.assert_array_equal(scores, np.asarray(model.predict(online, TIMES)))
    np.testing.assert_allclose(scores, in_memory(model, grown)[0], rtol=1e-5, atol=1e-6)
    import zarr

    saved = zarr.open_group(store=str(states), mode="r")
    assert {entry.attrs["steps"] for _, entry in saved.groups()} == {7}
    with pytest.raises(ValueError, match="states of route 'route' with model 'sliding_average'"):
        tj.distributed.fit_predict(route, tj.models.sum(), TIMES, out=tmp_path / "c.zarr",
                                   client=client, states=states)


def test_cli_scores_a_store_on_an_existing_cluster(tmp_path, client, capsys):
    history, route = make_route(tmp_path / "s.zarr")
    out = tmp_path / "scores.zarr"
    assert cli(["predict", str(tmp_path / "s.zarr"), "--model", "sum", "--at", str(TIMES[0]),
                "--at", str(TIMES[1]), "--out", str(out),
                "--scheduler", client.scheduler.address]) == 0
    scores, _ = tj.distributed.read_scores(out)
    np.testing.assert_array_equal(scores, in_memory(tj.models.sum(), history)[0])
    assert f"in {route.num_blocks} block(s)" in capsys.readouterr().err
    assert cli(["predict", str(tmp_path / "s.zarr"), "--at", "0", "--out", "x.npz"]) == 2
    assert "SCORES.zarr" in capsys.readouterr().err


def test_event_layout_strategies_are_refused(tmp_path, client):
    events = tj.History.from_events(np.arange(12.0).reshape(6, 2), np.ones((6, 2)))
    route = tj.store.open(tmp_path / "e.zarr", mode="w").create("e", events)
    with pytest.raises(ValueError, match="event-layout route"):
        tj.distributed.fit_predict(route, tj.models.sum(), 20.0, out=tmp_path / "o.zarr",
                                   client=client, strategy=tj.strategies.parse("n_best:2"))


def test_cli_starts_a_local_cluster_without_a_scheduler(tmp_path):
    history, _ = make_route(tmp_path / "s.zarr", features=120, maps=6, block=48)
    out = tmp_path / "scores.zarr"
    assert cli(["predict", str(tmp_path / "s.zarr"), "--model", "sum", "--at", str(TIMES[0]),
                "--out", str(out), "--workers", "1"]) == 0
    scores, _ = tj.distributed.read_scores(out)
    np.testing.assert_array_equal(scores[:, 0], in_memory(tj.models.sum(), history)[0][:, 0])
