"""tempjax evaluate: the seasonal experiment on a GRIEF-layout data set, written as a report."""
from __future__ import annotations

import argparse
import time
from pathlib import Path

from . import _options
from ._names import DESCRIPTORS, DETECTORS, LABELS, PROTOCOLS


def register(parser: argparse.ArgumentParser) -> None:
    parser.description = (
        "Match every session of a GRIEF-layout data set (images/SSLL.png, "
        "ground_truth/angles.txt) against one map session (or each in turn, see --protocol), fit "
        "every temporal model on the training sessions, and for each test session predict, "
        "select features, vote the heading with the selected features only and compare it with "
        "the ground truth; each configuration is tested against the unfiltered baseline on "
        "deviation and r_c/a (paired t-tests, Holm-corrected, bootstrap intervals). Writes "
        "results.csv, domination.csv, pairwise.csv, cases.csv, results.md, deviation_cdf.png "
        "and r_ca.png to OUT (all or nothing). Needs the 'plot' and 'stats' extras.")
    parser.epilog = "example: tempjax evaluate ../shared/data/stromovka --out report"
    parser.add_argument("dataset", metavar="DATASET_DIR", help="folder with images/ and "
                        "ground_truth/")
    parser.add_argument("--out", required=True, metavar="OUT",
                        help="folder to write the report to (created; an earlier report there is "
                             "replaced)")
    parser.add_argument("--detector", choices=DETECTORS, default="orb",
                        help="feature detector (default: orb)")
    parser.add_argument("--descriptor", choices=DESCRIPTORS, default=None,
                        help="feature descriptor (default: the detector's own; BRIEF for fast "
                             "and gftt)")
    parser.add_argument("--upright", action="store_true",
                        help="fix keypoint angles at 0 before describing (upright features)")
    parser.add_argument("--pairs", default=None, metavar="PAIRS.npz",
                        help="comparison table of the brief/grief descriptors (default: the "
                             "shipped table)")
    parser.add_argument("--features", type=int, default=2000, metavar="N",
                        help="features per image, at most (default: 2000)")
    parser.add_argument("--upper", type=float, default=None, metavar="FRACTION",
                        help="use only the upper FRACTION of every image (BearNav: 0.5; default: "
                             "the whole image)")
    parser.add_argument("--protocol", choices=PROTOCOLS, default="map-session",
                        help="map-session: one map session, its traversals split once by time; "
                             "all-pairs: every session in turn is the map, with that split; "
                             "leave-one-out: every session in turn is the map and each of its "
                             "traversals in turn is tested, with models fitted on the traversals "
                             "before it (most cases). Training always precedes testing "
                             "(default: map-session)")
    parser.add_argument("--map-session", type=int, default=None, metavar="S",
                        help="the session whose images are the map (default: the first; "
                             "map-session protocol)")
    parser.add_argument("--train", default=None, metavar="A-B",
                        help="training sessions, e.g. 2-6 (default: the earlier half of the "
                             "other sessions)")
    parser.add_argument("--test", default=None, metavar="C-D",
                        help="test sessions, e.g. 7-12 (default: the sessions after training)")
    parser.add_argument("--labels", choices=LABELS, default="truth",
                        help="how training matches are labelled: against the ground truth or "
                             "against each traversal's own vote (default: truth)")
    parser.add_argument("--models", default=None, metavar="LIST",
                        help="models of the grid, e.g. sum,fremen:2,sliding_average:43200 (NAME "
                             "takes all its grid parameters; default: the whole grid)")
    parser.add_argument("--strategies", default=None, metavar="LIST",
                        help="strategies of the grid, e.g. n_best:500,quantile:0.5,"
                             "monte_carlo:250 (default: n_best 250/500/1000, quantile "
                             "0.25/0.5/0.75, monte_carlo 250/500/1000)")
    parser.add_argument("--ratio", type=float, default=0.8,
                        help="ratio test of the matching (default: 0.8; BearNav 0.7)")
    parser.add_argument("--max-dy", type=float, default=50.0, metavar="PX",
                        help="drop matches whose vertical difference exceeds PX (default: 50)")
    _options.add_pixels(parser, "tolerance", 30.0, "a match is correct within PX of the true "
                                                   "shift", "--tolerance")
    parser.add_argument("--spacing", type=float, default=30.0, metavar="DAYS",
                        help="days between sessions, where the data set does not record "
                             "their times in session_times.txt (default: 30)")
    parser.add_argument("--alpha", type=float, default=0.05,
                        help="significance level of the paired t-tests (default: 0.05)")
    _options.add_seed(parser, "the Monte-Carlo strategy and the bootstrap intervals")
    _options.add_cache(parser)
    _options.add_quiet(parser)
    parser.set_defaults(run=run)


def run(args) -> int:
    from ..datasets.grief import DAY, load_grief
    from ..evaluation import grid, report, seasonal
    from ..vision import FeatureSettings

    started = time.perf_counter()
    out = _options.check_folder(args.out)
    report.check_out(out)  # before the work, not after it
    _options.require(("matplotlib", "the report's figures"), ("scipy", "the paired t-tests"),
                     *_options.progress_bars(args.quiet))
    cache = _options.feature_cache(args)
    dataset = load_grief(args.dataset, spacing=args.spacing * DAY)
    settings = FeatureSettings(args.detector, args.features, args.upper, args.descriptor,
                               args.upright, args.pairs).checked()
    specs = seasonal.default_models(dataset)
    experiment = seasonal.seasonal_evaluation(
        dataset, map_session=args.map_session,
        train=None if args.train is None else seasonal.parse_sessions(args.train),
        test=None if args.test is None else seasonal.parse_sessions(args.test),
        settings=settings, cache=cache, ratio=args.ratio, max_dy=args.max_dy,
        labels=args.labels, tolerance=args.tolerance_px,
        model_specs=specs if args.models is None else grid.choose_models(specs, args.models),
        strategy_grid=(grid.THESIS_STRATEGIES if args.strategies is None
                       else grid.parse_strategies(args.strategies)),
        alpha=args.alpha, seed=args.seed, show_progress=not args.quiet, protocol=args.protocol)
    with report.staged_folder(out) as folder:
        written = report.write_report(folder, experiment.result, experiment.summary,
                                      experiment.description())
    rows, labels = experiment.summary.rows, experiment.result.labels
    best = min(range(1, len(rows)), key=lambda i: rows[i]["mean_deviation"])
    print(f"{len(rows)} configurations x {len(experiment.result.sessions)} cases "
          f"({args.protocol}) in {time.perf_counter() - started:.0f} s")
    print(f"baseline (static all): mean deviation {rows[0]['mean_deviation']:.1f} px, "
          f"r_c/a {rows[0]['r_ca']:.3f}")
    print(f"lowest mean deviation: {labels[best]} {rows[best]['mean_deviation']:.1f} px")
    for name, key in (("deviation", "deviation"), ("r_c/a", "r_ca")):
        better = [labels[i] for i in range(1, len(rows))
                  if rows[i][f"{key}_vs_baseline"] == "better"]
        print(f"significantly better than the baseline on {name} (Holm-corrected p < "
              f"{args.alpha:g}): " + (", ".join(better) or "none"))
    print(f"wrote {out}/: " + ", ".join(Path(path).name for path in written))
    return 0
