"""The live ROS 1 nodes: the temporal map preprocessor (a drop-in for stroll_bearnav's) and a
standalone navigator.

Preprocessor (topics as stroll_bearnav names them): on `/distance` (std_msgs/Float32, metres) it
publishes on `/localMap` (stroll_bearnav/FeatureArray, latched) the temporally local map of the
closest local map whenever that map changes, every selected feature with its predicted score as
`rating`; on `/navigationInfo` (stroll_bearnav/NavigationInfo) it reads which of the published
features the navigator matched correctly (+1), incorrectly (-1) or not at all (0)
(`mapMatchEval`, in the order of `map.feature`) and records them.

Navigator: on `/distance` as above; on `/image` (sensor_msgs/Image: mono8, bgr8, rgb8, bgra8,
rgba8) it matches the view against the selected features of the current map, votes the heading,
publishes `/cmd` (geometry_msgs/Twist, angular.z = gain x shift in px) and `/navigationInfo`
(the diagnostics, as stroll_bearnav's navigator fills them) and records the labels.

Both write every observation to the history file before the model learns it (see
`history_file`). ROS parameters (private, `~name`) are read once at start.
"""
from __future__ import annotations

import threading
import time as wallclock
import xmlrpc.client
from pathlib import Path

import numpy as np

from ..vision import FeatureSettings, ImageFeatures, grey
from . import environment, messages
from .navigation_frame import navigate
from .parameters import configuration
from .temporal_route import Selection, TemporalRoute

# (encoding, channels) of the images the navigator reads; the colour ones are converted to BGR
# order for OpenCV.
ENCODINGS = {"mono8": 1, "bgr8": 3, "rgb8": 3, "bgra8": 4, "rgba8": 4}
_KEYPOINT = ("x", "y", "size", "angle", "response", "octave")


def image_array(message) -> np.ndarray:
    """A sensor_msgs/Image as a grey uint8 array [H, W]; ValueError naming the encoding."""
    channels = ENCODINGS.get(message.encoding)
    if channels is None:
        raise ValueError(f"image encoding {message.encoding!r} is not supported (use one of "
                         f"{', '.join(ENCODINGS)})")
    height, width, step = message.height, message.width, message.step
    data = np.frombuffer(message.data, np.uint8)
    if step < width * channels or len(data) < height * step:
        raise ValueError(f"image of {width}x{height} {message.encoding} with step {step} holds "
                         f"{len(data)} bytes, too few")
    pixels = data[: height * step].reshape(height, step)[:, : width * channels]
    pixels = pixels.reshape(height, width, channels) if channels > 1 else pixels
    if message.encoding.startswith("rgb"):
        pixels = pixels[:, :, [2, 1, 0] + ([3] if channels == 4 else [])]
    return grey(pixels, "image")


