"""tempjax ros: the live ROS 1 nodes (the temporal map preprocessor, a standalone navigator)."""
from __future__ import annotations

import argparse

from . import _options

_COMMON = (
    ("folder", None, "folder of the local maps <prefix>_<distance>.yaml"),
    ("prefix", None, "name of the route (the maps' file prefix)"),
    ("stc_file", None, "the history file (BearNav text format; created if absent)"),
    ("stc_model_type", "Sum", "stroll_bearnav model: Sum, W_Sum, Mov_Avg, Fremen, Dummy"),
    ("stc_model_param", 0.0, "its parameter: w of W_Sum, tau (s) of Mov_Avg, order of Fremen"),
    ("stc_strategy_type", "Best", "stroll_bearnav strategy: Best, Quantile, Monte_Carlo"),
    ("stc_strategy_param", 100.0, "its parameter: n of Best and Monte_Carlo, the fraction "
                                  "dropped of Quantile"),
    ("model", None, "a tempjax model by name (any of `tempjax predict --help`), instead of "
                    "stc_model_type"),
    ("model_params", None, "its parameters, a dictionary (ROS parameter only)"),
    ("strategy", None, "a tempjax strategy (n_best:500, quantile:0.5, monte_carlo:250, all), "
                       "instead of stc_strategy_type"),
    ("time", None, "predict at this time (s) instead of the current ROS time"),
    ("seed", 0, "seed of the Monte-Carlo draws"),
)
_NAVIGATOR = (
    ("gain", 0.001, "angular.z of /cmd per pixel of shift (rad/s/px)"),
    ("detector", "orb", "features of the camera image: orb or sift (as the maps)"),
    ("features", 2000, "features per camera image, at most"),
    ("upper", None, "use only the upper fraction of the camera image"),
    ("ratio", 0.8, "ratio test of the matching"),
    ("max_dy", 50.0, "drop matches whose vertical difference exceeds this (px)"),
    ("view_descriptors", False, "send the view's descriptors in /navigationInfo too"),
)
_TYPES = {"stc_model_param": float, "stc_strategy_param": float, "time": float,
          "seed": _options.seed, "gain": float, "view_descriptors": _options.boolean,
          "features": int, "upper": float, "ratio": float, "max_dy": float}


def register(parser: argparse.ArgumentParser) -> None:
    parser.description = (
        "ROS 1 nodes (rospy; Debian: python3-rospy ros-core). Every option is also a private "
        "ROS parameter of the same name (~folder, ~stc_model_type, ...), which wins where set. "
        "ROS remappings (topic:=other) and _param:=value arguments are passed to rospy.")
    kinds = parser.add_subparsers(dest="kind", metavar="NODE", required=True)
    helps = {"preprocessor": "the temporal map preprocessor (a drop-in for stroll_bearnav's "
                             "map_preprocessor): /distance -> /localMap, learns from "
                             "/navigationInfo",
             "navigator": "a standalone navigator: /image and /distance -> /cmd and "
                          "/navigationInfo, learning from its own matches"}
    for kind, text in helps.items():
        sub = kinds.add_parser(kind, help=text, description=text)
        for name, default, about in _COMMON + (_NAVIGATOR if kind == "navigator" else ()):
            if name == "model_params":
                continue
            sub.add_argument(f"--{name.replace('_', '-')}", dest=name, default=default,
                             type=_TYPES.get(name, str), metavar=name.upper(),
                             help=about + ("" if default is None else f" (default: {default})"))
        sub.add_argument("remappings", nargs="*", metavar="NAME:=VALUE",
                         help="ROS remappings (/image:=/camera/image) and private parameters "
                              "(_stc_file:=history.txt), as rosrun passes them")
        sub.set_defaults(run=run)


def run(args) -> int:
    from ..ros import node
    table = _COMMON + (_NAVIGATOR if args.kind == "navigator" else ())
    defaults = {name: getattr(args, name, None) for name, _, _ in table}
    for argument in args.remappings:
        if ":=" not in argument:
            raise ValueError(f"argument {argument!r} is neither an option nor a NAME:=VALUE "
                             "remapping")
    node.run(args.kind, defaults, argv=["tempjax"] + list(args.remappings))
    return 0
