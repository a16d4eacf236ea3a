"""The feature benchmark of the GRIEF paper (Krajnik et al., RAS 2017): how often the heading
voted from the matches of two seasons' images of one place is wrong.

For every place and every ordered pair (a, b) of different sessions, the features of session a's
image (the map) are matched against session b's (`tempjax.vision.match`, BearNav's matching), the
shift is voted (`tempjax.heading.histogram_vote`, as `tempjax evaluate` votes) and compared with
the ground truth: a case is an error where the voted shift is more than `error_px` (35) px from
the true one, or where the vote has no shift (fewer than `min_inliers` inliers). With several
feature counts, every image's features are detected once at the largest count and the strongest
n by detector response are kept for count n (as the paper's Figure 12).
"""
from __future__ import annotations

import csv
from pathlib import Path
from typing import NamedTuple, Sequence

import numpy as np

from .. import heading
from .._progress import progress
from ..datasets.grief import GriefDataset
from ..vision import FeatureSettings, ImageFeatures, detect_all, match

ERROR_PX = 35.0


class Cases(NamedTuple):
    """The ordered session pairs of every place: place, map and view [C] int (indices into the
    data set's places and sessions), expected [C] float32 the dx of a correct match (px)."""

    place: np.ndarray
    map_session: np.ndarray
    view_session: np.ndarray
    expected: np.ndarray


def ordered_pairs(dataset: GriefDataset) -> Cases:
    """Every place x every ordered pair of different sessions, place by place."""
    if dataset.offsets is None:
        raise ValueError(f"{dataset.root} has no ground truth (ground_truth/angles.txt): the "
                         "benchmark needs the true offsets")
    sessions = dataset.num_sessions
    if sessions < 2:
        raise ValueError(f"{dataset.root} has {sessions} session: the benchmark needs two or more")
    a, b = np.nonzero(~np.eye(sessions, dtype=bool))
    place = np.repeat(np.arange(dataset.num_places), len(a))
    a, b = np.tile(a, dataset.num_places), np.tile(b, dataset.num_places)
    expected = -dataset.offsets[place, a, b].astype(np.float32)
    return Cases(place, a, b, expected)


class Votes(NamedTuple):
    """Per case: shift [C] float32 px (voted dx), inliers [C] int, error [C] bool."""

    shift: np.ndarray
    inliers: np.ndarray
    error: np.ndarray


def vote_cases(dx: np.ndarray, matched: np.ndarray, expected: np.ndarray,
               error_px: float = ERROR_PX, min_inliers: int = 3) -> Votes:
    """The heading of every case from its matches dx [C, K] (masked by matched [C, K])."""
    vote = heading.histogram_vote(dx, matched, min_inliers=min_inliers)
    shift = np.asarray(vote.shift)
    inliers = np.asarray(vote.inliers).sum(axis=1)
    error = (inliers < min_inliers) | (np.abs(shift - expected) > error_px)
    return Votes(shift, inliers, error)


def match_cases(features: np.ndarray, cases: Cases, ratio: float, max_dy: float,
                progress_bar=None):
    """(dx [C, K], matched [C, K], view_index [C, K]) of the map against the view image of every
    case; features [P, S] of ImageFeatures."""
    width = max((f.num_features for f in features.ravel()), default=0)
    dx = np.zeros((len(cases.place), width), np.float32)
    view_index = np.full(dx.shape, -1, np.int32)
    for case, (p, a, b) in enumerate(zip(cases.place, cases.map_session, cases.view_session)):
        found = match(features[p, a], features[p, b], ratio, max_dy)
        count = features[p, a].num_features
        dx[case, :count], view_index[case, :count] = found.dx, found.view_index
        if progress_bar is not None:
            progress_bar.update(1)
    return dx, view_index >= 0, view_index


def strongest(features: ImageFeatures, count: int) -> ImageFeatures:
    """The `count` features of strongest detector response (ties to the earlier)."""
    if features.num_features <= count:
        return features
    keep = np.sort(np.argsort(-features.keypoints[:, 4], kind="stable")[:count])
    return ImageFeatures(features.keypoints[keep], features.descriptors[keep])


