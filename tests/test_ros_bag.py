"""Bag import and export on bags the tests write with rosbags (ROS 1, ROS 2 sqlite3 and MCAP):
places by travelled distance, sessions by recording time, the GRIEF layout `tempjax evaluate`
reads, BearNav local maps, damaged bags, and a History written into a bag."""
import json
import re

import cv2
import numpy as np
import pytest

pytest.importorskip("rosbags", reason="bag import needs the 'ros' extra (rosbags)")

from bags import DAY_NS, colour_rgb, write_route_bag  # noqa: E402
from imaging import grief_folder  # noqa: E402
import tempjax as tj  # noqa: E402
from tempjax.cli import main  # noqa: E402
from tempjax.datasets.grief import load_grief  # noqa: E402
from tempjax.datasets.local_maps import read_route  # noqa: E402
from tempjax.ros.bag import import_bags, write_history_bag  # noqa: E402

START = 1_700_000_000 * 10**9


@pytest.fixture(scope="module")
def route(tmp_path_factory):
    """A synthetic route of 3 places seen in 4 sessions at the map's heading (zero offsets):
    images [P, S] uint8."""
    root = tmp_path_factory.mktemp("route")
    grief_folder(root, num_places=3, num_sessions=4, shifts=np.zeros((3, 4), int), seed=5,
                 height=96, width=256)
    return np.array([[cv2.imread(str(root / "images" / f"{s:02d}{p:02d}.png"), 0)
                      for s in range(1, 5)] for p in range(1, 4)])


def route_bags(folder, route, storage="rosbag1", extension=".bag", **options):
    """One bag per session, written in reverse order of recording (session s on day 2 s)."""
    paths = []
    for session in reversed(range(route.shape[1])):
        path = folder / f"day{session}{extension}"
        write_route_bag(path, list(route[:, session]), storage=storage,
                        start_ns=START + 2 * session * DAY_NS, **options)
        paths.append(path)
    return paths


def test_ros1_odometry_gives_one_session_per_bag_in_recording_order(tmp_path, route):
    bags = route_bags(tmp_path, route)
    out = tmp_path / "set"
    sessions = import_bags(bags, out, images="/camera/image", odometry="/odom", spacing=1.0,
                           show_progress=False)
    assert [s.session for s in sessions] == [1, 2, 3, 4]
    assert [s.bag.name for s in sessions] == ["day0.bag", "day1.bag", "day2.bag", "day3.bag"]
    assert [s.images_read for s in sessions] == [12] * 4
    assert [s.places_found for s in sessions] == [3] * 4
    names = sorted(path.name for path in (out / "images").iterdir())
    assert names == [f"{s:02d}{p:02d}.png" for s in range(1, 5) for p in range(1, 4)]
    for session in range(4):
        for place in range(3):
            written = cv2.imread(str(out / "images" / f"{session + 1:02d}{place + 1:02d}.png"), 0)
            np.testing.assert_array_equal(written, route[place, session])
    times = np.loadtxt(out / "session_times.txt")
    np.testing.assert_allclose(times, [(START + 2 * s * DAY_NS) / 1e9 for s in range(4)])
    described = json.loads((out / "bag_import.json").read_text())
    assert described["ground_truth"] == "none" and described["odometry_topic"] == "/odom"
    first = described["sessions"][0]["places"]
    assert [p["distance"] for p in first] == [0.0, 1.0, 2.0]
    # Place L is the first frame at (L - 1) m: frames are 0.1 s apart, 4 per place.
    assert [p["time"] for p in first] == pytest.approx([START / 1e9 + 0.4 * k for k in range(3)])
    assert not (out / "ground_truth").exists()
    dataset = load_grief(out)
    np.testing.assert_allclose(dataset.session_times, times)
    assert dataset.offsets is None
    (out / "session_times.txt").write_text("1\n2\n")
    with pytest.raises(ValueError, match=r"session_times\.txt: 2 times for 4 sessions"):
        load_grief(out)


@pytest.mark.parametrize("storage, extension", [("sqlite3", ""), ("mcap", "")])
@pytest.mark.parametrize("encoding, compressed", [("rgb8", False), ("bgr8", False),
                                                   ("png", True)])
