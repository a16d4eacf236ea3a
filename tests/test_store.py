"""The chunked history store: lossless round trips, block reads, appends (killed, concurrent),
conversion from and to the history files."""
import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("zarr", reason="the store needs the 'scale' extra (zarr)")
from hypothesis import given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

import tempjax as tj  # noqa: E402
from tempjax.cli import main as cli  # noqa: E402

from helpers import random_map_history  # noqa: E402
from store_writer import traversal  # noqa: E402

WRITER = Path(__file__).with_name("store_writer.py")
ROOT = Path(__file__).resolve().parents[1]


@st.composite
def histories(draw):
    layout = draw(st.sampled_from(["maps", "events"]))
    seed = draw(st.integers(0, 2**32 - 1))
    rng = np.random.default_rng(seed)
    features = draw(st.integers(1, 30))
    steps = draw(st.integers(0, 7))
    origin = draw(st.integers(-(2**34), 2**34))
    times = origin + rng.integers(0, 10**6, (features, steps))
    states = rng.integers(-1, 2, (features, steps))
    keypoints = rng.normal(size=(features, 6)) if draw(st.booleans()) else None
    ids = ([draw(st.text(min_size=0, max_size=4)) for _ in range(features)]
           if draw(st.booleans()) else None)
    if layout == "events":
        mask = rng.random((features, steps)) < 0.7
        return tj.History.from_events(times, states, mask, origin=origin, keypoints=keypoints,
                                      ids=ids)
    maps = draw(st.integers(1, 8))
    feature_map = rng.integers(0, maps, features)
    mask = rng.random((maps, steps)) < 0.7
    visit_times = origin + rng.integers(0, 10**6, (maps, steps))
    return tj.History.from_maps(visit_times, states, feature_map, mask, origin=origin,
                                keypoints=keypoints, ids=ids)


@settings(max_examples=15, deadline=None)
@given(history=histories(), block=st.integers(1, 12), visit_chunk=st.integers(1, 5))
def test_history_store_round_trip_is_lossless(tmp_path_factory, history, block, visit_chunk):
    url = tmp_path_factory.mktemp("round") / "fleet.zarr"
    tj.store.open(url, mode="w").create("route", history, block_features=block,
                                        visit_chunk=visit_chunk)
    route = tj.store.open(url)["route"]
    back = route.to_history()
    assert back == history
    assert back.origin == history.origin
    assert (route.num_features, route.num_steps, route.layout) == (
        history.num_features, history.num_steps, history.layout)


def test_chunks_hold_whole_maps_and_block_reads_match_the_history(tmp_path):
    history = random_map_history(3, num_features=300, num_maps=23, num_steps=6)
    route = tj.store.open(tmp_path / "s.zarr", mode="w").create("r", history, block_features=40)
    index = route.feature_index()
    seen = []
    for block in range(route.num_blocks):
        part, features = route.read_block(block)
        rows = route.block_rows(block)
        assert np.array_equal(features, index[route.block_slots(block)][
            index[route.block_slots(block)] >= 0])
        # every feature of the block's maps is in the block, and no other
        assert np.array_equal(np.sort(features),
                              np.flatnonzero((history.feature_map >= rows.start)
                                             & (history.feature_map < rows.stop)))
        assert np.array_equal(part.states, history.states[features])
        assert np.array_equal(part.feature_map + rows.start, history.feature_map[features])
        assert np.array_equal(part.visit_mask, history.visit_mask[rows])
        seen += features.tolist()
    assert sorted(seen) == list(range(history.num_features))
    # a range of maps that cuts through blocks, and of visits
    part = route.read(maps=slice(5, 17), steps=slice(1, 4))
    chosen = np.flatnonzero((history.feature_map >= 5) & (history.feature_map < 17))
    assert np.array_equal(part.states, history.states[chosen, 1:4])
    assert np.array_equal(part.feature_map, history.feature_map[chosen] - 5)
    assert np.array_equal(part.visit_times, history.visit_times[5:17, 1:4])


