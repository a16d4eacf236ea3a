"""Evaluation: how well scores predict the matches that later happened."""
from .. import navigation
from . import metrics
from .metrics import brier_score, classification, log_loss, precision_at_fraction, roc_auc
from .statistics import Domination, PairedTests, cdf, domination, paired_tests
from .comparison import PredictiveComparison, PredictiveScores, predict_at, predictive
from . import grid, published, report, seasonal  # noqa: E402 - after the metrics they use

__all__ = ["navigation", "metrics", "brier_score", "classification", "log_loss",
           "precision_at_fraction", "roc_auc", "Domination", "PairedTests", "cdf", "domination",
           "paired_tests", "grid", "published", "report", "seasonal", "predictive", "predict_at",
           "PredictiveComparison", "PredictiveScores"]
