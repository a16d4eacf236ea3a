"""tempjax store: copy histories into a chunked store (zarr) and out of it."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from . import _options
from .predict import read_history_file

_NEEDS = (("zarr", "the history store"),)


def register(parser: argparse.ArgumentParser) -> None:
    parser.description = (
        "A history store (zarr v3; a folder or an fsspec URL) holds routes, each one History "
        "chunked by blocks of whole local maps and appendable one traversal at a time (needs the "
        "'scale' extra).")
    actions = parser.add_subparsers(dest="action", metavar="ACTION", required=True)
    importing = actions.add_parser(
        "import", help="add a history file to a store as a new route",
        epilog="example: tempjax store import history.npz fleet.zarr --route robot-7")
    importing.add_argument("history", metavar="HISTORY",
                           help="history file: .npz (History.save) or BearNav .txt")
    importing.add_argument("store", metavar="STORE", help="store folder or URL (created if absent)")
    importing.add_argument("--route", help="route name (default: the file's name without suffix)")
    importing.add_argument("--block-features", type=int, default=None, metavar="N",
                           help="feature slots per chunk, whole maps only (default: 65536)")
    importing.add_argument("--visit-chunk", type=int, default=None, metavar="N",
                           help="visits per chunk (default: 16)")
    importing.set_defaults(run=run_import)
    exporting = actions.add_parser(
        "export", help="write a route of a store to a history file",
        epilog="example: tempjax store export fleet.zarr --out history.txt --route robot-7")
    exporting.add_argument("store", metavar="STORE", help="store folder or URL")
    out = exporting.add_argument("--out", metavar="HISTORY",
                                 help="history file to write: .npz (lossless) or BearNav .txt")
    _options.add_out_positional(exporting, out, "HISTORY")
    exporting.add_argument("--route", help="route name (default: the store's only route)")
    exporting.set_defaults(run=run_export)


def run_import(args) -> int:
    from .. import store as history_store

    if "://" not in args.store:
        _options.check_folder(args.store, "STORE")
    _options.require(*_NEEDS)
    history = read_history_file(Path(args.history))
    options = {key: value for key, value in (("block_features", args.block_features),
                                             ("visit_chunk", args.visit_chunk))
               if value is not None}
    name = args.route or Path(args.history).stem
    route = history_store.open(args.store, mode="a").create(name, history, **options)
    print(f"imported {args.history} -> {args.store} route {name!r}: {route.num_features} features, "
          f"{route.num_steps} steps, {route.num_blocks} block(s)", file=sys.stderr)
    return 0


def run_export(args) -> int:
    from .. import store as history_store
    from ..io import write_history

    path = _options.check_file(_options.out_from_args(args, "tempjax store export", "HISTORY"),
                               suffixes=(".npz", ".txt"))
    _options.require(*_NEEDS)
    route = history_store.open(args.store, mode="r").route(args.route)
    history = route.to_history()
    with _options.output_file(path) as partial:
        if path.suffix == ".npz":
            history.save(partial)
        else:
            write_history(history, partial)
    print(f"exported {args.store} route {route.name!r} -> {path}", file=sys.stderr)
    return 0