class TemporalNode:
    """What both nodes share: the route, its history and model, the current map and its
    selection, and the messages. Callbacks run on rospy's threads; one lock orders them."""

    def __init__(self, rospy, params: dict):
        self.rospy = rospy
        self.msg = messages.message_module()
        self.config = configuration(params)
        self.fixed_time = params.get("time")
        self.route = TemporalRoute(params["folder"], params["prefix"], params["stc_file"],
                                   self.config, seed=int(params.get("seed") or 0))
        self.lock = threading.Lock()
        self.selection: Selection | None = None
        self.local_map = None
        self.distance = 0.0
        self.map_changes = 0
        self._keys = [self._keypoint_index(local.keypoints) for local in self.route.maps]
        self.map_publisher = rospy.Publisher("/localMap", self.msg.FeatureArray, queue_size=1,
                                             latch=True)

    # -- time -------------------------------------------------------------------------------

    def prediction_time(self) -> float:
        """stroll_bearnav predicts at the current time, or at a configured one (`~time`)."""
        return float(self.fixed_time) if self.fixed_time else self.rospy.get_time()

    def observation_time(self, *stamps) -> int:
        """Whole seconds (as stroll_bearnav's history holds them) of the first non-zero stamp,
        else now."""
        for stamp in stamps:
            if stamp.secs or stamp.nsecs:
                return int(stamp.secs)
        return int(self.rospy.get_time())

    # -- the local map ------------------------------------------------------------------------

    def on_distance(self, message) -> None:
        with self.lock:
            self.distance = float(message.data)
            index = self.route.map_at(self.distance)
            if self.selection is not None and self.selection.map_index == index:
                return
            self.select(index)
            self.map_changes += 1
            self.map_publisher.publish(self.local_map)
            self.rospy.loginfo("map %d at %.3f m: %d of %d features selected (%s)", index,
                               self.route.distances[index], len(self.selection.features),
                               len(self.route.maps[index].keypoints), self.config.description)

    def select(self, map_index: int) -> None:
        """Select the temporally local map of `map_index` now, and its message."""
        self.selection = self.route.select(map_index, self.prediction_time())
        self.local_map = self.feature_array(self.selection)

    def feature_array(self, selection: Selection):
        local = self.route.maps[selection.map_index]
        array = self.msg.FeatureArray()
        array.header.stamp = self.rospy.Time.now()
        array.distance = float(self.route.distances[selection.map_index])
        array.id = self.route.map_name(selection.map_index)
        descriptors = local.descriptors.astype(np.float32)
        keypoints, class_id = local.keypoints.tolist(), local.class_id.tolist()
        array.feature = [self.feature(keypoints[index], class_id[index],
                                      descriptors[index].tolist(), score)
                         for index, score in zip(selection.features.tolist(),
                                                 selection.scores.tolist())]
        return array

    def feature(self, keypoint, class_id: int, descriptor: list, rating: float):
        """A Feature message (set field by field: genpy's keyword constructor is ~20x slower,
        which at 2000 features a frame is tens of ms)."""
        feature = self.msg.Feature()
        (feature.x, feature.y, feature.size, feature.angle, feature.response,
         octave) = keypoint
        feature.octave, feature.class_id = int(octave), class_id
        feature.descriptor, feature.rating = descriptor, rating
        return feature

    @staticmethod
    def _keypoint_index(keypoints) -> dict:
        # A feature comes back from the navigator as the float32 keypoint it was sent as.
        rows = np.asarray(keypoints, np.float64)
        table = {}
        for index, row in enumerate(rows):
            table.setdefault(_key(row), index)
        return table

    def map_features(self, array) -> tuple[int, np.ndarray]:
        """(map index, [K] feature indices) of the features of a FeatureArray this node sent."""
        names = [self.route.map_name(i) for i in range(self.route.num_maps)]
        if array.id in names:
            index = names.index(array.id)
        else:
            base = [Path(name).name for name in names]
            if Path(array.id).name not in base:
                raise ValueError(f"map {array.id!r} is not a local map of this route")
            index = base.index(Path(array.id).name)
        table = self._keys[index]
        features = []
        for position, feature in enumerate(array.feature):
            found = table.get(_key([getattr(feature, name) for name in _KEYPOINT]))
            if found is None:
                raise ValueError(f"feature {position} of map {array.id!r} (x={feature.x:g}, "
                                 f"y={feature.y:g}) is not one of the map's features")
            features.append(found)
        return index, np.array(features, np.int64)


def _key(row) -> tuple:
    return tuple(np.asarray(row, np.float32)[:5].tolist()) + (int(row[5]),)


class PreprocessorNode(TemporalNode):
    """The map preprocessor's temporal branch (see the module docstring)."""

    def __init__(self, rospy, params: dict):
        super().__init__(rospy, params)
        from std_msgs.msg import Float32
        self.observed = 0
        rospy.Subscriber("/distance", Float32, self.on_distance, queue_size=1)
        rospy.Subscriber("/navigationInfo", self.msg.NavigationInfo, self.on_navigation,
                         queue_size=100)

    def on_navigation(self, message) -> None:
        try:
            with self.lock:
                index, features = self.map_features(message.map)
                states = np.asarray(message.mapMatchEval, np.int64)
                if len(states) != len(features):
                    raise ValueError(f"mapMatchEval has {len(states)} entries but map has "
                                     f"{len(features)} features")
                when = self.observation_time(message.view.header.stamp,
                                             message.map.header.stamp)
                self.route.observe(index, features, states, when)
                self.observed += len(features)
        except ValueError as error:
            self.rospy.logerr("navigationInfo ignored: %s", error)


