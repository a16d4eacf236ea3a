"""Recorded ROS bags read and written with `rosbags` (ROS 1 .bag, ROS 2 sqlite3 and MCAP; no ROS).

Import (`import_bags`): a camera topic's images placed along the route by travelled distance, as
BearNav's mapper places its local maps. The distance is the length of the path through the
nav_msgs/Odometry positions, or the value of a std_msgs/Float32|Float64 distance topic, both counted
from the bag's first distance message. Place L (1, 2, ...) is the first image received (bag time)
once the distance has reached (L - 1) x spacing metres. Every bag is one session; sessions are
numbered in the order of their recording times. Written, all or nothing, into one folder:

- format 'traversals' (the GRIEF layout `tempjax evaluate` reads): images/SSLL.png (session SS,
  place LL) and session_times.txt (every session's time: the header stamp of its first placed
  image, Unix seconds). Only the places every bag reaches are written (the others are reported).
  Bags hold no ground truth; ground_truth/angles.txt (all zeros) is written only when the user
  asserts that the views were taken at the map's headings (`assume_aligned`).
- format 'local-maps': BearNav local maps SS_<distance>.yaml (Image, Keypoints, Descriptors;
  read with `tempjax.datasets.read_route(DIR / "SS")`).

Both write bag_import.json: the bags, topics, spacing and every place's distance and time.

Export (`write_history_bag`): a History's states and observation times, one message per step.
"""
from __future__ import annotations

import collections
import json
import math
import os
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Iterator, NamedTuple, Sequence

import cv2
import numpy as np

from .. import _checks, _staging
from .._optional import require
from .._progress import progress
from ..datasets.local_maps import write_local_map
from ..vision import FeatureSettings, detect

FORMATS = ("traversals", "local-maps")
MARKER = "bag_import.json"  # a folder holding it is an earlier import and may be replaced
IMAGE_TYPES = ("sensor_msgs/msg/Image", "sensor_msgs/msg/CompressedImage")
ODOMETRY_TYPES = ("nav_msgs/msg/Odometry",)
DISTANCE_TYPES = ("std_msgs/msg/Float32", "std_msgs/msg/Float64")
# sensor_msgs/Image encodings: channels and the conversion to OpenCV's BGR(A) order.
ENCODINGS = {"mono8": (1, None), "8UC1": (1, None), "bgr8": (3, None), "8UC3": (3, None),
             "rgb8": (3, cv2.COLOR_RGB2BGR), "bgra8": (4, None), "8UC4": (4, None),
             "rgba8": (4, cv2.COLOR_RGBA2BGRA)}
STORAGES = ("rosbag1", "sqlite3", "mcap")
_MAX_NUMBER = 99  # the GRIEF layout numbers sessions and places with two digits
# A distance this close below a place reaches it (m): sums of positions and multiples of the
# spacing round differently.
_ROUNDING = 1e-6
_WORKERS = min(4, os.cpu_count() or 1)


class PlacedImage(NamedTuple):
    """One place of a bag: its number (1, 2, ...), the travelled distance (m) when its image came,
    the image's header stamp (ns; the bag time where the stamp is zero) and the image [H, W(, C)]
    uint8 (grey or BGR(A))."""

    place: int
    distance: float
    stamp: int
    image: np.ndarray


class SessionSummary(NamedTuple):
    """What one bag gave: its session number, path, time (Unix s), places found, places written,
    image messages read and the seconds spent."""

    session: int
    bag: Path
    time: float
    places_found: int
    places_written: int
    images_read: int
    seconds: float


def require_rosbags():
    """The `rosbags` package, or ImportError naming the `ros` extra."""
    return require("rosbags.highlevel", "reading and writing ROS bags")


