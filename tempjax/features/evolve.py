"""Evolving the comparisons of a binary descriptor on seasonal image pairs (GRIEF's method,
Krajnik et al., RAS 2017).

Keypoints are detected once in every training image. Each generation describes every image with
the current table, matches every training case (`tempjax.features.benchmark.ordered_pairs`) and
votes its heading. Every comparison (bit) is rated over all matches: +1 where it agrees on a
correct match (|dx - true dx| < tolerance) or differs on an incorrect one, -1 otherwise. The
`replace` worst-rated comparisons are replaced by random new ones (BRIEF's sampling), and the
candidate table is kept where its mean rating (GRIEF's population fitness) is higher. The
training error (cases with the heading more than 35 px off) is reported beside it: as a
criterion it moves in steps of single cases and stalls the search.
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np

from .._progress import progress
from ..datasets.grief import GriefDataset
from ..vision import FeatureSettings, ImageFeatures, detect_all, read_image
from .benchmark import ERROR_PX, match_cases, ordered_pairs, vote_cases
from .brief import describe
from .pairs import PairTable, random_offsets, random_table


class Fitness(NamedTuple):
    """errors: training cases with the heading more than 35 px off; cases: their number;
    rating: the mean rating of a comparison per case (GRIEF's fitness; higher is better);
    ratings: [B] every comparison's rating."""

    errors: int
    cases: int
    rating: float
    ratings: np.ndarray

    @property
    def error_rate(self) -> float:
        return 100.0 * self.errors / self.cases

    def better_than(self, other: "Fitness") -> bool:
        """A higher rating (fewer errors where the ratings tie)."""
        return (self.rating, -self.errors) > (other.rating, -other.errors)


class Evolution(NamedTuple):
    """table: the best table found; fitness: [G + 1] the kept table's Fitness after each
    generation (0: the initial table); accepted: [G] bool, whether the generation's candidate
    was kept."""

    table: PairTable
    fitness: list
    accepted: np.ndarray


class TrainingSet(NamedTuple):
    """Images [I, H, W] uint8 and keypoints [I, K, 2] (valid [I, K]) of the training images
    (place-major, as dataset.images.ravel()), and the cases."""

    images: np.ndarray
    keypoints: np.ndarray
    valid: np.ndarray
    all_keypoints: list
    shape: tuple
    cases: object


def training_set(dataset: GriefDataset, settings: FeatureSettings, cache=None,
                 show_progress: bool = True) -> TrainingSet:
    """Keypoints of every image (detected once, with `settings`; their descriptors are not used)."""
    paths = list(dataset.images.ravel())
    images = [read_image(path) for path in paths]
    sizes = {image.shape for image in images}
    if len(sizes) > 1:
        raise ValueError(f"{dataset.root}: the training images differ in size ({sorted(sizes)})")
    detected = detect_all(paths, settings, cache=cache, show_progress=show_progress)
    width = max(f.num_features for f in detected)
    keypoints = np.zeros((len(images), width, 2))
    valid = np.zeros((len(images), width), bool)
    for index, features in enumerate(detected):
        keypoints[index, :features.num_features] = features.keypoints[:, :2]
        valid[index, :features.num_features] = True
    return TrainingSet(np.stack(images), keypoints, valid, [f.keypoints for f in detected],
                       dataset.images.shape, ordered_pairs(dataset))


def fitness(training: TrainingSet, table: PairTable, ratio: float = 0.8, max_dy: float = 50.0,
            tolerance: float = 30.0, error_px: float = ERROR_PX) -> Fitness:
    """The training error and the comparisons' ratings of `table`."""
    found = describe(training.images, training.keypoints, table, training.valid)
    features = np.empty(training.shape, object)
    features.ravel()[:] = [
        ImageFeatures(keypoints[found.inside[i, :len(keypoints)]],
                      found.descriptors[i, :len(keypoints)][found.inside[i, :len(keypoints)]])
        for i, keypoints in enumerate(training.all_keypoints)]
    cases = training.cases
    dx, matched, view_index = match_cases(features, cases, ratio, max_dy)
    votes = vote_cases(dx, matched, cases.expected, error_px)
    ratings = np.zeros(table.bits, np.int64)
    for case, (p, a, b) in enumerate(zip(cases.place, cases.map_session, cases.view_session)):
        rows = np.flatnonzero(matched[case])
        if not len(rows):
            continue
        views = view_index[case, rows]
        pair_bits = features[p, a].descriptors[rows] ^ features[p, b].descriptors[views]
        differ = np.unpackbits(pair_bits, axis=1).astype(np.int64)
        correct = np.abs(dx[case, rows] - cases.expected[case]) < tolerance
        # +1 for agreeing on a correct match or differing on an incorrect one.
        sign = np.where(correct, 1, -1)[:, None]
        ratings += (sign * (1 - 2 * differ)).sum(axis=0)
    return Fitness(int(votes.error.sum()), len(cases.place),
                   float(ratings.mean() / len(cases.place)), ratings)


def evolve(training: TrainingSet, generations: int, table: PairTable | None = None,
           replace: int = 10, seed: int = 0, ratio: float = 0.8, max_dy: float = 50.0,
           tolerance: float = 30.0, show_progress: bool = True) -> Evolution:
    """Evolve `table` (default: BRIEF's random 256 comparisons, seed `seed`) for `generations`."""
    if isinstance(generations, bool) or not isinstance(generations, (int, np.integer)) \
            or generations < 0:
        raise ValueError(f"generations must be a non-negative integer, got {generations!r}")
    table = (random_table(256, seed=seed) if table is None else table).checked()
    if isinstance(replace, bool) or not isinstance(replace, (int, np.integer)) \
            or not 0 < replace <= table.bits:
        raise ValueError(f"replace must be an integer in 1..{table.bits}, got {replace!r}")
    rng = np.random.default_rng(seed + 1)
    current = fitness(training, table, ratio, max_dy, tolerance)
    history, accepted = [current], []
    bar = progress(total=generations, desc="generations", enabled=show_progress)
    for _ in range(generations):
        worst = np.argsort(current.ratings, kind="stable")[:replace]
        offsets = table.offsets.copy()
        offsets[worst] = random_offsets(rng, replace, table.patch_size)
        candidate = table._replace(offsets=offsets)
        trial = fitness(training, candidate, ratio, max_dy, tolerance)
        keep = trial.better_than(current)
        if keep:
            table, current = candidate, trial
        history.append(current)
        accepted.append(keep)
        bar.update(1)
        bar.set_postfix_str(f"errors {current.errors}/{current.cases}, "
                            f"rating {current.rating:.1f}")
    bar.close()
    return Evolution(table, history, np.array(accepted, bool))


def plot_fitness(evolution: Evolution, path) -> None:
    """Training error rate and mean rating of the kept table against the generation."""
    from .._optional import require

    require("matplotlib", "the fitness figure")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    generations = np.arange(len(evolution.fitness))
    figure, error_axes = plt.subplots(figsize=(7, 4))
    error_axes.plot(generations, [f.error_rate for f in evolution.fitness], color="tab:red")
    error_axes.set_xlabel("generation")
    error_axes.set_ylabel(f"training error (% of cases > {ERROR_PX:g} px)", color="tab:red")
    rating_axes = error_axes.twinx()
    rating_axes.plot(generations, [f.rating for f in evolution.fitness], color="tab:blue")
    rating_axes.set_ylabel("mean comparison rating per case", color="tab:blue")
    figure.tight_layout()
    figure.savefig(path, dpi=120)
    plt.close(figure)