class NavigatorNode(TemporalNode):
    """The standalone navigator (see the module docstring)."""

    def __init__(self, rospy, params: dict):
        super().__init__(rospy, params)
        from geometry_msgs.msg import Twist
        from sensor_msgs.msg import Image
        from std_msgs.msg import Float32
        self.Twist = Twist
        self.gain = float(params.get("gain") or 0.0)
        self.settings = FeatureSettings(params.get("detector") or "orb",
                                        int(params.get("features") or 2000),
                                        params.get("upper") or None).checked()
        self.ratio = float(params.get("ratio") or 0.8)
        self.max_dy = float(params.get("max_dy") or 50.0)
        self.commanded_at = self.published_at = None  # perf_counter at the last publishes
        self.view_descriptors = bool(params.get("view_descriptors"))
        self.command = rospy.Publisher("/cmd", Twist, queue_size=1)
        self.info = rospy.Publisher("/navigationInfo", self.msg.NavigationInfo, queue_size=10)
        rospy.Subscriber("/distance", Float32, self.on_distance, queue_size=1)
        rospy.Subscriber("/image", Image, self.on_image, queue_size=1, buff_size=1 << 24)

    def on_image(self, message) -> None:
        try:
            with self.lock:
                if self.selection is None:
                    return  # no distance yet, so no map
                self.frame(image_array(message), message.header.stamp)
        except ValueError as error:
            self.rospy.logerr("image ignored: %s", error)

    def frame(self, image, stamp) -> float:
        """Navigate one frame: publish the correction and the diagnostics, record the labels;
        returns the shift (px)."""
        selection = self.selection
        local = self.route.maps[selection.map_index]
        chosen = ImageFeatures(local.keypoints[selection.features],
                               local.descriptors[selection.features])
        frame = navigate(chosen, image, self.settings, self.ratio, self.max_dy)
        twist = self.Twist()
        twist.angular.z = self.gain * frame.shift
        self.command.publish(twist)  # the correction first: its latency is what steers
        self.commanded_at = wallclock.perf_counter()
        self.info.publish(self.navigation_info(selection, frame, stamp))
        self.published_at = wallclock.perf_counter()
        self.route.observe(selection.map_index, selection.features, frame.labels,
                           self.observation_time(stamp))
        return frame.shift

    def navigation_info(self, selection: Selection, frame, stamp):
        info = self.msg.NavigationInfo()
        info.map = self.local_map
        info.view.header.stamp = stamp
        info.view.distance = self.distance
        # The view's keypoints without descriptors (nobody downstream matches them again;
        # ~view_descriptors sends them too, at some 100 ms per frame of 2000 ORB features).
        descriptors = (frame.view.descriptors.astype(np.float32).tolist()
                       if self.view_descriptors else [[]] * frame.view.num_features)
        info.view.feature = [self.feature(row, -1, descriptor, 0.0) for row, descriptor
                             in zip(frame.view.keypoints.tolist(), descriptors)]
        matched = frame.matches.matched
        info.histogram = np.asarray(frame.vote.histogram).astype(int).tolist()
        info.mapMatchIndex = frame.matches.view_index.astype(int).tolist()
        info.mapMatchEval = frame.labels.astype(int).tolist()
        info.correct = int((frame.labels == 1).sum())
        info.matches = int(matched.sum())
        info.ratio = info.correct / max(info.matches, 1)
        info.distance = self.distance
        info.diffRot = frame.shift
        info.mapChanges = self.map_changes
        info.updated = True
        return info


