"""Emergence filters (and their mixtures) over exponential, log-normal or Weibull survival priors.

P(a feature absent since t0 has (re)appeared by t) after its detector outputs: the persistence
filter of "still absent" (Saavedra-Ruiz et al.), with P_M, P_F replaced by 1 - P_F, 1 - P_M and
the belief 1 - P(still absent). A K-component prior gives a mixture; predict gives the belief of
the component with the largest posterior weight. The recursion is in `_mixture_filter`.
"""
from __future__ import annotations

from ._mixture_filter import filter_model
from ._survival import SurvivalPrior, as_prior, exponential_prior, lognormal_prior
from .base import TemporalModel
from .persistence import _check_time_order, _parameter, _probability
from .registry import ModelSpec, Option, number_or_numbers, register

__all__ = ["emergence"]

_DEFAULT_PRIOR = exponential_prior([1 / 3600, 1 / 86400], [0.5, 0.5])


def emergence(prior: SurvivalPrior = _DEFAULT_PRIOR, P_M=0.1, P_F=0.1) -> TemporalModel:  # noqa: N803
    """Emergence filter (mixture); predict gives P(the feature is present at t) [F].

    prior: a SurvivalPrior of the time until the feature appears, [K] or [F, K]. P_M, P_F: the
    detector's miss and false-alarm probabilities (scalars or [F]). `init(F,
    initialization_time=None)`: when each feature was last known absent; None: its first
    observation.
    """
    prior = as_prior("prior", prior)
    return filter_model("emergence", prior, _parameter("P_M", P_M, _probability),
                        _parameter("P_F", P_F, _probability), True, _check_time_order)


register(ModelSpec(
    "emergence", emergence,
    options=(Option("P_M", number_or_numbers, "probability of missing a present feature"),
             Option("P_F", number_or_numbers, "probability of detecting an absent feature")),
    examples={"emergence_mixture_lognormal": {
        "prior": lognormal_prior([8.0, 11.0], [1.0, 0.5], [0.3, 0.7])}},
    invalid=({"P_M": 1.5}, {"P_F": -0.1}, {"P_F": [0.1, float("nan")]}),
    tolerance=1e-5))