def test_ros2_storages_pose_sources_and_image_encodings(tmp_path, route, storage, extension,
                                                        encoding, compressed):
    images = list(route[:, 0])
    bag = tmp_path / "drive"
    source = "distance" if storage == "sqlite3" else "odometry"
    write_route_bag(bag, images, storage=storage, source=source, encoding=encoding,
                    compressed=compressed, distance_type="std_msgs/msg/Float64", spacing=0.5)
    out = tmp_path / "set"
    topic = {"distance": "/distance"} if source == "distance" else {"odometry": "/odom"}
    sessions = import_bags([bag], out, images="/camera/image", spacing=0.5, **topic,
                           show_progress=False)
    assert sessions[0].places_found == 3
    for place, image in enumerate(images, start=1):
        written = cv2.imread(str(out / "images" / f"01{place:02d}.png"), cv2.IMREAD_UNCHANGED)
        expected = (cv2.cvtColor(colour_rgb(image), cv2.COLOR_RGB2BGR) if encoding == "rgb8"
                    else cv2.cvtColor(image, cv2.COLOR_GRAY2BGR) if encoding == "bgr8"
                    else image)
        np.testing.assert_array_equal(written, expected)


def test_distance_counts_from_the_first_message_and_sparse_images_are_refused(tmp_path, route):
    bag = tmp_path / "float32.bag"
    write_route_bag(bag, list(route[:, 0]), source="distance", spacing=1.0)
    sessions = import_bags([bag], tmp_path / "a", images="/camera/image", distance="/distance",
                           spacing=0.75, show_progress=False)
    # Frames at 0, 0.25, ..., 2.75 m: places at 0, 0.75, 1.5 and 2.25 m.
    places = json.loads((tmp_path / "a" / "bag_import.json").read_text())["sessions"][0]["places"]
    assert [p["distance"] for p in places] == [0.0, 0.75, 1.5, 2.25]
    assert sessions[0].places_found == 4
    # Frames every 0.25 m cannot fill places every 0.1 m.
    with pytest.raises(ValueError, match=r"float32\.bag: no image on /camera/image between 0\.1 "
                                         r"and 0\.2 m \(place 2; the next came at 0\.250 m\)"):
        import_bags([bag], tmp_path / "b", images="/camera/image", distance="/distance",
                    spacing=0.1, show_progress=False)
    assert not (tmp_path / "b").exists()


def test_evaluate_runs_on_an_imported_set_with_assumed_alignment(tmp_path, route, capsys):
    out = tmp_path / "set"
    assert main(["import-bag", *map(str, route_bags(tmp_path, route)), "--images",
                 "/camera/image", "--odometry", "/odom", "--spacing", "1", "--out", str(out),
                 "--quiet"]) == 0
    printed = capsys.readouterr().out
    assert "session 01: " in printed and "48 images in" in printed and "images/s" in printed
    report = tmp_path / "report"
    # Bags record no ground truth: evaluate refuses the set in one line and writes nothing.
    arguments = ["--out", str(report), "--features", "300", "--no-cache", "--models", "sum",
                 "--strategies", "n_best:100", "--quiet"]
    assert main(["evaluate", str(out), *arguments]) == 2
    error = capsys.readouterr().err
    assert error.count("\n") == 1 and "no ground truth" in error and not report.exists()
    assert main(["import-bag", *map(str, sorted(tmp_path.glob("*.bag"))), "--images",
                 "/camera/image", "--odometry", "/odom", "--spacing", "1", "--out", str(out),
                 "--assume-aligned", "--quiet"]) == 0
    np.testing.assert_array_equal(np.loadtxt(out / "ground_truth" / "angles.txt"),
                                  np.zeros((3, 4)))
    assert "assumed" in json.loads((out / "bag_import.json").read_text())["ground_truth"]
    capsys.readouterr()
    assert main(["evaluate", str(out), *arguments]) == 0
    assert "2 configurations x 6 cases" in capsys.readouterr().out
    text = (report / "results.md").read_text()
    assert "- map session: 1" in text