class MasterWatch:
    """Registers the node again with a ROS master that was restarted.

    rospy registers a node's topics once; a master that restarts knows nothing of them, so new
    peers never connect (connections made before keep working). Every `period` s this asks the
    master whether it knows the node's publications and subscriptions; after an outage it
    registers them again (as rospy's own registration does) and hands each subscription its
    publishers, so that the node resumes talking to nodes started after the restart.
    """

    def __init__(self, rospy, period: float = 1.0):
        import rosgraph
        self.rospy = rospy
        self.period = period
        self.master = rosgraph.Master(rospy.get_name())
        self.reregistrations = 0
        thread = threading.Thread(target=self.run, daemon=True, name="master-watch")
        thread.start()

    def run(self) -> None:
        reachable, missing = True, 0
        while not self.rospy.is_shutdown():
            wallclock.sleep(self.period)
            try:
                publishers, subscribers, _ = self.master.getSystemState()
            except Exception:  # any failure to reach the master is an outage
                if reachable:
                    self.rospy.logwarn("ROS master unreachable; publishing and subscribing go "
                                       "on over the connections already made")
                reachable = False
                continue
            registered = self._registered(publishers, subscribers)
            missing = 0 if registered else missing + 1
            # A master seen again after an outage may be a new one that knows nothing of the
            # node, whether or not a poll saw rospy's registration before the outage (the
            # master may have gone first). Without an outage, a topic missing at one poll may
            # be one rospy is registering at that moment; missing at two, the master restarted
            # between polls.
            if not registered and (not reachable or missing >= 2):
                self.register()
            reachable = True

    def _registered(self, publishers, subscribers) -> bool:
        name = self.rospy.get_name()
        mine = {topic for topic, nodes in publishers + subscribers if name in nodes}
        from rospy.impl.registration import get_topic_manager
        manager = get_topic_manager()
        wanted = {topic for topic, _ in manager.get_publications() + manager.get_subscriptions()}
        return wanted <= mine

    def register(self) -> None:
        from rospy.impl.registration import get_topic_manager
        manager = get_topic_manager()
        uri = self.rospy.get_node_uri()
        try:
            for topic, kind in manager.get_publications():
                self.master.registerPublisher(topic, kind, uri)
            node = xmlrpc.client.ServerProxy(uri)
            for topic, kind in manager.get_subscriptions():
                publishers = self.master.registerSubscriber(topic, kind, uri)
                node.publisherUpdate("/master", topic, publishers)
        except Exception as error:  # the master went again: the next round retries
            self.rospy.logwarn("registering with the ROS master failed: %s", error)
            return
        self.reregistrations += 1
        self.rospy.loginfo("registered again with the ROS master")


NODES = {"preprocessor": PreprocessorNode, "navigator": NavigatorNode}


def run(kind: str, defaults: dict, argv=None) -> None:
    """Start node `kind` ('preprocessor' or 'navigator') and spin until shutdown. Every private
    ROS parameter present overrides the same name in `defaults`."""
    environment.require_ros(f"tempjax ros {kind}")
    configuration(defaults)  # a wrong model or strategy on the command line fails at once
    import rosgraph
    import rospy
    if not rosgraph.is_master_online():
        # rospy gives up at once without a master; like roscpp's nodes, wait for one.
        print(f"tempjax ros {kind}: waiting for the ROS master at {rosgraph.get_master_uri()}",
              flush=True)
        while not rosgraph.is_master_online():
            wallclock.sleep(0.5)
    rospy.init_node("map_preprocessor" if kind == "preprocessor" else "tempjax_navigator",
                    argv=argv)
    params = {name: rospy.get_param(f"~{name}", value) for name, value in defaults.items()}
    missing = [name for name in ("folder", "prefix", "stc_file") if not params.get(name)]
    if missing:
        raise ValueError(f"parameter(s) {', '.join(missing)} not set (private parameters "
                         f"~{', ~'.join(missing)} or the command-line options)")
    node = NODES[kind](rospy, params)
    MasterWatch(rospy)
    rospy.loginfo("tempjax %s ready: %d local maps, history %s (%d observations), %s", kind,
                  node.route.num_maps, node.route.history.path,
                  node.route.history.num_observations, node.config.description)
    rospy.spin()
