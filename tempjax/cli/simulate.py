"""tempjax simulate: write a synthetic teach-and-repeat route and its ground truth."""
from __future__ import annotations

import argparse
import inspect

import numpy as np

from .._time import parse_time
from ..datasets.simulate import BEHAVIOURS, START, SimulatedRoute, simulate_route
from ..io import write_history


def register(commands) -> None:
    parser = commands.add_parser(
        "simulate", help="write a synthetic route with ground truth",
        description="Simulate a teach-and-repeat route (local maps, features that are stable, "
                    "daily-periodic, vanishing, appearing or noisy, traversals over weeks, match "
                    "shifts) and write its History (.npz, tempjax.History.load) and its ground "
                    "truth (beside it, .truth.npz: behaviours, true shifts, match dx, true match "
                    "probabilities; tempjax.datasets.SimulatedRoute.load reads both).")
    parser.add_argument("out", help="History file to write (.npz)")
    parser.add_argument("--text", metavar="FILE",
                        help="also write the history in the BearNav text format")
    add_route_arguments(parser)
    parser.set_defaults(run=run)


def add_route_arguments(parser: argparse.ArgumentParser) -> None:
    """The options that size and seed a simulated route (shared with `tempjax demo`); the defaults
    are those of `simulate_route`."""
    defaults = {name: parameter.default
                for name, parameter in inspect.signature(simulate_route).parameters.items()}
    maps, features_per_map, days = (defaults[name] for name in ("num_maps", "features_per_map",
                                                                "days"))
    group = parser.add_argument_group("simulated route")
    group.add_argument("--seed", type=int, default=0, help="random seed (default: 0)")
    group.add_argument("--maps", type=int, default=maps,
                       help=f"number of local maps (default: {maps})")
    group.add_argument("--features-per-map", type=int, default=features_per_map,
                       help=f"features of each local map (default: {features_per_map})")
    group.add_argument("--days", type=int, default=days,
                       help=f"days of traversals (default: {days})")
    group.add_argument("--traversals-per-day", type=int, default=defaults["traversals_per_day"],
                       help="traversals each day, at varying hours (default: "
                            f"{defaults['traversals_per_day']})")
    group.add_argument("--start", default=str(START),
                       help="midnight of the first day: unix seconds or an ISO date "
                            "(default: 2024-04-01)")


def route_from_args(args) -> SimulatedRoute:
    return simulate_route(num_maps=args.maps, features_per_map=args.features_per_map,
                          days=args.days, traversals_per_day=args.traversals_per_day,
                          seed=args.seed, start=parse_time(args.start))


def describe(route: SimulatedRoute) -> str:
    """A few lines on the size of the route and what its features do."""
    history = route.history
    states = history.states[history.mask]
    counts = np.bincount(route.behaviour, minlength=len(BEHAVIOURS))
    behaviours = ", ".join(f"{count} {name}" for name, count in zip(BEHAVIOURS, counts))
    return (f"route: {history.num_maps} maps, {history.num_features} features ({behaviours}), "
            f"{history.num_steps} traversals, {history.num_observations} observations\n"
            f"states: {np.mean(states == 1):.1%} matched correctly, "
            f"{np.mean(states == -1):.1%} incorrectly, {np.mean(states == 0):.1%} not matched")


def run(args) -> int:
    route = route_from_args(args)
    truth = route.save(args.out)
    print(describe(route))
    print(f"wrote {args.out} (History) and {truth} (ground truth)")
    if args.text:
        write_history(route.history, args.text)
        print(f"wrote {args.text} (BearNav history text)")
    return 0
