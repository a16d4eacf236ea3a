"""tempjax select: the temporally local maps of a history at a time (which features to match)."""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from .._time import parse_time
from . import _options
from .predict import add_model_arguments, model_from_args, read_history_file


def register(parser: argparse.ArgumentParser) -> None:
    parser.description = (
        "Fit a temporal model on HISTORY (a History .npz or a BearNav history .txt), score "
        "every feature at TIME and select the features to match with a strategy, inside every "
        "local map (map layout) or over all features (event layout).")
    parser.epilog = ("example: tempjax select history.npz --model fremen --order 2 "
                     "--strategy n_best:500 --at 2024-05-01T08:00 --out selected.npz")
    parser.add_argument("history", metavar="HISTORY", help="history file (.npz or .txt)")
    add_model_arguments(parser)
    parser.add_argument("--strategy", required=True, metavar="STRATEGY",
                        help="all, n_best:N, quantile:P (P = the fraction discarded) or "
                             "monte_carlo:N")
    parser.add_argument("--ties", choices=("keep", "break"), default="keep",
                        help="quantile only: keep every score tied at the quantile (the thesis' "
                             "rule, default) or keep exactly ceil((1 - P) n) per map, ties "
                             "broken by the keypoints' detector response, then the index")
    parser.add_argument("--at", required=True, metavar="TIME",
                        help="time of the traversal: unix seconds or an ISO 8601 date (UTC unless "
                             "it says otherwise)")
    _options.add_seed(parser, "monte_carlo")
    parser.add_argument("--out", required=True, metavar="FILE",
                        help="selected.npz: selected [F] bool, scores [F], feature_map [F] (map "
                             "layout), ids [F] (where known), time, model, params, strategy")
    parser.set_defaults(run=run)


def run(args) -> int:
    import jax

    import tempjax as tj

    out = _options.check_file(args.out, suffixes=(".npz",))
    strategy = tj.strategies.parse(args.strategy)
    model = model_from_args(args)
    history = read_history_file(Path(args.history))
    time = parse_time(args.at)
    scores = np.asarray(model.predict(tj.fit(model, history), time))
    groups = history.feature_map
    if args.ties == "break" and strategy.kind != "quantile":
        raise ValueError(f"--ties is an option of the quantile strategy, not of {strategy.label}")
    if args.ties == "break":
        response = None if history.keypoints is None else history.keypoints[:, 4]
        selected = np.asarray(tj.strategies.quantile(
            scores, float(np.asarray(strategy.parameter)), groups, history.num_maps,
            ties="break", response=response))
    else:
        selected = np.asarray(strategy.select(scores, groups, history.num_maps,
                                              jax.random.key(args.seed)))
    arrays = dict(selected=selected, scores=scores, time=np.float64(time),
                  model=np.array(model.name),
                  params=np.array(json.dumps(model.params, default=_plain)),
                  strategy=np.array(strategy.label if args.ties == "keep"
                                    else f"{strategy.label[:-1]}, ties=break)"))
    if groups is not None:
        arrays["feature_map"] = groups
    if history.ids is not None:
        arrays["ids"] = history.ids
    with _options.output_file(out) as partial:
        np.savez(partial, **arrays)
    where = (f"in {history.num_maps} local maps" if groups is not None
             else "over all features (event layout)")
    print(f"selected {int(selected.sum())} of {len(selected)} features {where} with "
          f"{model.name} and {strategy.label} at {args.at} -> {out}", file=sys.stderr)
    return 0


def _plain(value):
    return np.asarray(value).tolist()
