"""tempjax features: the feature benchmark of the GRIEF paper, and evolving GRIEF comparisons."""
from __future__ import annotations

import argparse
import time
from pathlib import Path

from . import _options
from ._names import DESCRIPTORS, DETECTORS

UPRIGHT = {"no": (False,), "yes": (True,), "both": (False, True)}


def register(parser: argparse.ArgumentParser) -> None:
    parser.description = (
        "The feature benchmark of the GRIEF paper on a GRIEF-layout data set (images/SSLL.png, "
        "ground_truth/angles.txt), and the evolution of a binary descriptor's comparisons on it.")
    actions = parser.add_subparsers(dest="action", metavar="ACTION", required=True)

    bench = actions.add_parser(
        "benchmark", help="heading error rate of detector x descriptor combinations",
        description="For every place and every ordered pair of different sessions: detect and "
                    "describe both images, match them (BearNav's matching), vote the heading and "
                    "count an error where it is more than --error-px from the ground truth (or "
                    "there is no vote). Prints the error rate per front end and place, writes "
                    "OUT/benchmark.csv and OUT/benchmark.png (error rate against the number of "
                    "features).")
    add_dataset_arguments(bench)
    bench.add_argument("--detector", default="orb", metavar="LIST",
                       help=f"detectors, comma-separated, of {', '.join(DETECTORS)} (default: orb)")
    bench.add_argument("--descriptor", default="own", metavar="LIST",
                       help=f"descriptors, comma-separated, of own (the detector's), "
                            f"{', '.join(DESCRIPTORS)} (default: own)")
    bench.add_argument("--upright", choices=sorted(UPRIGHT), default="no",
                       help="fix keypoint angles at 0 before describing: no, yes or both "
                            "(default: no)")
    bench.add_argument("--features", default="1600", metavar="LIST",
                       help="features per image, comma-separated, e.g. 100,200,400,800,1600 "
                            "(default: 1600)")
    bench.add_argument("--error-px", type=_options.pixels, default=35.0, metavar="PX",
                       help="a heading further than PX from the truth is an error (default: 35)")
    bench.add_argument("--out", default=None, metavar="DIR",
                       help="folder for benchmark.csv and benchmark.png (default: none written)")
    bench.set_defaults(run=run_benchmark)

    evolve = actions.add_parser(
        "evolve", help="evolve the comparisons of a GRIEF descriptor",
        description="GRIEF's evolution: start from BRIEF's random comparisons (or --start), and "
                    "in every generation replace the --replace comparisons that contribute least "
                    "to correct matches with random ones, keeping the change where the comparisons' "
                    "mean rating (GRIEF's fitness) rises; the training error (cases with the "
                    "heading more than 35 px off) is reported. Writes the table (.npz) and a fitness "
                    "plot beside it (.png).")
    add_dataset_arguments(evolve)
    evolve.add_argument("--generations", type=int, required=True, metavar="N",
                        help="number of generations")
    evolve.add_argument("--out", required=True, metavar="PAIRS.npz",
                        help="the evolved table (FeatureSettings(pairs=...), --pairs)")
    evolve.add_argument("--detector", choices=DETECTORS, default="fast",
                        help="detector of the training keypoints (default: fast)")
    evolve.add_argument("--features", type=int, default=1600, metavar="N",
                        help="keypoints per training image (default: 1600)")
    evolve.add_argument("--bits", type=int, default=256, choices=(256, 512),
                        help="comparisons of a new table (default: 256)")
    evolve.add_argument("--start", default=None, metavar="PAIRS.npz",
                        help="table to start from (default: random BRIEF comparisons)")
    evolve.add_argument("--replace", type=int, default=10, metavar="K",
                        help="comparisons replaced per generation (default: 10)")
    _options.add_seed(evolve, "the comparisons drawn")
    _options.add_pixels(evolve, "tolerance", 30.0, "a match is correct within PX of the true "
                                                   "shift", "--tolerance")
    evolve.set_defaults(run=run_evolve)


def add_dataset_arguments(parser) -> None:
    parser.add_argument("dataset", metavar="DATASET_DIR",
                        help="folder with images/ and ground_truth/")
    parser.add_argument("--places", default=None, metavar="LIST",
                        help="only these places, e.g. 1-3 or 1,4 (default: all)")
    parser.add_argument("--sessions", default=None, metavar="LIST",
                        help="only these sessions, e.g. 1-6 (default: all)")
    parser.add_argument("--pairs", default=None, metavar="PAIRS.npz",
                        help="comparison table of the brief/grief descriptors (default: BRIEF's "
                             "random table, the GRIEF table shipped with tempjax)")
    parser.add_argument("--upper", type=float, default=None, metavar="FRACTION",
                        help="use only the upper FRACTION of every image (default: all of it)")
    parser.add_argument("--ratio", type=float, default=0.8,
                        help="ratio test of the matching (default: 0.8, as evaluate)")
    parser.add_argument("--max-dy", type=float, default=50.0, metavar="PX",
                        help="drop matches whose vertical difference exceeds PX (default: 50)")
    _options.add_cache(parser)
    _options.add_quiet(parser)


