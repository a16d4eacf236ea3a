"""tempjax store: copy histories into a chunked store (zarr) and out of it."""
from __future__ import annotations

import sys
from pathlib import Path

from .predict import read_history_file


def register(commands) -> None:
    parser = commands.add_parser(
        "store", help="import histories into a chunked history store, or export them",
        description="A history store (zarr v3; a folder or an fsspec URL) holds routes, each one "
                    "History chunked by blocks of whole local maps and appendable one traversal "
                    "at a time (needs the 'scale' extra).")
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
        epilog="example: tempjax store export fleet.zarr history.txt --route robot-7")
    exporting.add_argument("store", metavar="STORE", help="store folder or URL")
    exporting.add_argument("history", metavar="HISTORY",
                           help="history file to write: .npz (lossless) or BearNav .txt")
    exporting.add_argument("--route", help="route name (default: the store's only route)")
    exporting.set_defaults(run=run_export)


def run_import(args) -> int:
    from .. import store as history_store

    _require_scale()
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

    _require_scale()
    path = Path(args.history)
    if path.suffix not in (".npz", ".txt"):
        raise ValueError(f"{path}: HISTORY must end in .npz or .txt")
    route = history_store.open(args.store, mode="r").route(args.route)
    history = route.to_history()
    if path.suffix == ".npz":
        history.save(path)
    else:
        write_history(history, path)
    print(f"exported {args.store} route {route.name!r} -> {path}", file=sys.stderr)
    return 0


def _require_scale() -> None:
    from .._optional import require

    require("zarr", "the history store")
