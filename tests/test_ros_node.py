"""The live ROS 1 nodes against a real rosmaster on a free loopback port, fed the Stromovka
images: session 1 is the taught route (one local map per place), sessions 2-4 its history, a later
session the view. What the nodes publish and write is compared with tempjax's offline functions
on the same pair."""
from __future__ import annotations

import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import jax
import numpy as np
import pytest

import tempjax as tj
from tempjax import heading, strategies, vision
from tempjax.datasets.grief import DAY, load_grief
from tempjax.datasets.local_maps import write_local_map
from tempjax.ros.navigation_frame import navigate

from conftest import data_dir

ROOT = Path(__file__).resolve().parents[1]
SETTINGS = vision.FeatureSettings("orb", 400)
TRAINING = (2, 3, 4)
VIEW_SESSION = 6
PLACE = 3  # the place (local map index PLACE - 1) the view is taken at
STRATEGY_N = 150
STARTUP = 150.0  # s
# stroll_bearnav's generated messages carry these md5sums (its devel/ tree, from the same
# definitions): equal sums are what lets the node talk to its navigator unchanged.
STROLL_MD5 = {"Feature": "4fee28b7b26e4a1bbd92f2b4f4726cd5",
              "FeatureArray": "74b52b411857590176b1f86a6b4897da",
              "NavigationInfo": "82d671060d2954f62b3d0cce462cfb6c"}


def _ros_missing() -> str | None:
    try:
        import rospy  # noqa: F401
        import genpy  # noqa: F401
    except ImportError as error:
        return f"rospy/genpy cannot be imported ({error}); .ci/run installs Debian's ROS 1"
    if shutil.which("rosmaster") is None:
        return "rosmaster is not on PATH (Debian: apt-get install ros-core)"
    from tempjax.ros.environment import header_definition
    try:
        header_definition()
    except ImportError as error:
        return str(error)
    return None


pytestmark = pytest.mark.skipif(_ros_missing() is not None, reason=str(_ros_missing()))


def _free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def _wait(predicate, timeout: float, what: str):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(0.05)
    raise AssertionError(f"timed out after {timeout:g} s waiting for {what}")


class Master:
    """rosmaster on a loopback port, startable again on the same port."""

    def __init__(self, port: int, env: dict):
        self.port, self.env, self.process = port, env, None

    def start(self) -> None:
        self.process = subprocess.Popen(["rosmaster", "--core", "-p", str(self.port)],
                                        env=self.env, stdout=subprocess.DEVNULL,
                                        stderr=subprocess.DEVNULL)
        import rosgraph
        master = rosgraph.Master("/probe", master_uri=self.env["ROS_MASTER_URI"])
        _wait(lambda: _reachable(master), 20, "rosmaster")

    def stop(self) -> None:
        if self.process is not None:
            self.process.terminate()
            self.process.wait(10)
            self.process = None


def _reachable(master) -> bool:
    try:
        master.getPid()
        return True
    except Exception:
        return False