def import_bags(bags: Sequence, out, images: str, spacing: float, odometry: str | None = None,
                distance: str | None = None, format: str = "traversals",
                assume_aligned: bool = False, settings: FeatureSettings = FeatureSettings(),
                show_progress: bool = True) -> list[SessionSummary]:
    """Import `bags` (paths: ROS 1 .bag files or ROS 2 bag folders) into the folder `out`.

    images: the sensor_msgs/Image or CompressedImage topic. odometry or distance (exactly one):
    a nav_msgs/Odometry or std_msgs/Float32|Float64 topic. spacing: metres between places.
    format: 'traversals' or 'local-maps' (see the module docstring). assume_aligned: write zero
    ground-truth offsets ('traversals' only). settings: features of the local maps.
    An unreadable bag raises ValueError naming it; `out` is then left as it was.
    """
    require_rosbags()
    if not len(bags):
        raise ValueError("bags: give at least one bag")
    if (odometry is None) == (distance is None):
        raise ValueError("give exactly one of odometry (a nav_msgs/Odometry topic) and distance "
                         "(a std_msgs/Float32 or Float64 topic)")
    if format not in FORMATS:
        raise ValueError(f"format must be one of {FORMATS}, got {format!r}")
    if assume_aligned and format != "traversals":
        raise ValueError("assume_aligned writes ground truth of the 'traversals' format; "
                         "local maps have none")
    spacing = _checks.positive("spacing", spacing)
    if not math.isfinite(spacing):
        raise ValueError(f"spacing must be finite, got {spacing!r}")
    settings = settings.checked()
    bags = [Path(bag) for bag in bags]
    if format == "traversals" and len(bags) > _MAX_NUMBER:
        raise ValueError(f"{len(bags)} bags, but the traversals layout numbers at most "
                         f"{_MAX_NUMBER} sessions")
    _staging.check_out(out, MARKER, "an earlier bag import")
    # Every bag is opened (and so checked) before any work; sessions follow the recording times.
    starts = {bag: _start_time(bag) for bag in bags}
    order = sorted(bags, key=lambda bag: (starts[bag], str(bag)))
    pose_topic = odometry if odometry is not None else distance
    sessions = []
    with (_staging.staged_folder(out, MARKER, "an earlier bag import") as folder,
          ThreadPoolExecutor(_WORKERS) as pool):
        writes = _Writes(pool)
        if format == "traversals":
            (folder / "images").mkdir()
        for number, bag in enumerate(order, start=1):
            started = time.perf_counter()
            placed = _Placed(bag, images, pose_topic, odometry is not None, spacing,
                             show_progress)
            places, counter = [], placed.images_read
            for item in placed:
                if format == "traversals":
                    if item.place > _MAX_NUMBER:
                        raise ValueError(f"{bag}: more than {_MAX_NUMBER} places at spacing "
                                         f"{spacing:g} m; the traversals layout numbers places "
                                         "with two digits: use a larger spacing or the local-maps "
                                         "format")
                    writes.submit(_write_image,
                                  folder / "images" / f"{number:02d}{item.place:02d}.png",
                                  item.image)
                else:
                    writes.submit(_write_local_map,
                                  folder / f"{number:02d}_{item.distance:.3f}.yaml", item.image,
                                  settings)
                places.append({"place": item.place, "distance": item.distance,
                               "time": item.stamp / 1e9})
            writes.finish()
            if not places:
                raise ValueError(f"{bag}: no image on {images} after the first message on "
                                 f"{pose_topic}; nothing to place")
            sessions.append({"session": number, "bag": str(bag), "time": places[0]["time"],
                             "images_read": counter(), "places": places,
                             "seconds": time.perf_counter() - started})
        written = _finish(folder, sessions, format, assume_aligned, description={
            "format": format, "images_topic": images, "odometry_topic": odometry,
            "distance_topic": distance, "spacing": spacing,
            "ground_truth": ("zero offsets, assumed by the user (assume_aligned)" if assume_aligned
                             else "none"),
            "features": settings._asdict() if format == "local-maps" else None})
    return [SessionSummary(s["session"], Path(s["bag"]), s["time"], len(s["places"]), count,
                           s["images_read"], s["seconds"]) for s, count in zip(sessions, written)]


