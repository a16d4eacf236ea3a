"""Per-frame latency of the live navigator (`tempjax ros navigator`) at 10 Hz.

A rosmaster on a free loopback port; the navigator node in this process with a local map of 1000
ORB features (a Stromovka image of session 1) and n_best 500; this process also subscribes to its
/cmd and /navigationInfo, so that every publish serializes and sends. Frames are the images of
the same place in the other sessions (cycled), handed to the node's frame step every 0.1 s, and
before each the local map is selected again (as at a map change). Per frame it times:

- select: predict the map's scores and pick the features (`TemporalRoute.select`);
- to /cmd: from the start of the selection to the correction sent (detect, match, vote, label,
  publish /cmd: the latency that steers);
- to publish: the same to /navigationInfo sent too (its ~2500 features are serialized by genpy
  in Python);
- frame: detect the view's features, match, vote, label, publish /cmd and /navigationInfo, and
  write the labels to the history file (the node's `frame`);
- of which navigate (detect + match + vote + label, `navigation_frame.navigate`) and the history
  write (`HistoryFile.append`: the whole file, fsynced, as stroll_bearnav's listener rewrites it)
  are timed again alone on the same inputs.

Prints p50 and p99 (ms) of each. Run: python -m benchmarks.bench_ros [--frames 100]
"""
from __future__ import annotations

import argparse
import os
import shutil
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

MAP_FEATURES = 1000
SELECTED = 500
RATE_HZ = 10.0
TIMINGS = ("select", "to /cmd", "to publish", "frame", "navigate", "history write")


def _free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def run(frames: int, data: Path) -> dict:
    from tempjax import vision
    from tempjax.datasets import write_local_map
    from tempjax.datasets.grief import load_grief
    from tempjax.ros import node as ros_node
    from tempjax.ros.navigation_frame import navigate

    work = Path(tempfile.mkdtemp(prefix="bench-ros-"))
    port = _free_port()
    os.environ.update(ROS_MASTER_URI=f"http://127.0.0.1:{port}", ROS_IP="127.0.0.1",
                      ROS_HOME=str(work), ROS_LOG_DIR=str(work / "log"))
    master = subprocess.Popen(["rosmaster", "--core", "-p", str(port)],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        dataset = load_grief(data / "stromovka")
        settings = vision.FeatureSettings("orb", MAP_FEATURES)
        map_image = vision.read_image(dataset.images[0, 0])
        write_local_map(work / "route_0.000.yaml", vision.detect(map_image, settings),
                        image=map_image)
        views = [vision.read_image(path) for path in dataset.images[0, 1:]]
        import rospy
        rospy.init_node("tempjax_navigator", disable_signals=True)
        params = {"folder": str(work), "prefix": "route", "stc_file": str(work / "h.txt"),
                  "strategy": f"n_best:{SELECTED}", "features": 2000, "gain": 0.001}
        navigator = ros_node.NavigatorNode(rospy, params)
        received = []
        from geometry_msgs.msg import Twist
        rospy.Subscriber("/cmd", Twist, received.append)
        rospy.Subscriber("/navigationInfo", navigator.msg.NavigationInfo, lambda m: None)
        deadline = time.monotonic() + 20
        while (navigator.command.get_num_connections() < 1
               or navigator.info.get_num_connections() < 1) and time.monotonic() < deadline:
            time.sleep(0.05)
        timings = {name: [] for name in TIMINGS}
        period = 1.0 / RATE_HZ
        start = time.perf_counter()
        for index in range(frames + 3):  # the first frames compile: not counted
            view = views[index % len(views)]
            stamp = rospy.Time(1_000_000 + index)
            tick = time.perf_counter()
            navigator.fixed_time = 1_000_000.0 + index
            navigator.select(0)
            selected = time.perf_counter()
            navigator.frame(view, stamp)
            done = time.perf_counter()
            if index >= 3:
                timings["select"].append(selected - tick)
                timings["to /cmd"].append(navigator.commanded_at - tick)
                timings["to publish"].append(navigator.published_at - tick)
                timings["frame"].append(done - selected)
            start += period
            time.sleep(max(0.0, start - time.perf_counter()))
        local = navigator.route.maps[0]
        selection = navigator.selection
        chosen = vision.ImageFeatures(local.keypoints[selection.features],
                                      local.descriptors[selection.features])
        history = navigator.route.history
        rows = navigator.route.rows[selection.features]
        for index in range(frames):
            view = views[index % len(views)]
            tick = time.perf_counter()
            result = navigate(chosen, view, navigator.settings)
            middle = time.perf_counter()
            history.append(rows, 2_000_000 + index, result.labels)
            timings["navigate"].append(middle - tick)
            timings["history write"].append(time.perf_counter() - middle)
        rospy.signal_shutdown("benchmark done")
        return {"frames": frames, "published": len(received),
                "history observations": history.num_observations,
                **{name: (float(np.percentile(values, 50)) * 1e3,
                          float(np.percentile(values, 99)) * 1e3)
                   for name, values in timings.items()}}
    finally:
        master.terminate()
        master.wait(10)
        shutil.rmtree(work, ignore_errors=True)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.bench_ros",
                                     description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=100, help="timed frames (default: 100)")
    parser.add_argument("--data", default=os.environ.get(
        "TEMPJAX_DATA", str(Path(__file__).resolve().parents[2] / "shared" / "data")),
        help="the shared data folder (with stromovka/)")
    args = parser.parse_args(argv)
    if shutil.which("rosmaster") is None:
        print("rosmaster is not on PATH (Debian: apt-get install ros-core)", file=sys.stderr)
        return 2
    result = run(args.frames, Path(args.data))
    print(f"navigator at {RATE_HZ:g} Hz, local map of {MAP_FEATURES} ORB features, n_best "
          f"{SELECTED}, camera images 1024x384 with up to 2000 ORB features; "
          f"{result['frames']} frames, {result['published']} /cmd received")
    for name in TIMINGS:
        p50, p99 = result[name]
        print(f"  {name:14s} p50 {p50:7.1f} ms   p99 {p99:7.1f} ms")
    print(f"  history file at the end: {result['history observations']} observations")
    return 0


if __name__ == "__main__":
    sys.exit(main())
