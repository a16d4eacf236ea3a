"""Random histories and small utilities shared by the tests."""
import contextlib
import logging
import re

import jax
import numpy as np

import tempjax as tj


def random_maps(seed=0, num_features=40, num_maps=6, num_steps=9, origin=0.0, span=14 * 86400.0,
                visit_probability=0.8):
    """(visit_times [M, T], states [F, T], feature_map [F], visit_mask [M, T]) with sorted times."""
    rng = np.random.default_rng(seed)
    visit_times = origin + np.sort(rng.uniform(0, span, (num_maps, num_steps)), axis=1)
    visit_mask = rng.random((num_maps, num_steps)) < visit_probability
    feature_map = rng.integers(0, num_maps, num_features)
    states = rng.choice([-1, 0, 1], size=(num_features, num_steps), p=[0.2, 0.3, 0.5])
    return visit_times, states, feature_map, visit_mask


def random_map_history(seed=0, **kwargs) -> tj.History:
    visit_times, states, feature_map, visit_mask = random_maps(seed, **kwargs)
    return tj.History.from_maps(visit_times, states, feature_map, visit_mask)


def as_events(history: tj.History) -> tj.History:
    return tj.History.from_events(history.times, history.states, history.mask)


@contextlib.contextmanager
def compiled_functions():
    """Names of the functions XLA compiles inside the block (eager slicing of results excluded)."""
    names = []

    class Collect(logging.Handler):
        def emit(self, record):
            match = re.match(r"Compiling (\S+)", record.getMessage())
            if match and "slice" not in match.group(1):
                names.append(match.group(1))

    handler = Collect(level=logging.DEBUG)
    logger = logging.getLogger("jax")
    logger.addHandler(handler)
    previous = jax.config.jax_log_compiles
    jax.config.update("jax_log_compiles", True)
    try:
        yield names
    finally:
        jax.config.update("jax_log_compiles", previous)
        logger.removeHandler(handler)