class BenchmarkResult(NamedTuple):
    """labels [D] front ends ('FAST/GRIEF'); feature_counts [N]; places [P] place numbers;
    errors [D, N, P] int erroneous cases; cases [P] int cases per place."""

    labels: list
    feature_counts: np.ndarray
    places: np.ndarray
    errors: np.ndarray
    cases: np.ndarray

    def error_rate(self) -> np.ndarray:
        """[D, N] percent of all cases in error."""
        return 100.0 * self.errors.sum(axis=2) / self.cases.sum()

    def place_error_rate(self) -> np.ndarray:
        """[D, N, P] percent of each place's cases in error."""
        return 100.0 * self.errors / self.cases

    def write_csv(self, path) -> None:
        """One row per front end x feature count x place (and 'all')."""
        rates, per_place = self.error_rate(), self.place_error_rate()
        with open(path, "w", newline="") as file:
            writer = csv.writer(file)
            writer.writerow(["front_end", "features", "place", "cases", "errors", "error_rate"])
            for d, label in enumerate(self.labels):
                for n, count in enumerate(self.feature_counts):
                    writer.writerow([label, int(count), "all", int(self.cases.sum()),
                                     int(self.errors[d, n].sum()), f"{rates[d, n]:.2f}"])
                    for p, place in enumerate(self.places):
                        writer.writerow([label, int(count), int(place), int(self.cases[p]),
                                         int(self.errors[d, n, p]), f"{per_place[d, n, p]:.2f}"])

    def table(self) -> str:
        """A text table: error rate (%) of every front end at every feature count, and per place
        at the largest count."""
        counts = [str(int(c)) for c in self.feature_counts]
        places = [f"place {int(p)}" for p in self.places]
        header = ["front end", *(f"{c} feat." for c in counts),
                  *(f"{p} @{counts[-1]}" for p in places)]
        rates, per_place = self.error_rate(), self.place_error_rate()
        lines = [header] + [[label, *(f"{r:.1f}" for r in rates[d]),
                             *(f"{r:.1f}" for r in per_place[d, -1])]
                            for d, label in enumerate(self.labels)]
        widths = [max(len(line[i]) for line in lines) for i in range(len(header))]
        return "\n".join("  ".join(cell.ljust(w) if i == 0 else cell.rjust(w)
                                   for i, (cell, w) in enumerate(zip(line, widths)))
                         for line in lines)


def benchmark(dataset: GriefDataset, front_ends: Sequence[FeatureSettings],
              feature_counts: Sequence[int] = (1600,), ratio: float = 0.8, max_dy: float = 50.0,
              error_px: float = ERROR_PX, cache=None, show_progress: bool = True
              ) -> BenchmarkResult:
    """Error rates of every front end (FeatureSettings; num_features is replaced by each count)
    on every case of `ordered_pairs(dataset)`."""
    counts = np.array(sorted({int(c) for c in feature_counts}))
    if not len(counts) or counts[0] <= 0:
        raise ValueError(f"feature_counts must be positive numbers, got {list(feature_counts)}")
    cases = ordered_pairs(dataset)
    errors = np.zeros((len(front_ends), len(counts), dataset.num_places), np.int64)
    labels = []
    for d, settings in enumerate(front_ends):
        settings = settings._replace(num_features=int(counts[-1])).checked()
        labels.append(settings.label)
        images = list(dataset.images.ravel())
        detected = detect_all(images, settings, cache=cache, show_progress=show_progress)
        bar = progress(total=len(counts) * len(cases.place), desc=f"{settings.label} cases",
                       enabled=show_progress)
        for n, count in enumerate(counts):
            features = np.empty(dataset.images.shape, object)
            features.ravel()[:] = [strongest(f, int(count)) for f in detected]
            dx, matched, _ = match_cases(features, cases, ratio, max_dy, bar)
            votes = vote_cases(dx, matched, cases.expected, error_px)
            errors[d, n] = np.bincount(cases.place, weights=votes.error,
                                       minlength=dataset.num_places).astype(np.int64)
        bar.close()
    return BenchmarkResult(labels, counts, dataset.places.copy(), errors,
                           np.bincount(cases.place, minlength=dataset.num_places))


def plot_error_rates(result: BenchmarkResult, path) -> None:
    """Error rate against the number of features, one line per front end (the paper's Fig. 12)."""
    from .._optional import require

    require("matplotlib", "the benchmark's figure")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure, axes = plt.subplots(figsize=(7, 4.5))
    for label, rates in zip(result.labels, result.error_rate()):
        axes.plot(result.feature_counts, rates, marker="o", label=label)
    axes.set_xlabel("features per image")
    axes.set_ylabel(f"heading error > {ERROR_PX:g} px (% of image pairs)")
    axes.set_ylim(bottom=0)
    axes.grid(alpha=0.3)
    axes.legend(fontsize=8)
    figure.tight_layout()
    figure.savefig(Path(path), dpi=120)
    plt.close(figure)
