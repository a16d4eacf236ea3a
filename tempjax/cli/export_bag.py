"""tempjax export-bag: a History's states and observation times written into a bag."""
from __future__ import annotations

import argparse
from pathlib import Path

from . import _options


def register(parser: argparse.ArgumentParser) -> None:
    parser.description = (
        "Write HISTORY (a History .npz written by History.save, or a BearNav history .txt) into "
        "a new bag: per step, <topic>/states (std_msgs/Int8MultiArray: +1 matched correctly, -1 "
        "incorrectly, 0 not) and <topic>/times (std_msgs/Float64MultiArray: observation times in "
        "s, NaN where not observed); a map-layout history adds <topic>/feature_map once. Needs "
        "the 'ros' extra.")
    parser.epilog = "example: tempjax export-bag history.npz --out history.bag"
    parser.add_argument("history", metavar="HISTORY", help="history file (.npz or .txt)")
    parser.add_argument("--out", required=True, metavar="BAG",
                        help="new bag: a .bag file (rosbag1) or a folder (sqlite3, mcap)")
    parser.add_argument("--storage", choices=("rosbag1", "sqlite3", "mcap"), default=None,
                        help="bag format (default: rosbag1 for a .bag name, else sqlite3)")
    parser.add_argument("--topic", default="/tempjax/history",
                        help="topic prefix (default: /tempjax/history)")
    parser.set_defaults(run=run)


def run(args) -> int:
    from ..ros import bag
    from .predict import read_history_file

    out = Path(args.out)
    storage = args.storage or ("rosbag1" if out.suffix == ".bag" else "sqlite3")
    if storage == "rosbag1":
        _options.check_file(out)
    else:
        _options.check_folder(out)
    _options.require(("rosbags", "writing ROS bags"))
    history = read_history_file(Path(args.history))
    bag.write_history_bag(history, out, storage=storage, topic=args.topic)
    print(f"wrote {history.num_steps} steps of {history.num_features} features to {out}")
    return 0
