"""tempjax predict: fit a temporal model on a history and score every feature at given times."""
from __future__ import annotations

import argparse
import csv
import json
import sys
from pathlib import Path

import numpy as np

from .._time import parse_time
from . import _options
from ._names import MODELS

_PREFIX = "param_"


def register(parser: argparse.ArgumentParser) -> None:
    parser.description = (
        "Fit a temporal model on HISTORY (a History .npz written by History.save, or a BearNav "
        "history .txt) and write the score of every feature at every --at time. HISTORY may "
        "also be a history store (tempjax store import; a .zarr folder or URL): it is then "
        "scored block by block on a Dask cluster into --out SCORES.zarr (needs the 'scale' "
        "extra).")
    parser.epilog = ("example: tempjax predict history.npz --model fremen --order 2 "
                     "--at 2024-05-01T08:00 --at 1714600000 --out scores.csv")
    parser.add_argument("history", metavar="HISTORY",
                        help="history file (.npz or .txt) or history store (.zarr)")
    add_model_arguments(parser)
    parser.add_argument("--at", action="append", required=True, metavar="TIME",
                        help="prediction time: unix seconds or an ISO 8601 date (UTC unless it "
                             "says otherwise); repeat for several times")
    parser.add_argument("--out", metavar="FILE",
                        help="scores.npz (scores [F, Q], times, ids) or scores.csv "
                             "(default: CSV on standard output); for a store: SCORES.zarr")
    scale = parser.add_argument_group("history stores")
    scale.add_argument("--route", help="route of the store (default: its only route)")
    where = scale.add_mutually_exclusive_group()
    where.add_argument("--scheduler", metavar="ADDRESS",
                       help="Dask scheduler of an existing cluster, e.g. tcp://10.0.0.5:8786")
    where.add_argument("--workers", type=int, metavar="N",
                       help="worker processes of the local cluster (default: the cores)")
    parser.set_defaults(run=run)


def add_model_arguments(parser: argparse.ArgumentParser) -> None:
    """--model and the options every registered model declares (shared by the commands that
    build a model); an option several models declare appears once. The values are read when the
    command runs, as the chosen model declares (`model_from_args`)."""
    table = model_options(getattr(parser, "help_only", False))
    parser.add_argument("--model", default="fremen", choices=list(table),
                        help="temporal model (default: fremen)")
    options = parser.add_argument_group(
        "model parameters", "each applies to the models named; 'none' where a model takes it; "
                            "booleans: true/false, yes/no, on/off or 1/0")
    for name, users in _option_users(table).items():
        described = "; ".join(f"{model}: {about} (default {default})"
                              for model, about, default in users)
        action = options.add_argument(_flag(name), dest=_PREFIX + name,
                                      default=argparse.SUPPRESS, metavar="VALUE",
                                      help=described.replace("%", "%%"))
        if _flag(name) != _old_flag(name):
            _options.alias(options, action, _old_flag(name))


def model_from_args(args):
    """The model that `add_model_arguments`' options describe, each value read as the chosen
    model declares."""
    from ..models import registry

    spec = registry.spec(args.model)
    declared = {option.name: option for option in spec.options}
    params = {}
    for key, text in vars(args).items():
        if not key.startswith(_PREFIX):
            continue
        name = key[len(_PREFIX):]
        if name not in declared:
            accepted = ", ".join(_flag(option) for option in declared) or "none"
            raise ValueError(f"{_flag(name)} is not a parameter of model {args.model!r} "
                             f"(its parameters: {accepted})")
        try:
            params[name] = declared[name].parse(text)
        except ValueError as error:
            raise ValueError(f"{_flag(name)} {text!r}: {error}") from None
    return registry.build(args.model, **params)


def run(args) -> int:
    import tempjax as tj

    store = _is_store(args.history)
    if store:
        _check_store_out(args.out)
        _options.require(*_STORE_NEEDS)
    elif args.out is not None:
        _options.check_file(args.out, suffixes=(".npz", ".csv"))
    model = model_from_args(args)
    times = np.array([parse_time(text) for text in args.at], np.float64)
    if store:
        return _run_store(args, model, times)
    history = read_history_file(Path(args.history))
    scores = np.asarray(model.predict(tj.fit(model, history), times))
    if args.out is None:
        _write_csv(sys.stdout, scores, args.at, history.ids)
    else:
        with _options.output_file(args.out) as partial:
            _write(partial, scores, times, args.at, history.ids, model)
    target = args.out or "standard output"
    print(f"scored {scores.shape[0]} features at {len(times)} time(s) with {args.model} "
          f"-> {target}", file=sys.stderr)
    return 0


