"""Persistence filters over exponential, log-normal or Weibull survival priors, and their mixtures.

P(the feature, present from t0, is still present at t) after its detector outputs, with a
K-component `SurvivalPrior` (Saavedra-Ruiz et al.'s mixture of persistence filters; one component
is the plain filter). predict gives the belief of the component with the largest posterior weight.
The recursion is in `_mixture_filter`; Rosen's general-purpose prior is `tj.models.persistence`.
"""
from __future__ import annotations

from ._mixture_filter import filter_model
from ._survival import (SurvivalPrior, as_prior, exponential_prior, lognormal_prior,
                        weibull_prior)
from .base import TemporalModel
from .persistence import _check_time_order, _parameter, _probability
from .registry import ModelSpec, Option, number_or_numbers, register

__all__ = ["persistence_mixture", "SurvivalPrior", "exponential_prior", "lognormal_prior",
           "weibull_prior"]

_DEFAULT_PRIOR = exponential_prior([1 / 3600, 1 / 86400], [0.5, 0.5])


def persistence_mixture(prior: SurvivalPrior = _DEFAULT_PRIOR, P_M=0.1,  # noqa: N803
                        P_F=0.1) -> TemporalModel:
    """Mixture of persistence filters; predict gives P(the feature is still present at t) [F].

    prior: a SurvivalPrior (`exponential_prior`, `lognormal_prior`, `weibull_prior`), parameters
    [K] shared or [F, K] per feature. P_M: probability of missing a present feature; P_F: of
    detecting an absent one (scalars or [F]). `init(F, initialization_time=None)`: t0 per feature
    (absolute seconds); None starts each feature at its first observation.
    """
    prior = as_prior("prior", prior)
    return filter_model("persistence_mixture", prior, _parameter("P_M", P_M, _probability),
                        _parameter("P_F", P_F, _probability), False, _check_time_order)


register(ModelSpec(
    "persistence_mixture", persistence_mixture,
    options=(Option("P_M", number_or_numbers, "probability of missing a present feature"),
             Option("P_F", number_or_numbers, "probability of detecting an absent feature")),
    examples={"persistence_mixture_weibull": {
        "prior": weibull_prior([0.8, 1.5], [3600.0, 86400.0], [0.4, 0.6]), "P_M": 0.2,
        "P_F": 0.05}},
    invalid=({"P_M": 1.5}, {"P_F": -0.1}, {"P_M": [0.1, 2.0]}),
    tolerance=1e-5))