def test_appends_equal_append_visit_and_leave_earlier_chunks_alone(tmp_path):
    history = random_map_history(4, num_features=80, num_maps=9, num_steps=5)
    url = tmp_path / "s.zarr"
    route = tj.store.open(url, mode="w").create("r", history, block_features=32, visit_chunk=2)
    chunks = url / "r" / "states" / "c"
    earlier = {path: path.stat().st_mtime_ns for path in chunks.rglob("*")
               if path.is_file() and path.name in ("0", "1")}
    expected = history
    for step in range(4):
        arrays = traversal(route, 0, step)
        route.append(*arrays)
        expected = expected.append_visit(*arrays)
    assert tj.store.open(url)["r"].to_history() == expected
    # visit chunks 0 and 1 (visits 0..3) were not rewritten by appends of visits 5..8
    assert earlier and all(path.stat().st_mtime_ns == mtime for path, mtime in earlier.items())


def test_append_validates_like_append_visit(tmp_path):
    history = random_map_history(5, num_features=20, num_maps=4, num_steps=3)
    route = tj.store.open(tmp_path / "s.zarr", mode="w").create("r", history)
    with pytest.raises(ValueError, match="len\\(times\\)"):
        route.append(np.zeros(3), np.zeros(20))
    with pytest.raises(ValueError, match=r"states\[2\] = 5"):
        route.append(np.zeros(4), np.array([0, 1, 5] + [0] * 17))
    with pytest.raises(ValueError, match="not finite"):
        route.append(np.array([0, np.nan, 0, 0]), np.zeros(20))
    assert tj.store.open(tmp_path / "s.zarr")["r"].num_steps == 3


def _writer(url, name, seed, first, steps):
    return subprocess.Popen([sys.executable, str(WRITER), str(url), name, str(seed), str(first),
                             str(steps)], stdout=subprocess.PIPE, text=True, cwd=ROOT)


def _expected(history, route, seed, steps):
    for step in range(steps):
        history = history.append_visit(*traversal(route, seed, step))
    return history


def test_a_writer_killed_mid_append_leaves_the_previous_length(tmp_path):
    history = random_map_history(6, num_features=6000, num_maps=60, num_steps=2)
    url = tmp_path / "s.zarr"
    route = tj.store.open(url, mode="w").create("r", history, block_features=128, visit_chunk=4)
    writer = _writer(url, "r", 1, 0, -1)
    begun = []
    for line in writer.stdout:
        if line.startswith("begin"):
            begun.append(int(line.split()[1]))
            if len(begun) == 4:
                writer.send_signal(signal.SIGKILL)  # inside append number 3
                break
    writer.wait()
    assert writer.returncode == -signal.SIGKILL
    reopened = tj.store.open(url)["r"]
    appended = reopened.num_steps - history.num_steps
    assert appended in (3, 4)  # 4 only if append 3 finished before the signal arrived
    assert reopened.to_history() == _expected(history, route, 1, appended)
    # and the next writer continues from there
    tj.store.open(url, mode="r+")["r"].append(*traversal(route, 1, appended))
    assert tj.store.open(url)["r"].to_history() == _expected(history, route, 1, appended + 1)


def test_two_routes_are_appended_at_once(tmp_path):
    url = tmp_path / "s.zarr"
    store = tj.store.open(url, mode="w")
    first = random_map_history(7, num_features=500, num_maps=10, num_steps=2)
    second = random_map_history(8, num_features=400, num_maps=7, num_steps=3)
    routes = {"a": store.create("a", first, block_features=64),
              "b": store.create("b", second, block_features=64)}
    writers = [_writer(url, "a", 2, 0, 5), _writer(url, "b", 3, 0, 5)]
    for writer in writers:
        writer.communicate()
        assert writer.returncode == 0
    reopened = tj.store.open(url)
    assert reopened["a"].to_history() == _expected(first, routes["a"], 2, 5)
    assert reopened["b"].to_history() == _expected(second, routes["b"], 3, 5)