def _finish(folder: Path, sessions: list, format: str, assume_aligned: bool,
            description: dict) -> list[int]:
    """Check the sessions' times, write the tables beside the images (in the traversals layout
    only the places every session reached stay) and bag_import.json; the places written of each
    session."""
    for earlier, later in zip(sessions, sessions[1:]):
        if later["time"] <= earlier["time"]:
            raise ValueError(f"{later['bag']}: its first placed image ({later['time']:.3f} s) is "
                             f"not after that of {earlier['bag']} ({earlier['time']:.3f} s); "
                             "sessions must be recorded at different times")
    written = [len(session["places"]) for session in sessions]
    if format == "traversals":
        common = min(written)
        for session in sessions:
            for extra in session["places"][common:]:
                (folder / "images" / f"{session['session']:02d}{extra['place']:02d}.png").unlink()
        (folder / "session_times.txt").write_text(
            "".join(f"{session['time']:.3f}\n" for session in sessions), encoding="utf-8")
        if assume_aligned:
            (folder / "ground_truth").mkdir()
            np.savetxt(folder / "ground_truth" / "angles.txt",
                       np.zeros((common, len(sessions))), fmt="%g")
        written = [common] * len(sessions)
    description["sessions"] = [
        {key: session[key] for key in ("session", "bag", "time", "images_read", "places")}
        | {"places_written": count} for session, count in zip(sessions, written)]
    (folder / MARKER).write_text(json.dumps(description, indent=1), encoding="utf-8")
    return written


class _Writes:
    """Files written on worker threads while the next images are read (OpenCV's encoders and
    detectors release the GIL); at most 2 x _WORKERS wait, so that a long bag does not pile up in
    memory. A failed write raises here, in the reading thread."""

    def __init__(self, pool: ThreadPoolExecutor):
        self._pool = pool
        self._pending = collections.deque()

    def submit(self, function, *arguments) -> None:
        self._pending.append(self._pool.submit(function, *arguments))
        while len(self._pending) > 2 * _WORKERS:
            self._pending.popleft().result()

    def finish(self) -> None:
        while self._pending:
            self._pending.popleft().result()


def _write_image(path: Path, image: np.ndarray) -> None:
    if not cv2.imwrite(str(path), image):
        raise ValueError(f"{path}: OpenCV could not write the image")


def _write_local_map(path: Path, image: np.ndarray, settings: FeatureSettings) -> None:
    write_local_map(path, detect(image, settings), image=image)


def _start_time(bag: Path) -> int:
    with _Bag(bag) as reader:
        return reader.call(lambda: reader.reader.start_time)


class _Bag:
    """An open bag whose reader's failures become one ValueError naming the bag."""

    def __init__(self, path: Path):
        self.path = path
        if not path.exists():
            raise ValueError(f"{path}: bag not found")
        highlevel = require_rosbags()
        typestores = require("rosbags.typesys", "reading ROS bags")
        ros1 = path.suffix == ".bag"
        # The fallback for bags that do not embed their message definitions.
        store = typestores.Stores.ROS1_NOETIC if ros1 else typestores.Stores.ROS2_HUMBLE
        self.reader = self.call(lambda: highlevel.AnyReader(
            [path], default_typestore=typestores.get_typestore(store)))

    def call(self, function):
        # A damaged file can fail anywhere inside the reader (its own errors, struct, sqlite3,
        # decompression, EOF, index errors...): whatever it raises, the user learns which bag.
        try:
            return function()
        except Exception as error:
            raise ValueError(f"{self.path}: not a readable bag ({_reason(error)})") from None

    def __enter__(self) -> "_Bag":
        self.call(self.reader.open)
        return self

    def __exit__(self, *exc) -> None:
        try:
            self.reader.close()
        except Exception:  # closing a damaged bag may fail again; the first error is the one
            pass

    def connections(self, topic: str, types: Sequence[str], role: str) -> list:
        found = [c for c in self.reader.connections if c.topic == topic]
        if not found:
            available = ", ".join(sorted({c.topic for c in self.reader.connections})) or "none"
            raise ValueError(f"{self.path}: no topic {topic} (topics: {available})")
        wrong = [c.msgtype for c in found if c.msgtype not in types]
        if wrong:
            raise ValueError(f"{self.path}: {topic} has type {wrong[0]}, but the {role} topic "
                             f"must be {' or '.join(types)}")
        return found

    def messages(self, connections) -> Iterator:
        stream = self.call(lambda: self.reader.messages(connections=connections))
        while True:
            item = self.call(lambda: next(stream, None))
            if item is None:
                return
            yield item

    def deserialize(self, raw, connection):
        return self.call(lambda: self.reader.deserialize(raw, connection.msgtype))


def _reason(error: BaseException) -> str:
    text = str(error).strip().splitlines()
    return f"{type(error).__name__}: {text[0]}" if text else type(error).__name__