def load_subset(args):
    from ..datasets.grief import load_grief
    from ..evaluation.seasonal import parse_sessions

    dataset = load_grief(args.dataset)
    places = None if args.places is None else parse_sessions(args.places)
    sessions = None if args.sessions is None else parse_sessions(args.sessions)
    return dataset.subset(places, sessions)


def parse_list(name: str, text: str, choices=None, number=False) -> list:
    items = [item.strip() for item in str(text).split(",") if item.strip()]
    if not items:
        raise ValueError(f"--{name}: expected a comma-separated list, got {text!r}")
    if number:
        try:
            return [int(item) for item in items]
        except ValueError:
            raise ValueError(f"--{name}: expected whole numbers like 100,400,1600, got "
                             f"{text!r}") from None
    unknown = [item for item in items if item not in choices]
    if unknown:
        raise ValueError(f"--{name}: {unknown[0]!r} is not one of {', '.join(choices)}")
    return items


def front_ends(args, num_features: int) -> list:
    from ..vision import FeatureSettings

    detectors = parse_list("detector", args.detector, DETECTORS)
    descriptors = parse_list("descriptor", args.descriptor, ("own",) + DESCRIPTORS)
    chosen = []
    for detector in detectors:
        for descriptor in descriptors:
            for upright in UPRIGHT[args.upright]:
                settings = FeatureSettings(detector, num_features, args.upper,
                                           None if descriptor == "own" else descriptor, upright,
                                           args.pairs
                                           if (descriptor if descriptor != "own" else detector)
                                           in ("brief", "grief") else None)
                chosen.append(settings.checked())
    return chosen


def run_benchmark(args) -> int:
    from ..features import benchmark

    started = time.perf_counter()
    counts = parse_list("features", args.features, number=True)
    if min(counts) <= 0:
        raise ValueError(f"--features must be positive, got {args.features!r}")
    settings = front_ends(args, max(counts))
    out = None if args.out is None else _options.check_folder(args.out)
    _options.require(*(() if out is None else (("matplotlib", "the benchmark's figure"),)),
                     *_options.progress_bars(args.quiet))
    cache = _options.feature_cache(args)
    dataset = load_subset(args)
    result = benchmark.benchmark(dataset, settings, counts, ratio=args.ratio, max_dy=args.max_dy,
                                 error_px=args.error_px, cache=cache,
                                 show_progress=not args.quiet)
    print(f"{int(result.cases.sum())} cases ({dataset.num_places} places x "
          f"{dataset.num_sessions} x {dataset.num_sessions - 1} ordered session pairs), error = "
          f"heading more than {args.error_px:g} px off, in "
          f"{time.perf_counter() - started:.0f} s; error rate (%):")
    print(result.table())
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        with _options.output_file(out / "benchmark.csv") as partial:
            result.write_csv(partial)
        with _options.output_file(out / "benchmark.png") as partial:
            benchmark.plot_error_rates(result, partial)
        print(f"wrote {out}/benchmark.csv and {out}/benchmark.png")
    return 0


def run_evolve(args) -> int:
    from ..features import evolve, pairs
    from ..vision import FeatureSettings

    started = time.perf_counter()
    out = _options.check_file(args.out, suffixes=(".npz",))
    figure = _options.check_file(out.with_suffix(".png"))
    _options.require(("matplotlib", "the fitness figure"), *_options.progress_bars(args.quiet))
    start = None if args.start is None else pairs.load_table(args.start)
    settings = FeatureSettings(args.detector, args.features, args.upper, "brief").checked()
    cache = _options.feature_cache(args)
    dataset = load_subset(args)
    training = evolve.training_set(dataset, settings, cache=cache, show_progress=not args.quiet)
    table = start if start is not None else pairs.random_table(args.bits, seed=args.seed)
    result = evolve.evolve(training, args.generations, table, replace=args.replace,
                           seed=args.seed, ratio=args.ratio, max_dy=args.max_dy,
                           tolerance=args.tolerance_px, show_progress=not args.quiet)
    with _options.output_file(out) as partial:
        result.table.save(partial)
    with _options.output_file(figure) as partial:
        evolve.plot_fitness(result, partial)
    first, last = result.fitness[0], result.fitness[-1]
    print(f"{args.generations} generations on {last.cases} cases in "
          f"{time.perf_counter() - started:.0f} s, {int(result.accepted.sum())} kept: training "
          f"error {first.error_rate:.1f}% -> {last.error_rate:.1f}%, mean rating "
          f"{first.rating:.2f} -> {last.rating:.2f}")
    print(f"wrote {out} and {figure}")
    return 0
