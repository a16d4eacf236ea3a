"""Figures of an evaluation (matplotlib, the `plot` extra).

Every function returns a matplotlib Figure (`figure.savefig("name.png")` writes it; a notebook shows
it). Figures are made without pyplot, so nothing depends on, or changes, the pyplot backend.
"""
from __future__ import annotations

import numpy as np

from ._optional import require


def _figure(size):
    figure_module = require("matplotlib.figure", "plotting")
    return figure_module.Figure(figsize=size, dpi=120)


def deviation_cdf(deviations, labels, highlight=(), baseline: int | None = 0,
                  limit: float | None = None, title: str = "Heading deviation"):
    """Cumulative distribution of the deviations [C, N] (px) of every configuration.

    highlight: indices drawn in colour with a legend (the others thin and grey); baseline: the index
    drawn in black, or None. limit: the largest deviation shown (default: the largest).
    """
    colours = require("matplotlib", "plotting").colormaps["tab10"]
    deviations = np.asarray(deviations, np.float64)
    limit = float(np.max(deviations)) if limit is None else limit
    highlight = [i for i in highlight if i != baseline]
    figure = _figure((8, 5))
    axes = figure.subplots()
    sorted_values = np.sort(deviations, axis=1)
    share = np.arange(1, deviations.shape[1] + 1) / deviations.shape[1]
    for index, values in enumerate(sorted_values):
        if index in highlight or index == baseline:
            continue
        axes.step(values, share, where="post", color="0.8", linewidth=0.7)
    for rank, index in enumerate(highlight):
        axes.step(sorted_values[index], share, where="post", color=colours(rank % 10),
                  linewidth=1.5, label=labels[index])
    if baseline is not None:
        axes.step(sorted_values[baseline], share, where="post", color="black", linewidth=2.2,
                  label=f"{labels[baseline]} (baseline)")
    axes.set_xlim(0, max(limit, 1.0))
    axes.set_ylim(0, 1.01)
    axes.set_xlabel("heading deviation |truth - estimate| (px)")
    axes.set_ylabel("share of local maps x traversals")
    axes.set_title(title)
    axes.grid(alpha=0.3)
    axes.legend(fontsize=7, loc="lower right")
    figure.tight_layout()
    return figure


def bars(values, labels, ylabel: str, baseline: int | None = 0, title: str = "",
         horizontal: bool = False):
    """One bar per configuration, in the given order; the baseline's bar and level in black.

    horizontal: bars from top to bottom with the labels beside them, readable for long labels
    (`ylabel` then names the value axis, along the bottom).
    """
    values = np.asarray(values, np.float64)
    colours = ["0.15" if i == baseline else "tab:blue" for i in range(len(values))]
    positions = np.arange(len(values))
    if horizontal:
        figure = _figure((8, max(3.0, 0.28 * len(values) + 1.5)))
        axes = figure.subplots()
        axes.barh(positions, values, color=colours)
        if baseline is not None:
            axes.axvline(values[baseline], color="black", linewidth=0.8, linestyle="--")
        axes.set_yticks(positions)
        axes.set_yticklabels(labels, fontsize=8)
        axes.set_ylim(len(values) - 0.4, -0.6)  # the first value on top
        axes.set_xlabel(ylabel)
        axes.grid(axis="x", alpha=0.3)
    else:
        figure = _figure((max(6.0, 0.22 * len(values) + 2), 5))
        axes = figure.subplots()
        axes.bar(positions, values, color=colours)
        if baseline is not None:
            axes.axhline(values[baseline], color="black", linewidth=0.8, linestyle="--")
        axes.set_xticks(positions)
        axes.set_xticklabels(labels, rotation=90, fontsize=6)
        axes.set_xlim(-0.6, len(values) - 0.4)
        axes.set_ylabel(ylabel)
        axes.grid(axis="y", alpha=0.3)
    axes.set_title(title, fontsize=10)
    figure.tight_layout()
    return figure