class _Placed:
    """The placed images of one bag, read as they are iterated; `images_read()` counts the image
    messages seen so far."""

    def __init__(self, bag, images, pose_topic, is_odometry, spacing, show_progress):
        self._arguments = (bag, images, pose_topic, is_odometry, spacing, show_progress)
        self._count = 0

    def images_read(self) -> int:
        return self._count

    def __iter__(self) -> Iterator[PlacedImage]:
        bag, images, pose_topic, is_odometry, spacing, show_progress = self._arguments
        with _Bag(bag) as reader:
            image_connections = reader.connections(images, IMAGE_TYPES, "images")
            pose_connections = reader.connections(
                pose_topic, ODOMETRY_TYPES if is_odometry else DISTANCE_TYPES,
                "odometry" if is_odometry else "distance")
            total = sum(c.msgcount for c in image_connections + pose_connections)
            travelled = first = position = None
            place = 1
            with progress(total=total, desc=bag.name, enabled=show_progress,
                          unit="msg") as bar:
                for connection, timestamp, raw in reader.messages(image_connections
                                                                  + pose_connections):
                    bar.update(1)
                    if connection.topic == images:
                        self._count += 1
                        if travelled is None or travelled < (place - 1) * spacing - _ROUNDING:
                            continue  # not deserialised: only placed images are decoded
                        if travelled >= place * spacing - _ROUNDING:
                            raise ValueError(
                                f"{bag}: no image on {images} between {(place - 1) * spacing:g} "
                                f"and {place * spacing:g} m (place {place}; the next came at "
                                f"{travelled:.3f} m): the images are too sparse for spacing "
                                f"{spacing:g} m")
                        message = reader.deserialize(raw, connection)
                        stamp = message.header.stamp.sec * 10**9 + message.header.stamp.nanosec
                        yield PlacedImage(place, travelled, stamp or timestamp,
                                          decode_image(message, connection.msgtype, images, bag))
                        place += 1
                        continue
                    message = reader.deserialize(raw, connection)
                    if is_odometry:
                        point = message.pose.pose.position
                        current = np.array([point.x, point.y, point.z], np.float64)
                        if not np.isfinite(current).all():
                            raise ValueError(f"{bag}: {pose_topic} has a non-finite position "
                                             f"{current.tolist()} at bag time {timestamp} ns")
                        step = 0.0 if position is None else float(np.linalg.norm(current
                                                                                 - position))
                        position = current
                        travelled = step if travelled is None else travelled + step
                    else:
                        value = float(message.data)
                        if not math.isfinite(value):
                            raise ValueError(f"{bag}: {pose_topic} has the non-finite distance "
                                             f"{value!r} at bag time {timestamp} ns")
                        first = value if first is None else first
                        travelled = value - first


def decode_image(message, msgtype: str, topic: str = "?", bag="?") -> np.ndarray:
    """A sensor_msgs/Image or CompressedImage as uint8 [H, W] (grey) or [H, W, 3|4] (BGR(A));
    ValueError naming the encoding, topic and bag for anything else."""
    if msgtype.endswith("CompressedImage"):
        data = np.frombuffer(bytes(message.data), np.uint8)
        image = cv2.imdecode(data, cv2.IMREAD_UNCHANGED) if len(data) else None
        if image is None:
            raise ValueError(f"{bag}: {topic}: a CompressedImage (format {message.format!r}) that "
                             "OpenCV cannot decode")
        if image.dtype != np.uint8:
            raise ValueError(f"{bag}: {topic}: CompressedImage format {message.format!r} decodes "
                             f"to {image.dtype} pixels; only 8-bit images are supported")
        return image
    encoding = message.encoding
    if encoding not in ENCODINGS:
        raise ValueError(f"{bag}: {topic}: image encoding {encoding!r} is not supported "
                         f"(supported: {', '.join(ENCODINGS)})")
    channels, conversion = ENCODINGS[encoding]
    height, width, step = int(message.height), int(message.width), int(message.step)
    data = np.asarray(message.data, np.uint8).reshape(-1)
    if height == 0 or width == 0 or step < width * channels or len(data) < height * step:
        raise ValueError(f"{bag}: {topic}: image of {height} x {width} {encoding} with step "
                         f"{step} holds {len(data)} bytes; they do not agree")
    image = data[:height * step].reshape(height, step)[:, :width * channels]
    image = image.reshape(height, width, channels) if channels > 1 else image
    image = cv2.cvtColor(image, conversion) if conversion is not None else image
    return np.ascontiguousarray(image)