def test_store_errors_name_the_problem(tmp_path):
    with pytest.raises(FileNotFoundError, match="no tempjax store"):
        tj.store.open(tmp_path / "absent.zarr")
    store = tj.store.open(tmp_path / "s.zarr", mode="w")
    history = random_map_history(9)
    store.create("r", history)
    with pytest.raises(ValueError, match="exists already"):
        store.create("r", history)
    with pytest.raises(ValueError, match="no route 'x'"):
        store["x"]
    with pytest.raises(ValueError, match="mode must be"):
        tj.store.open(tmp_path / "s.zarr", mode="q")
    with pytest.raises(ValueError, match="read-only"):
        tj.store.open(tmp_path / "s.zarr").create("t", history)


def test_cli_imports_and_exports_npz_and_bearnav_text(tmp_path, capsys):
    history = random_map_history(10, num_features=50, num_maps=5, num_steps=4)
    history.save(tmp_path / "maps.npz")
    events = tj.History.from_events(history.times, history.states, history.mask,
                                    ids=[f"k{i}" for i in range(50)],
                                    keypoints=np.arange(300.0).reshape(50, 6))
    tj.write_history(events, tmp_path / "events.txt")
    url = str(tmp_path / "fleet.zarr")
    assert cli(["store", "import", str(tmp_path / "maps.npz"), url, "--block-features", "16"]) == 0
    assert cli(["store", "import", str(tmp_path / "events.txt"), url, "--route", "ev"]) == 0
    assert tj.store.open(url).routes == ["ev", "maps"]
    assert cli(["store", "export", url, "--out", str(tmp_path / "back.npz"),
                "--route", "maps"]) == 0
    assert tj.History.load(tmp_path / "back.npz") == history
    assert cli(["store", "export", url, "--out", str(tmp_path / "back.txt"), "--route", "ev"]) == 0
    assert (tmp_path / "back.txt").read_text() == (tmp_path / "events.txt").read_text()
    assert cli(["store", "export", url, "--out", str(tmp_path / "back.txt")]) == 2
    assert "holds 2 routes" in capsys.readouterr().err


@pytest.mark.parametrize("layout", ["maps", "events"])
def test_runs_of_blocks_read_as_one_history_with_keypoints_and_ids(tmp_path, layout):
    base = random_map_history(11, num_features=300, num_maps=23, num_steps=6)
    keypoints = np.random.default_rng(0).normal(size=(300, 6))
    ids = [f"f{i}" for i in range(300)]
    if layout == "maps":
        history = tj.History.from_maps(base.visit_times, base.states, base.feature_map,
                                       base.visit_mask, keypoints=keypoints, ids=ids)
    else:
        history = tj.History.from_events(base.times, base.states, base.mask,
                                         keypoints=keypoints, ids=ids)
    route = tj.store.open(tmp_path / "s.zarr", mode="w").create("r", history, block_features=40)
    assert route.num_blocks > 4
    part, features = route.read_blocks(1, 4, steps=slice(2, 5))
    expected = [route.read_block(block, steps=slice(2, 5)) for block in (1, 2, 3)]
    assert np.array_equal(features, np.concatenate([index for _, index in expected]))
    assert np.array_equal(part.states, history.states[features, 2:5])
    assert np.array_equal(part.mask, history.mask[features, 2:5])
    assert np.array_equal(part.keypoints, keypoints[features])
    assert part.ids.tolist() == [ids[i] for i in features]
    if layout == "maps":
        first = route.block_rows(1).start
        assert np.array_equal(part.feature_map + first, history.feature_map[features])
        rows = slice(first, route.block_rows(3).stop)
        assert np.array_equal(part.visit_times, history.visit_times[rows, 2:5])
    with pytest.raises(ValueError, match="stop = 1 is outside"):
        route.read_blocks(1, 1)
