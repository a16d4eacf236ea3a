"""ROS bags written with rosbags for the tests: camera frames along a route with odometry or a
distance topic, in ROS 1 (.bag), ROS 2 sqlite3 or ROS 2 MCAP storage."""
from pathlib import Path

import cv2
import numpy as np

DAY_NS = 86400 * 10**9


def write_route_bag(path, images, storage="rosbag1", start_ns=1_700_000_000 * 10**9,
                    frames_per_place=4, spacing=1.0, source="odometry", encoding="mono8",
                    compressed=False, distance_type="std_msgs/msg/Float32", origin=(3.0, -2.0),
                    chunk_compression=None):
    """Write a bag of a robot driving straight along `images` (one per place, [H, W] uint8).

    Every place spans `spacing` metres, crossed in `frames_per_place` frames 0.1 s apart; each
    frame is that place's image on /camera/image (sensor_msgs/Image in `encoding`, or a PNG
    CompressedImage), preceded 1 ms earlier by the robot's position (/odom, nav_msgs/Odometry,
    from `origin` along x) or travelled distance (/distance, `distance_type`). The first frame
    of place L is the first at (L - 1) x spacing metres. chunk_compression: 'lz4' or 'bz2' for
    the chunks of a ROS 1 bag (`rosbag record --lz4|--bz2`). Returns the frames' stamps [ns].
    """
    from rosbags.typesys import Stores, get_typestore

    path = Path(path)
    ros1 = storage == "rosbag1"
    store = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
    types = store.types
    serialize = store.serialize_ros1 if ros1 else store.serialize_cdr
    image_type = "sensor_msgs/msg/CompressedImage" if compressed else "sensor_msgs/msg/Image"
    pose_type = "nav_msgs/msg/Odometry" if source == "odometry" else distance_type
    stamps = []
    writer = _writer(path, storage)
    if chunk_compression is not None:
        writer.set_compression(getattr(type(writer).CompressionFormat, chunk_compression.upper()))
    with writer:
        camera = writer.add_connection("/camera/image", image_type, typestore=store)
        pose = writer.add_connection("/odom" if source == "odometry" else "/distance", pose_type,
                                     typestore=store)
        frame = 0
        for place, image in enumerate(images):
            for step in range(frames_per_place):
                travelled = (place + step / frames_per_place) * spacing
                stamp = start_ns + frame * 10**8
                header = _header(types, frame, stamp, ros1)
                if source == "odometry":
                    message = _odometry(types, header, origin[0] + travelled, origin[1])
                else:
                    message = types[distance_type](data=travelled)
                writer.write(pose, stamp - 10**6, serialize(message, pose_type))
                writer.write(camera, stamp, serialize(
                    _image(types, header, image, encoding, compressed), image_type))
                stamps.append(stamp)
                frame += 1
    return stamps


def _writer(path: Path, storage: str):
    if storage == "rosbag1":
        from rosbags.rosbag1 import Writer
        return Writer(path)
    from rosbags.rosbag2 import StoragePlugin, Writer
    plugin = StoragePlugin.SQLITE3 if storage == "sqlite3" else StoragePlugin.MCAP
    return Writer(path, version=Writer.VERSION_LATEST, storage_plugin=plugin)


def _header(types, sequence, stamp, ros1):
    time = types["builtin_interfaces/msg/Time"](sec=stamp // 10**9, nanosec=stamp % 10**9)
    if ros1:
        return types["std_msgs/msg/Header"](seq=sequence, stamp=time, frame_id="camera")
    return types["std_msgs/msg/Header"](stamp=time, frame_id="camera")


def _image(types, header, grey, encoding, compressed):
    if compressed:
        ok, data = cv2.imencode(".png", grey)
        assert ok
        return types["sensor_msgs/msg/CompressedImage"](header=header, format="png",
                                                        data=data.reshape(-1))
    pixels = {"mono8": grey, "bgr8": cv2.cvtColor(grey, cv2.COLOR_GRAY2BGR),
              "rgb8": colour_rgb(grey)}.get(encoding, grey)
    height, width = grey.shape
    step = pixels.size // height
    return types["sensor_msgs/msg/Image"](header=header, height=height, width=width,
                                          encoding=encoding, is_bigendian=0, step=step,
                                          data=np.ascontiguousarray(pixels).reshape(-1))


def colour_rgb(grey):
    """An RGB image whose three channels differ (so that a swap of R and B shows)."""
    return np.ascontiguousarray(np.stack([grey, 255 - grey, grey // 2], axis=2))


def _odometry(types, header, x, y):
    point = types["geometry_msgs/msg/Point"](x=x, y=y, z=0.0)
    orientation = types["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0)
    pose = types["geometry_msgs/msg/PoseWithCovariance"](
        pose=types["geometry_msgs/msg/Pose"](position=point, orientation=orientation),
        covariance=np.zeros(36))
    still = types["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0)
    twist = types["geometry_msgs/msg/TwistWithCovariance"](
        twist=types["geometry_msgs/msg/Twist"](linear=still, angular=still),
        covariance=np.zeros(36))
    return types["nav_msgs/msg/Odometry"](header=header, child_frame_id="base_link", pose=pose,
                                          twist=twist)
