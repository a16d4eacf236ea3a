"""Whether ROS 1 (rospy, genpy, the standard messages) can be used, and where its files are."""
from __future__ import annotations

import importlib
import os
from pathlib import Path

# Debian's ROS 1 packages install the Python modules for the system Python and the message
# definitions under /usr/share/<package>/msg.
# (ros-std-msgs: the .msg definitions, std_msgs/Header.msg among them, that the generated messages
# include; the python3-* message packages hold only the generated modules.)
DEBIAN_PACKAGES = ("python3-rospy python3-genpy ros-core ros-std-msgs python3-sensor-msgs "
                   "python3-geometry-msgs")
_HINT = (f"ROS 1 is not installed (Debian: apt-get install {DEBIAN_PACKAGES}); for a virtual "
         "environment, make /usr/lib/python3/dist-packages visible to it (e.g. a .pth file "
         "holding that line)")
_MODULES = ("rospy", "genpy", "genmsg", "std_msgs.msg", "sensor_msgs.msg", "geometry_msgs.msg")


def require_ros(purpose: str) -> None:
    """Import rospy, genpy and the standard messages, or raise ImportError saying how to
    install them."""
    for name in _MODULES:
        try:
            importlib.import_module(name)
        except ImportError as error:
            raise ImportError(f"{purpose} needs '{name}': {_HINT}") from error


def header_definition() -> Path:
    """std_msgs/Header.msg, which FeatureArray includes (its text enters the md5sums)."""
    candidates = [Path(root) / "std_msgs" / "msg" / "Header.msg"
                  for root in os.environ.get("ROS_PACKAGE_PATH", "").split(os.pathsep) if root]
    candidates += [Path(prefix) / "share" / "std_msgs" / "msg" / "Header.msg"
                   for prefix in os.environ.get("CMAKE_PREFIX_PATH", "").split(os.pathsep)
                   if prefix]
    candidates.append(Path("/usr/share/std_msgs/msg/Header.msg"))
    for candidate in candidates:
        if candidate.is_file():
            return candidate
    raise ImportError(f"std_msgs/Header.msg not found (looked in "
                      f"{', '.join(str(c.parent) for c in candidates)}): {_HINT}")
