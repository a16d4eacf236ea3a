"""tempjax simulate: write a synthetic teach-and-repeat route and its ground truth."""
from __future__ import annotations

import argparse

from . import _options
from ._names import ROUTE_DEFAULTS


def register(parser: argparse.ArgumentParser) -> None:
    parser.description = (
        "Simulate a teach-and-repeat route (local maps, features that are stable, "
        "daily-periodic, vanishing, appearing or noisy, traversals over weeks, match shifts) and "
        "write its History (--out, .npz, tempjax.History.load) and its ground truth (beside it, "
        ".truth.npz: behaviours, true shifts, match dx, true match probabilities; "
        "tempjax.datasets.SimulatedRoute.load reads both).")
    parser.epilog = "example: tempjax simulate --out route.npz --maps 20 --days 14"
    out = parser.add_argument("--out", metavar="ROUTE.npz",
                              help="History file to write (.npz); the truth goes beside it")
    _options.add_out_positional(parser, out, "OUT")
    parser.add_argument("--text", metavar="FILE",
                        help="also write the history in the BearNav text format")
    add_route_arguments(parser)
    parser.set_defaults(run=run)


def add_route_arguments(parser: argparse.ArgumentParser) -> None:
    """The options that size and seed a simulated route (shared with `tempjax demo`); the defaults
    are those of `simulate_route`."""
    defaults = ROUTE_DEFAULTS
    group = parser.add_argument_group("simulated route")
    _options.add_seed(group, "the route (and of everything else the command draws)")
    group.add_argument("--maps", type=int, default=defaults["num_maps"],
                       help=f"number of local maps (default: {defaults['num_maps']})")
    group.add_argument("--features-per-map", type=int, default=defaults["features_per_map"],
                       metavar="N", help="features of each local map (default: "
                                         f"{defaults['features_per_map']})")
    group.add_argument("--days", type=int, default=defaults["days"],
                       help=f"days of traversals (default: {defaults['days']})")
    group.add_argument("--traversals-per-day", type=int, default=defaults["traversals_per_day"],
                       help="traversals each day, at varying hours (default: "
                            f"{defaults['traversals_per_day']})")
    group.add_argument("--start", default=str(defaults["start"]),
                       help="midnight of the first day: unix seconds or an ISO date "
                            "(default: 2024-04-01)")


def route_from_args(args):
    """The SimulatedRoute of `add_route_arguments`' options."""
    from .._time import parse_time
    from ..datasets.simulate import simulate_route

    return simulate_route(num_maps=args.maps, features_per_map=args.features_per_map,
                          days=args.days, traversals_per_day=args.traversals_per_day,
                          seed=args.seed, start=parse_time(args.start))


def describe(route) -> str:
    """A few lines on the size of the route and what its features do."""
    import numpy as np

    from ..datasets.simulate import BEHAVIOURS

    history = route.history
    states = history.states[history.mask]
    counts = np.bincount(route.behaviour, minlength=len(BEHAVIOURS))
    behaviours = ", ".join(f"{count} {name}" for name, count in zip(BEHAVIOURS, counts))
    return (f"route: {history.num_maps} maps, {history.num_features} features ({behaviours}), "
            f"{history.num_steps} traversals, {history.num_observations} observations\n"
            f"states: {np.mean(states == 1):.1%} matched correctly, "
            f"{np.mean(states == -1):.1%} incorrectly, {np.mean(states == 0):.1%} not matched")


def run(args) -> int:
    from ..datasets.simulate import truth_path
    from ..io import write_history

    out = _options.check_file(_options.out_from_args(args, "tempjax simulate", "OUT"),
                              suffixes=(".npz",))
    truth = truth_path(out)
    _options.check_file(truth, "--out")
    if args.text is not None:
        _options.check_file(args.text, "--text")
    route = route_from_args(args)
    # Both files or neither; a failed write names --out.
    with _options.output_file(out) as partial, \
            _options.output_file(truth, partial=truth_path(partial), names_errors=False):
        route.save(partial)
    print(describe(route))
    print(f"wrote {out} (History) and {truth} (ground truth)")
    if args.text:
        with _options.output_file(args.text) as partial:
            write_history(route.history, partial)
        print(f"wrote {args.text} (BearNav history text)")
    return 0