def test_local_maps(tmp_path, route):
    bags = route_bags(tmp_path, route[:, :2])
    out = tmp_path / "maps"
    import_bags(bags, out, images="/camera/image", odometry="/odom", spacing=1.0,
                format="local-maps", settings=tj.vision.FeatureSettings(num_features=200),
                show_progress=False)
    assert sorted(path.name for path in out.iterdir()) == [
        "01_0.000.yaml", "01_1.000.yaml", "01_2.000.yaml", "02_0.000.yaml", "02_1.000.yaml",
        "02_2.000.yaml", "bag_import.json"]
    taught = read_route(out / "01")
    np.testing.assert_array_equal(taught.distances, [0.0, 1.0, 2.0])
    for place, local_map in enumerate(taught.maps):
        expected = tj.vision.detect(route[place, 0], tj.vision.FeatureSettings(num_features=200))
        np.testing.assert_array_equal(local_map.image, route[place, 0])
        np.testing.assert_allclose(local_map.keypoints, expected.keypoints, atol=1e-4)
        np.testing.assert_array_equal(local_map.descriptors, expected.descriptors)


def _truncate(path):
    data = path.read_bytes()
    path.write_bytes(data[:len(data) // 2])


def _flip(path):
    # The end of a ROS 1 bag holds its index (connection and chunk records), the head of a
    # sqlite3 or MCAP file its header: a damage the reader must notice. (Flipped pixels may go
    # unnoticed: ROS 1 and sqlite3 bags do not checksum their messages.)
    data = bytearray(path.read_bytes())
    where = range(len(data) - 200, len(data) - 100) if path.suffix == ".bag" else range(16, 100)
    for index in where:
        data[index] ^= 0xFF
    path.write_bytes(bytes(data))


def _empty(path):
    path.write_bytes(b"")


@pytest.mark.parametrize("storage", ["rosbag1", "sqlite3", "mcap"])
@pytest.mark.parametrize("damage", [_truncate, _flip, _empty])
def test_damaged_bags_are_named_and_leave_nothing(tmp_path, route, capsys, storage, damage):
    good, bad = tmp_path / "monday", tmp_path / "tuesday"
    suffix = ".bag" if storage == "rosbag1" else ""
    good, bad = good.with_name(good.name + suffix), bad.with_name(bad.name + suffix)
    write_route_bag(good, list(route[:, 0]), storage=storage)
    write_route_bag(bad, list(route[:, 1]), storage=storage, start_ns=START + DAY_NS)
    damage(bad if storage == "rosbag1" else next(bad.glob("*.db3" if storage == "sqlite3"
                                                          else "*.mcap")))
    out = tmp_path / "set"
    code = main(["import-bag", str(good), str(bad), "--images", "/camera/image", "--odometry",
                 "/odom", "--spacing", "1", "--out", str(out), "--quiet"])
    error = capsys.readouterr().err
    assert code == 2
    assert error.startswith(f"tempjax import-bag: error: {bad}") and error.count("\n") == 1
    assert "Traceback" not in error
    assert sorted(path.name for path in tmp_path.iterdir()) == sorted([good.name, bad.name])


def test_errors_leave_an_earlier_import_as_it_was(tmp_path, route):
    bag = tmp_path / "monday.bag"
    write_route_bag(bag, list(route[:, 0]))
    out = tmp_path / "set"
    import_bags([bag], out, images="/camera/image", odometry="/odom", spacing=1.0,
                show_progress=False)
    before = {path.name: path.read_bytes() for path in (out / "images").iterdir()}
    odd = tmp_path / "odd.bag"
    write_route_bag(odd, list(route[:, 1]), encoding="16UC1")
    with pytest.raises(ValueError, match=r"odd\.bag: /camera/image: image encoding '16UC1' is "
                                         r"not supported \(supported: mono8, "):
        import_bags([bag, odd], out, images="/camera/image", odometry="/odom", spacing=1.0,
                    show_progress=False)
    assert {path.name: path.read_bytes() for path in (out / "images").iterdir()} == before
    assert sorted(path.name for path in tmp_path.iterdir()) == ["monday.bag", "odd.bag", "set"]
    with pytest.raises(ValueError, match=r"monday\.bag: /odom has type nav_msgs/msg/Odometry, "
                                         r"but the distance topic must be std_msgs/msg/Float32 "
                                         r"or std_msgs/msg/Float64"):
        import_bags([bag], out, images="/camera/image", distance="/odom", spacing=1.0)
    other = tmp_path / "notes"
    other.mkdir()
    (other / "mine.txt").write_text("keep")
    with pytest.raises(ValueError, match="not an earlier bag import"):
        import_bags([bag], other, images="/camera/image", odometry="/odom", spacing=1.0)
    twin = tmp_path / "twin.bag"
    write_route_bag(twin, list(route[:, 1]))  # recorded at the same time as monday.bag
    with pytest.raises(ValueError, match=r"(monday|twin)\.bag: its first placed image "
                                         r"\(1700000000\.000 s\) is not after that of "):
        import_bags([bag, twin], tmp_path / "twins", images="/camera/image", odometry="/odom",
                    spacing=1.0, show_progress=False)
    assert not (tmp_path / "twins").exists()
    with pytest.raises(ValueError, match=r"spacing must be > 0"):
        import_bags([bag], out, images="/camera/image", odometry="/odom", spacing=0.0)


@pytest.mark.parametrize("arguments, message", [
    (["--odometry", "/odom", "--distance", "/distance"], "not allowed with argument"),
    (["--odometry", "/odom", "--images", "/none"], r"monday\.bag: no topic /none \(topics: "
                                                   r"/camera/image, /odom\)"),
    (["--odometry", "/odom", "missing.bag"], r"missing\.bag: bag not found"),
])
def test_command_line_errors_in_one_line(tmp_path, route, capsys, arguments, message):
    bag = tmp_path / "monday.bag"
    write_route_bag(bag, list(route[:, 0]))
    command = ["import-bag", str(bag), "--images", "/camera/image", "--spacing", "1", "--out",
               str(tmp_path / "set"), "--quiet"]
    if "missing.bag" in arguments:
        command.insert(2, str(tmp_path / "missing.bag"))
        arguments = arguments[:-1]
    try:
        code = main(command + arguments)
    except SystemExit as stop:  # argparse's own errors
        code = stop.code
    error = capsys.readouterr().err
    assert code == 2 and re.search(message, error) and "Traceback" not in error
    assert not (tmp_path / "set").exists()


@pytest.mark.parametrize("storage", ["rosbag1", "sqlite3", "mcap"])
def test_history_written_into_a_bag(tmp_path, storage):
    from rosbags.highlevel import AnyReader

    rng = np.random.default_rng(1)
    visit_times = 1_700_000_000.0 + np.sort(rng.uniform(0, 1e6, (3, 5)), axis=1)
    feature_map = np.array([0, 0, 1, 2, 2, 2], np.int32)
    visit_mask = rng.random((3, 5)) < 0.8
    states = rng.integers(-1, 2, (6, 5))
    history = tj.History.from_maps(visit_times, states, feature_map, visit_mask=visit_mask)
    path = tmp_path / ("history.bag" if storage == "rosbag1" else "history")
    write_history_bag(history, path, storage=storage)
    seen = {"states": [], "times": [], "feature_map": []}
    with AnyReader([path]) as reader:
        for connection, _, raw in reader.messages():
            message = reader.deserialize(raw, connection.msgtype)
            seen[connection.topic.rsplit("/", 1)[1]].append(np.array(message.data))
    np.testing.assert_array_equal(seen["feature_map"], [feature_map])
    np.testing.assert_array_equal(np.stack(seen["states"], axis=1), history.states)
    times = np.stack(seen["times"], axis=1)
    np.testing.assert_array_equal(np.isnan(times), ~history.mask)
    np.testing.assert_allclose(times[history.mask], history.times[history.mask])
    with pytest.raises(ValueError, match="exists; write_history_bag writes a new bag only"):
        write_history_bag(history, path, storage=storage)


def test_export_command(tmp_path, capsys):
    history = tj.History.from_events(np.array([[1.0, 2.0, 3.0], [1.5, 2.5, 9.0]]),
                                     np.array([[1, -1, 0], [0, 1, 1]]))
    history.save(tmp_path / "history.npz")
    assert main(["export-bag", str(tmp_path / "history.npz"), "--out",
                 str(tmp_path / "history.bag")]) == 0
    assert "3 steps of 2 features" in capsys.readouterr().out
    assert (tmp_path / "history.bag").read_bytes().startswith(b"#ROSBAG V2.0")
    assert main(["export-bag", str(tmp_path / "history.npz"), "--out",
                 str(tmp_path / "history.bag")]) == 2
    assert "exists" in capsys.readouterr().err


def test_stromovka_images_through_a_bag(tmp_path, data):
    images = data / "stromovka" / "images"
    route = np.array([[cv2.imread(str(images / f"{s:02d}{p:02d}.png"), 0) for s in (1, 7)]
                      for p in (1, 2)])
    for session in range(2):
        write_route_bag(tmp_path / f"s{session}.bag", list(route[:, session]), compressed=True,
                        start_ns=START + 180 * session * DAY_NS, frames_per_place=2)
    out = tmp_path / "set"
    import_bags(sorted(tmp_path.glob("*.bag")), out, images="/camera/image", odometry="/odom",
                spacing=1.0, show_progress=False)
    for session in range(2):
        for place in range(2):
            np.testing.assert_array_equal(
                cv2.imread(str(out / "images" / f"{session + 1:02d}{place + 1:02d}.png"), 0),
                route[place, session])
    np.testing.assert_allclose(np.diff(np.loadtxt(out / "session_times.txt")), 180 * 86400)


def test_places_at_multiples_of_a_decimal_spacing_and_the_two_digit_limit(tmp_path, route):
    bag = tmp_path / "dense.bag"
    write_route_bag(bag, list(route[:, 0]), frames_per_place=40)
    # Frames every 0.025 m (odometry sums round differently from multiples of the spacing).
    sessions = import_bags([bag], tmp_path / "a", images="/camera/image", odometry="/odom",
                           spacing=0.1, show_progress=False)
    assert sessions[0].places_found == 30
    with pytest.raises(ValueError, match=r"dense\.bag: more than 99 places at spacing 0\.025 m"):
        import_bags([bag], tmp_path / "b", images="/camera/image", odometry="/odom",
                    spacing=0.025, show_progress=False)
    assert sorted(path.name for path in tmp_path.iterdir()) == ["a", "dense.bag"]
    assert import_bags([bag], tmp_path / "c", images="/camera/image", odometry="/odom",
                       spacing=0.025, format="local-maps", show_progress=False,
                       settings=tj.vision.FeatureSettings(num_features=20))[0].places_found == 120


def test_without_rosbags_the_commands_name_the_extra(tmp_path, capsys, monkeypatch):
    monkeypatch.setitem(__import__("sys").modules, "rosbags.highlevel", None)
    code = main(["import-bag", str(tmp_path / "any.bag"), "--images", "/camera/image",
                 "--odometry", "/odom", "--spacing", "1", "--out", str(tmp_path / "set")])
    error = capsys.readouterr().err
    assert code == 2 and "pip install 'tempjax[ros]'" in error and error.count("\n") == 1


def test_places_beyond_the_shortest_session_are_reported(tmp_path, route, capsys):
    write_route_bag(tmp_path / "long.bag", list(route[:, 0]))
    write_route_bag(tmp_path / "short.bag", list(route[:2, 1]), start_ns=START + DAY_NS)
    out = tmp_path / "set"
    assert main(["import-bag", str(tmp_path / "short.bag"), str(tmp_path / "long.bag"),
                 "--images", "/camera/image", "--odometry", "/odom", "--spacing", "1", "--out",
                 str(out), "--quiet"]) == 0
    printed = capsys.readouterr().out
    assert "session 01: " in printed and "long.bag" in printed.splitlines()[0]
    assert "3 places (1 beyond the shortest session not written)" in printed
    assert sorted(path.name for path in (out / "images").iterdir()) == [
        "0101.png", "0102.png", "0201.png", "0202.png"]
    described = json.loads((out / "bag_import.json").read_text())["sessions"]
    assert [(len(s["places"]), s["places_written"]) for s in described] == [(3, 2), (2, 2)]


@pytest.mark.parametrize("compression", ["lz4", "bz2"])
def test_compressed_ros1_chunks(tmp_path, route, compression):
    bag = tmp_path / "recorded.bag"
    write_route_bag(bag, list(route[:, 2]), chunk_compression=compression, encoding="bgr8")
    import_bags([bag], tmp_path / "set", images="/camera/image", odometry="/odom", spacing=1.0,
                show_progress=False)
    for place in range(3):
        np.testing.assert_array_equal(
            cv2.imread(str(tmp_path / "set" / "images" / f"01{place + 1:02d}.png"), 0),
            route[place, 2])
