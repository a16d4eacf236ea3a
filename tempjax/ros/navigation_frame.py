"""One camera frame of the standalone navigator, without ROS: match the view against the selected
map features, vote the heading and label the matches (what `tempjax evaluate` does per pair)."""
from __future__ import annotations

from typing import NamedTuple

import numpy as np

from .. import heading
from ..vision import FeatureSettings, ImageFeatures, Matches, detect, match


class Frame(NamedTuple):
    """view: the view's features; matches: one entry per selected map feature; vote: the
    heading vote (shift px = mean x_map - x_view of the inliers); labels [K] int8 (+1 inlier,
    -1 other match, 0 unmatched)."""

    view: ImageFeatures
    matches: Matches
    vote: heading.Vote
    labels: np.ndarray

    @property
    def shift(self) -> float:
        return float(np.asarray(self.vote.shift))


def navigate(map_features: ImageFeatures, image, settings: FeatureSettings, ratio: float = 0.8,
             max_dy: float = 50.0, vote: heading.VoteSettings = heading.VoteSettings()) -> Frame:
    """The frame `image` (grey or colour uint8) against the (selected) `map_features`."""
    view = detect(image, settings)
    found = match(map_features, view, ratio, max_dy)
    voted = heading.histogram_vote(found.dx, found.matched, *vote)
    labels = np.asarray(heading.label_matches(found.dx, found.matched, vote=voted), np.int8)
    return Frame(view, found, voted, labels)