def _is_store(text: str) -> bool:
    """A history store: a URL, a .zarr name or a folder with zarr metadata."""
    return ("://" in text or text.rstrip("/").endswith(".zarr")
            or (Path(text) / "zarr.json").exists())


_STORE_NEEDS = (("zarr", "a history store"), ("distributed", "scoring a history store"))


def _check_store_out(out) -> None:
    if out is None or not out.rstrip("/").endswith(".zarr"):
        raise ValueError(f"--out {out}: scores of a history store go to a SCORES.zarr store")
    if "://" not in out:
        _options.check_folder(out)


def _run_store(args, model, times) -> int:
    import distributed

    from .. import distributed as scoring
    from .. import store

    route = store.open(args.history).route(args.route)
    client = None
    if args.scheduler is not None:
        try:
            client = distributed.Client(args.scheduler, timeout="20s")
        except OSError as error:
            raise ValueError(f"--scheduler {args.scheduler}: no Dask scheduler answered "
                             f"({error})") from None
    try:
        scoring.fit_predict(route, model, times, out=args.out, client=client,
                            workers=args.workers, progress=True)
    finally:
        if client is not None:
            client.close()
    print(f"\nscored {route.num_features} features of route {route.name!r} in "
          f"{route.num_blocks} block(s) at {len(times)} time(s) with {args.model} -> {args.out}",
          file=sys.stderr)
    return 0


def model_options(help_only: bool = False) -> dict:
    """{model: ((parameter, help, repr of its default), ...)} of every registered model; for a
    parser that only shows --help, the registry's copy in `_names` (which loads no JAX)."""
    if help_only:
        return MODELS
    from ..models import registry

    return {spec.name: tuple((option.name, option.help,
                              repr(registry.parameters(spec.name)[option.name]))
                             for option in spec.options) for spec in registry.specs()}


def _option_users(table: dict) -> dict:
    """{option name: [(model, help, default), ...]} over every model of `table`."""
    users: dict[str, list] = {}
    for model, options in table.items():
        for name, about, default in options:
            users.setdefault(name, []).append((model, about, default))
    return users


def _flag(name: str) -> str:
    """A parameter's option: lower case, dashes (P_M -> --p-m)."""
    return "--" + name.lower().replace("_", "-")


def _old_flag(name: str) -> str:
    # The spelling before options were lower case (P_M -> --P-M), kept as an alias.
    return "--" + name.replace("_", "-")


def read_history_file(path: Path):
    """A History from a .npz (History.save) or a BearNav .txt file."""
    import tempjax as tj

    if not path.exists():
        raise FileNotFoundError(f"{path}: no such file")
    if path.suffix == ".npz":
        return tj.History.load(path)
    if path.suffix == ".txt":
        return tj.read_history(path)
    raise ValueError(f"{path}: HISTORY must be a .npz (History.save) or a BearNav .txt file")


def _write(path: Path, scores, times, labels, ids, model) -> None:
    if path.suffix == ".npz":
        arrays = dict(scores=scores, times=times, model=np.array(model.name),
                      params=np.array(json.dumps(model.params, default=_plain)))
        if ids is not None:
            arrays["ids"] = ids
        np.savez(path, **arrays)
    elif path.suffix == ".csv":
        with open(path, "w", newline="") as file:
            _write_csv(file, scores, labels, ids)
    else:
        raise ValueError(f"--out {path}: the file must end in .npz or .csv")


def _write_csv(file, scores, labels, ids) -> None:
    writer = csv.writer(file)
    writer.writerow(["feature", "id"] + [f"score@{label}" for label in labels])
    names = ids if ids is not None else [""] * len(scores)
    writer.writerows([index, name, *(f"{value:.6g}" for value in row)]
                     for index, (name, row) in enumerate(zip(names, scores)))


def _plain(value):
    # Parameters that json cannot write as they are (numpy arrays and scalars, 0-d included).
    return np.asarray(value).tolist()