def write_history_bag(history, path, storage: str = "rosbag1",
                      topic: str = "/tempjax/history") -> None:
    """Write a History into a new bag for inspection (rqt_bag, Foxglove, `ros2 bag info`).

    One message per step t, at the bag time of the step's earliest observation:
    `<topic>/states` std_msgs/Int8MultiArray, the [F] states (+1 matched correctly, -1 matched
    incorrectly, 0 not matched or not observed), and `<topic>/times` std_msgs/Float64MultiArray,
    the [F] absolute observation times (s; NaN where not observed). A map-layout History adds one
    `<topic>/feature_map` std_msgs/Int32MultiArray ([F] local map of every feature) at the first
    step. storage: 'rosbag1' (path a .bag file), 'sqlite3' or 'mcap' (path a ROS 2 bag folder).
    Observation times must be non-negative (bag times are unsigned nanoseconds).
    """
    require_rosbags()
    from rosbags.typesys import Stores, get_typestore
    if storage not in STORAGES:
        raise ValueError(f"storage must be one of {STORAGES}, got {storage!r}")
    path = Path(path)
    if path.exists():
        raise ValueError(f"{path} exists; write_history_bag writes a new bag only")
    if storage == "rosbag1" and path.suffix != ".bag":
        raise ValueError(f"{path}: a ROS 1 bag's name must end in .bag")
    if not topic.startswith("/"):
        raise ValueError(f"topic must start with '/', got {topic!r}")
    feature_times = np.asarray(history.times, np.float64)
    mask = np.asarray(history.mask)
    states = np.asarray(history.states, np.int8)
    times = np.where(mask, feature_times, np.nan)
    if (times[mask] < 0).any():
        raise ValueError(f"history has observation times before 0 s (earliest "
                         f"{np.min(times[mask])!r}); bag times cannot hold them")
    # The bag time of a step: its earliest observation, else that of the step before.
    stamps, last = [], 0
    for step in range(history.num_steps):
        observed = times[:, step][mask[:, step]]
        last = int(round(float(observed.min()) * 1e9)) if len(observed) else last
        stamps.append(last)
    typestore = get_typestore(Stores.ROS1_NOETIC if storage == "rosbag1" else Stores.ROS2_HUMBLE)
    types = typestore.types

    def array(kind: str, values) -> object:
        layout = types["std_msgs/msg/MultiArrayLayout"](
            dim=[types["std_msgs/msg/MultiArrayDimension"](label="features", size=len(values),
                                                           stride=len(values))], data_offset=0)
        return types[f"std_msgs/msg/{kind}MultiArray"](layout=layout, data=values)

    serialize = typestore.serialize_ros1 if storage == "rosbag1" else typestore.serialize_cdr
    with _history_writer(path, storage) as writer:
        channels = {name: writer.add_connection(f"{topic}/{name}",
                                                f"std_msgs/msg/{kind}MultiArray",
                                                typestore=typestore)
                    for name, kind in (("states", "Int8"), ("times", "Float64"),
                                       ("feature_map", "Int32"))
                    if name != "feature_map" or history.feature_map is not None}
        if history.feature_map is not None:
            kind = "std_msgs/msg/Int32MultiArray"
            writer.write(channels["feature_map"], stamps[0] if stamps else 0, serialize(
                array("Int32", np.asarray(history.feature_map, np.int32)), kind))
        for step, stamp in enumerate(stamps):
            writer.write(channels["states"], stamp, serialize(
                array("Int8", np.ascontiguousarray(states[:, step])),
                "std_msgs/msg/Int8MultiArray"))
            writer.write(channels["times"], stamp, serialize(
                array("Float64", np.ascontiguousarray(times[:, step])),
                "std_msgs/msg/Float64MultiArray"))


def _history_writer(path: Path, storage: str):
    if storage == "rosbag1":
        from rosbags.rosbag1 import Writer
        return Writer(path)
    from rosbags.rosbag2 import StoragePlugin, Writer
    plugin = StoragePlugin.SQLITE3 if storage == "sqlite3" else StoragePlugin.MCAP
    return Writer(path, version=Writer.VERSION_LATEST, storage_plugin=plugin)
