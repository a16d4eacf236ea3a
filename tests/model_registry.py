"""Every model that must pass the shared contract suite (tests/test_model_contract.py).

An entry: a name, a factory building the model with typical hyper-parameters, the keyword sets that
must make the factory raise ValueError, and the tolerance of the agreement checks.
"""
from typing import Callable, NamedTuple

import tempjax as tj


class Entry(NamedTuple):
    name: str
    build: Callable[..., tj.TemporalModel]
    bad_params: tuple = ()
    atol: float = 1e-5


MODELS = [
    Entry("static", tj.models.static),
    Entry("sum", tj.models.sum),
    Entry("weighted_sum", lambda **kw: tj.models.weighted_sum(**{"w": 2.0, **kw}),
          bad_params=({"w": -1.0}, {"w": float("nan")})),
    Entry("sliding_average", lambda **kw: tj.models.sliding_average(**{"tau": 43200.0, **kw}),
          bad_params=({"tau": 0.0}, {"tau": -5.0}, {"tau": float("inf")})),
]
