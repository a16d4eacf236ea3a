"""A writer process for the store tests: appends traversals to one route of a store.

python tests/store_writer.py STORE ROUTE SEED FIRST STEPS: appends steps FIRST .. FIRST + STEPS - 1
(STEPS < 0: until killed), printing 'begin k' and 'end k' around each append.
"""
import sys

import numpy as np

import tempjax as tj


def traversal(route, seed: int, step: int):
    """(times [M], states [F], visited [M]) of append number `step`, the same in every process."""
    rng = np.random.default_rng([seed, step])
    times = route.origin + 10**6 + step * 3600 + rng.integers(0, 100, route.num_maps)
    states = rng.integers(-1, 2, route.num_features)
    visited = rng.random(route.num_maps) < 0.9
    return times, states, visited


def main(url, name, seed, first, steps) -> None:
    route = tj.store.open(url, mode="r+")[name]
    step = first
    while steps < 0 or step < first + steps:
        arrays = traversal(route, seed, step)
        print(f"begin {step}", flush=True)
        route.append(*arrays)
        print(f"end {step}", flush=True)
        step += 1


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2], *map(int, sys.argv[3:6]))
