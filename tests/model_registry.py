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
    Entry("persistence",
          lambda **kw: tj.models.persistence(**{"lambda_l": 1e-7, "lambda_u": 1e-4, "P_M": 0.2,
                                                "P_F": 0.05, **kw}),
          bad_params=({"P_M": 1.5}, {"P_F": -0.1}, {"P_M": [0.1, 2.0]}, {"lambda_l": 1e-3},
                      {"lambda_l": 0.0}, {"lambda_u": -1.0}, {"lambda_l": float("nan")},
                      {"lambda_l": [1e-7, 1e-6], "lambda_u": [1e-4]})),
    # atol: the contract's histories have fractional times up to 14 days from their origins, where
    # float32 offsets are 0.06 s apart; through a 2-hour period that moves a prediction by ~2e-5
    # when visits are rebased onto another origin. Integer-second times are exact (test_fremen.py).
    Entry("fremen", lambda **kw: tj.models.fremen(**{"order": 2, **kw}),
          bad_params=({"order": -1}, {"periods": [86400.0, 0.0]}, {"periods": [86400.0, -3600.0]},
                      {"periods": [3600.0, float("nan")]}, {"periods": [3600.0, 3600.0]},
                      {"periods": []}, {"max_period": 3600}, {"order": 85},
                      {"clip": (0.9, 0.1)}, {"clip": (-0.1, 0.9)}, {"clip": (0.1, 1.5)},
                      {"clip": (0.1, float("nan"))}),
          atol=5e-5),
    Entry("periodic", lambda **kw: tj.models.periodic(**{"order": 2, **kw}),
          bad_params=({"order": 0}, {"order": -1}, {"l2": -1.0}, {"learning_rate": 0.0},
                      {"max_period": 3600}, {"order": 85}, {"check_every": 0}),
          atol=5e-5),
    Entry("periodic_shared", lambda **kw: tj.models.periodic(**{"order": 2, "shared": True, **kw}),
          bad_params=({"tolerance": -1.0}, {"steps": -3}), atol=5e-5),
    Entry("time_histogram", lambda **kw: tj.models.time_histogram(**{"bin_width": 3600.0, **kw}),
          bad_params=({"period": 0.0}, {"bin_width": -1.0}, {"bin_width": 7000.0})),
]
