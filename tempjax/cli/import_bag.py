"""tempjax import-bag: recorded ROS bags as a GRIEF-layout data set or BearNav local maps."""
from __future__ import annotations

import argparse
import time

from . import _options
from ._names import DETECTORS


def register(parser: argparse.ArgumentParser) -> None:
    parser.description = (
        "Read the camera images of ROS 1 (.bag) or ROS 2 (sqlite3 or MCAP folder) bags and "
        "place one every --spacing metres of travelled distance (from an odometry or a distance"
        " topic). Every bag is one session, numbered in the order of recording. --format "
        "traversals writes images/SSLL.png and session_times.txt (the layout `tempjax evaluate`"
        " reads); --format local-maps writes BearNav local maps SS_<distance>.yaml. Both write "
        "bag_import.json. All or nothing: a bag that cannot be read leaves OUT as it was. Needs"
        " the 'ros' extra.")
    parser.epilog = ("example: tempjax import-bag monday.bag friday.bag --images "
                     "/camera/image_raw --odometry /odom --spacing 2 --out park")
    parser.add_argument("bags", nargs="+", metavar="BAG",
                        help="ROS 1 .bag file or ROS 2 bag folder; one session each")
    parser.add_argument("--images", required=True, metavar="TOPIC",
                        help="sensor_msgs/Image or sensor_msgs/CompressedImage topic")
    source = parser.add_mutually_exclusive_group(required=True)
    source.add_argument("--odometry", metavar="TOPIC", help="nav_msgs/Odometry topic: the "
                        "distance is the length of the path through its positions")
    source.add_argument("--distance", metavar="TOPIC", help="std_msgs/Float32 or Float64 "
                        "topic of the travelled distance in metres (BearNav's /distance)")
    parser.add_argument("--spacing", required=True, type=float, metavar="METRES",
                        help="travelled distance between places")
    parser.add_argument("--out", required=True, metavar="DIR",
                        help="folder to write (created; an earlier import there is replaced)")
    parser.add_argument("--format", choices=("traversals", "local-maps"), default="traversals",
                        help="what to write (default: traversals)")
    parser.add_argument("--assume-aligned", action="store_true",
                        help="traversals only: write ground_truth/angles.txt with zero offsets, "
                             "asserting that every session saw each place at the map's heading "
                             "(bags record no ground truth; without this `tempjax evaluate` "
                             "refuses the data set)")
    parser.add_argument("--detector", choices=DETECTORS, default="orb",
                        help="local-maps only: feature detector (default: orb)")
    parser.add_argument("--features", type=int, default=2000, metavar="N",
                        help="local-maps only: features per map, at most (default: 2000)")
    parser.add_argument("--upper", type=float, default=None, metavar="FRACTION",
                        help="local-maps only: detect in the upper FRACTION of the image")
    _options.add_quiet(parser)
    parser.set_defaults(run=run)


def run(args) -> int:
    from ..ros import bag
    from ..vision import FeatureSettings

    _options.check_folder(args.out)
    _options.require(("rosbags", "reading ROS bags"), *_options.progress_bars(args.quiet))
    started = time.perf_counter()
    sessions = bag.import_bags(
        args.bags, args.out, images=args.images, spacing=args.spacing, odometry=args.odometry,
        distance=args.distance, format=args.format, assume_aligned=args.assume_aligned,
        settings=FeatureSettings(args.detector, args.features, args.upper),
        show_progress=not args.quiet)
    for session in sessions:
        dropped = session.places_found - session.places_written
        note = (f" ({dropped} beyond the shortest session not written)" if dropped else "")
        print(f"session {session.session:02d}: {session.bag} at {session.time:.3f} s, "
              f"{session.places_found} places{note}, {session.images_read} images read")
    images = sum(session.images_read for session in sessions)
    seconds = time.perf_counter() - started
    print(f"{images} images in {seconds:.1f} s ({images / max(seconds, 1e-9):.0f} images/s); "
          f"wrote {args.out}")
    return 0
