"""Evaluation: how well scores predict the matches that later happened."""
from . import navigation
from .predictive import brier_score, log_loss, precision_at_fraction, roc_auc
from .statistics import Domination, PairedTests, cdf, domination, paired_tests
from . import grid, report, seasonal  # noqa: E402 - after the metrics they use

__all__ = ["navigation", "brier_score", "log_loss", "precision_at_fraction", "roc_auc",
           "Domination", "PairedTests", "cdf", "domination", "paired_tests", "grid", "report",
           "seasonal"]