@pytest.fixture(scope="module")
def ros(tmp_path_factory):
    """A rosmaster and this process as a ROS node (publishing and listening for the tests)."""
    home = tmp_path_factory.mktemp("ros_home")
    port = _free_port()
    env = dict(os.environ, ROS_MASTER_URI=f"http://127.0.0.1:{port}", ROS_IP="127.0.0.1",
               ROS_HOSTNAME="127.0.0.1", ROS_HOME=str(home), ROS_LOG_DIR=str(home / "log"),
               TEMPJAX_CACHE=str(tmp_path_factory.mktemp("cache")))
    if jax.config.jax_compilation_cache_dir:
        # The nodes share the suite's persistent XLA compilation cache (conftest.py).
        env.update(JAX_COMPILATION_CACHE_DIR=str(jax.config.jax_compilation_cache_dir),
                   JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0.2")
    for name in ("ROS_MASTER_URI", "ROS_IP", "ROS_HOSTNAME", "ROS_HOME", "ROS_LOG_DIR"):
        os.environ[name] = env[name]
    master = Master(port, env)
    master.start()
    import rospy
    rospy.init_node("tempjax_test", anonymous=True, disable_signals=True)
    from tempjax.ros import messages
    msg = messages.message_module(env["TEMPJAX_CACHE"])
    yield {"env": env, "master": master, "rospy": rospy, "msg": msg}
    rospy.signal_shutdown("tests done")
    master.stop()


@pytest.fixture(scope="module")
def route(tmp_path_factory):
    """The taught route (session 1, one local map per place), its history (sessions 2-4,
    labelled against the ground truth) and the view images."""
    root = data_dir() / "stromovka"
    if not root.is_dir():
        pytest.skip(f"the Stromovka images are not at {root} (set TEMPJAX_DATA)")
    dataset = load_grief(root, spacing=30 * DAY)
    folder = tmp_path_factory.mktemp("route")
    map_column = 0
    features, paths = [], []
    for place in range(dataset.num_places):
        image = vision.read_image(dataset.images[place, map_column])
        found = vision.detect(image, SETTINGS)
        path = folder / f"stromovka_{float(place):.3f}.yaml"
        write_local_map(path, found, image=image)
        features.append(found)
        paths.append(path)
    ids, keypoints, times, states = [], [], [], []
    for place, found in enumerate(features):
        ids += [f"{index}_{paths[place]}" for index in range(found.num_features)]
        keypoints.append(found.keypoints)
        rows = []
        for session in TRAINING:
            view = vision.detect(vision.read_image(dataset.images[place, session - 1]),
                                 SETTINGS)
            matches = vision.match(found, view)
            truth = -dataset.offsets[place, map_column, session - 1]
            rows.append(np.asarray(heading.label_matches(matches.dx, matches.matched,
                                                         expected=np.float32(truth))))
        states.append(np.stack(rows, axis=1))
        times.append(np.broadcast_to(dataset.session_times[[s - 1 for s in TRAINING]],
                                     (found.num_features, len(TRAINING))))
    history = tj.History.from_events(np.concatenate(times), np.concatenate(states),
                                     keypoints=np.concatenate(keypoints), ids=np.array(ids))
    history_path = folder / "history.txt"
    tj.write_history(history, history_path)
    view_image = vision.read_image(dataset.images[PLACE - 1, VIEW_SESSION - 1])
    return {"folder": folder, "paths": paths, "features": features, "dataset": dataset,
            "history": history_path, "view": view_image,
            "time": float(dataset.session_times[VIEW_SESSION - 1]),
            "truth": float(-dataset.offsets[PLACE - 1, map_column, VIEW_SESSION - 1])}


class Node:
    """`tempjax ros KIND` in a subprocess."""

    def __init__(self, ros, kind: str, arguments: list[str]):
        self.log = open(Path(ros["env"]["ROS_HOME"]) / f"{kind}-{time.monotonic_ns()}.log",
                        "w+")
        self.process = subprocess.Popen([sys.executable, "-m", "tempjax", "ros", kind,
                                         *arguments], env=ros["env"], cwd=ROOT,
                                        stdout=self.log, stderr=subprocess.STDOUT)

    def output(self) -> str:
        if not self.log.closed:
            self.log.flush()
        return Path(self.log.name).read_text()

    def stop(self) -> int:
        if self.process.poll() is None:
            self.process.send_signal(signal.SIGINT)
            try:
                self.process.wait(15)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait()
        self.log.close()
        return self.process.returncode


def _arguments(route, history: Path, *extra) -> list[str]:
    return ["--folder", str(route["folder"]), "--prefix", "stromovka", "--stc-file",
            str(history), "--stc-model-type", "Sum", "--stc-strategy-type", "Best",
            "--stc-strategy-param", str(STRATEGY_N), "--time", str(route["time"]), *extra]


class Listener:
    def __init__(self, rospy, topic, kind):
        self.messages = []
        self.subscriber = rospy.Subscriber(topic, kind, self.messages.append)

    def wait(self, count: int, timeout: float, what: str):
        _wait(lambda: len(self.messages) >= count, timeout, what)
        return self.messages[count - 1]

    def close(self):
        self.subscriber.unregister()


def _offline_selection(route, history_path: Path, map_index: int):
    """What the offline pipeline selects from map `map_index` at the view's time: Sum fitted
    on the history file, n_best within the map, and the scores."""
    history = tj.read_history(history_path)
    order = {feature_id: row for row, feature_id in enumerate(history.ids)}
    count = route["features"][map_index].num_features
    scores = np.asarray(tj.models.sum().predict(tj.fit(tj.models.sum(), history), route["time"]))
    ids = [f"{index}_{route['paths'][map_index]}" for index in range(count)]
    map_scores = np.array([scores[order[i]] if i in order else 0.0 for i in ids], np.float32)
    keep = np.asarray(strategies.n_best(map_scores, STRATEGY_N))
    return np.flatnonzero(keep), map_scores


def _publish(rospy, topic, kind, message, latch: bool = True):
    """Publish once a subscriber is connected; latched, so that a subscriber that connects
    later (a restarted node) gets it too."""
    publisher = rospy.Publisher(topic, kind, queue_size=10, latch=latch)
    # A node's start (importing jax, OpenCV and rospy, loading the route) takes long on a busy
    # machine; the generous timeouts only matter when something is wrong.
    _wait(lambda: publisher.get_num_connections() >= 1, STARTUP, f"a subscriber of {topic}")
    publisher.publish(message)
    return publisher


def test_messages_have_stroll_bearnav_md5sums(ros, tmp_path):
    from tempjax.ros import messages
    for name, md5 in STROLL_MD5.items():
        assert getattr(ros["msg"], name)._md5sum == md5
        assert getattr(ros["msg"], name)._type == f"stroll_bearnav/{name}"
    # A damaged cache entry is generated again.
    entry = messages._entry(tmp_path)
    messages._generate(entry)
    (entry / "stroll_bearnav" / "msg" / "_Feature.py").write_text("garbage")
    assert not messages._intact(entry)
    messages._generate(entry)
    assert messages._intact(entry)
    # No code is imported from an entry that other users can write.
    entry.chmod(0o777)
    with pytest.raises(ValueError, match="can be written by other users"):
        messages._import(entry)


def test_navigator_heading_matches_the_offline_pipeline(ros, route, tmp_path):
    rospy, msg = ros["rospy"], ros["msg"]
    from geometry_msgs.msg import Twist
    from sensor_msgs.msg import Image
    from std_msgs.msg import Float32
    history = tmp_path / "history.txt"
    shutil.copy(route["history"], history)
    gain = 0.002
    commands = Listener(rospy, "/cmd", Twist)
    infos = Listener(rospy, "/navigationInfo", msg.NavigationInfo)
    node = Node(ros, "navigator", _arguments(route, history, "--gain", str(gain), "--features",
                                             str(SETTINGS.num_features)))
    try:
        _publish(rospy, "/distance", Float32, Float32(float(PLACE - 1)))
        view = route["view"]
        image = Image(height=view.shape[0], width=view.shape[1], encoding="mono8",
                      step=view.shape[1], data=view.tobytes())
        image.header.stamp = rospy.Time(int(route["time"]))
        before = tj.read_history(history).num_observations
        camera = _publish(rospy, "/image", Image, image)
        info = infos.wait(1, STARTUP, "navigationInfo\n" + node.output())
        command = commands.wait(1, 10, "/cmd")
        camera.unregister()

        selected, _ = _offline_selection(route, route["history"], PLACE - 1)
        map_features = route["features"][PLACE - 1]
        chosen = vision.ImageFeatures(map_features.keypoints[selected],
                                      map_features.descriptors[selected])
        offline = navigate(chosen, view, SETTINGS)
        offline_error = abs(offline.shift - route["truth"])
        assert offline_error < 30.0  # the pair is one the offline pipeline gets right
        assert abs(info.diffRot - offline.shift) < 1e-3
        assert abs(info.diffRot - route["truth"]) <= max(offline_error, 30.0)
        assert abs(command.angular.z - gain * offline.shift) < 1e-6
        assert list(info.mapMatchEval) == offline.labels.tolist()
        assert len(info.map.feature) == len(selected)
        _wait(lambda: tj.read_history(history).num_observations == before + len(selected),
              30, "the labels in the history file")
        expected = _with_observations(tj.read_history(route["history"]), route, selected,
                                      offline.labels, int(route["time"]))
        offline_file = tmp_path / "offline.txt"
        tj.write_history(expected, offline_file)
        assert history.read_text() == offline_file.read_text()
    finally:
        commands.close()
        infos.close()
        assert node.stop() == 0, node.output()


def test_preprocessor_selects_learns_restarts_and_survives_a_master_restart(ros, route,
                                                                            tmp_path):
    rospy, msg = ros["rospy"], ros["msg"]
    from std_msgs.msg import Float32
    history = tmp_path / "history.txt"
    shutil.copy(route["history"], history)
    local_maps = Listener(rospy, "/localMap", msg.FeatureArray)
    node = Node(ros, "preprocessor", _arguments(route, history))
    try:
        distance = _publish(rospy, "/distance", Float32, Float32(float(PLACE - 1)))
        published = local_maps.wait(1, STARTUP, "the first local map\n" + node.output())
        selected, scores = _offline_selection(route, history, PLACE - 1)
        map_features = route["features"][PLACE - 1]
        assert published.id == str(route["paths"][PLACE - 1])
        assert len(published.feature) == len(selected) == STRATEGY_N
        sent = np.array([[f.x, f.y] for f in published.feature])
        np.testing.assert_allclose(sent, map_features.keypoints[selected, :2], rtol=1e-6)
        np.testing.assert_allclose([f.rating for f in published.feature], scores[selected])

        # The navigator's verdict on the published features: the labels of the view's
        # matches against them, voted as the navigator votes.
        chosen = vision.ImageFeatures(map_features.keypoints[selected],
                                      map_features.descriptors[selected])
        frame = navigate(chosen, route["view"], SETTINGS)
        stamp = int(route["time"])
        info = msg.NavigationInfo(map=published, mapMatchEval=frame.labels.tolist(),
                                  mapMatchIndex=frame.matches.view_index.tolist())
        info.view.header.stamp = rospy.Time(stamp)
        before = tj.read_history(history).num_observations
        # Not latched: a restarted node must not be handed the same verdict again.
        verdicts = _publish(rospy, "/navigationInfo", msg.NavigationInfo, info, latch=False)
        _wait(lambda: tj.read_history(history).num_observations > before, 30,
              "the history file to grow")
        after = tj.read_history(history)
        assert after.num_observations == before + len(selected)
        expected = _with_observations(tj.read_history(route["history"]), route, selected,
                                      frame.labels, stamp)
        offline = tmp_path / "offline.txt"
        tj.write_history(expected, offline)
        assert history.read_text() == offline.read_text()

        # Restart: the node resumes from the file, so its scores include what it learned.
        assert node.stop() == 0
        local_maps.messages.clear()
        node = Node(ros, "preprocessor", _arguments(route, history))
        distance.publish(Float32(float(PLACE - 1)))
        again = local_maps.wait(1, STARTUP, "the local map after the restart\n" + node.output())
        selected_again, scores_again = _offline_selection(route, history, PLACE - 1)
        assert len(again.feature) == len(selected_again)
        np.testing.assert_allclose([f.rating for f in again.feature],
                                   scores_again[selected_again])
        assert not np.array_equal(scores_again, scores)  # it did learn

        # rosmaster goes away: the connections made go on working.
        ros["master"].stop()
        info.view.header.stamp = rospy.Time(stamp + 1)
        info.map = again
        info.mapMatchEval = [1] * len(again.feature)
        observations = tj.read_history(history).num_observations
        _wait(lambda: verdicts.get_num_connections() >= 1, 20, "the restarted node")
        verdicts.publish(info)  # over the connection made before the master went
        _wait(lambda: tj.read_history(history).num_observations > observations, 30,
              "an observation while the master is down")
        # ... and back: the node registers again, so a publisher started after the restart
        # reaches it (its /distance moves it to another map, which it publishes).
        ros["master"].start()
        local_maps.messages.clear()
        late = subprocess.Popen(["rostopic", "pub", "-r", "5", "/distance", "std_msgs/Float32",
                                 f"data: {float(PLACE)}"], env=ros["env"],
                                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        try:
            _wait(lambda: _registered_at_master(ros, "/map_preprocessor", "/distance"), 30,
                  "the node's registration with the restarted master\n" + node.output())
            moved = local_maps.wait(1, 40, "the map of the late publisher's distance\n"
                                    + node.output())
        finally:
            late.terminate()
            late.wait(10)
        assert moved.id == str(route["paths"][PLACE])
        assert "registered again with the ROS master" in node.output()
    finally:
        local_maps.close()
        assert node.stop() == 0, node.output()


def _registered_at_master(ros, node: str, topic: str) -> bool:
    """Whether the master lists `node` among the subscribers of `topic`."""
    import rosgraph
    try:
        master = rosgraph.Master("/probe", master_uri=ros["env"]["ROS_MASTER_URI"])
        _, subscribers, _ = master.getSystemState()
    except Exception:
        return False
    return any(name == topic and node in nodes for name, nodes in subscribers)


def _with_observations(history, route, selected, labels, stamp):
    """`history` with one more observation (stamp, label) of each selected feature of the
    view's map, as the offline pipeline would write it."""
    ids = list(map(str, history.ids))
    rows = [ids.index(f"{index}_{route['paths'][PLACE - 1]}") for index in selected]
    times, states, mask = history.times, history.states, history.mask
    steps = mask.sum(axis=1)
    width = int(max(steps[rows].max() + 1, mask.shape[1]))
    new_times = np.zeros((len(ids), width))
    new_states = np.zeros((len(ids), width), np.int8)
    new_mask = np.zeros((len(ids), width), bool)
    new_times[:, : mask.shape[1]] = np.where(mask, times, 0)
    new_states[:, : mask.shape[1]] = states
    new_mask[:, : mask.shape[1]] = mask
    for row, label in zip(rows, labels):
        new_times[row, steps[row]] = stamp
        new_states[row, steps[row]] = label
        new_mask[row, steps[row]] = True
    return tj.History.from_events(new_times, new_states, new_mask, keypoints=history.keypoints,
                                  ids=history.ids)
