"""Several local devices: the feature axis of fit, predict and strategies split over 4 CPU devices
(a subprocess with XLA_FLAGS=--xla_force_host_platform_device_count=4) gives the results of one."""
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]

# Scores and selections of a map-layout and an event-layout history; prints the device count and
# how many devices the fitted statistics and the scores lie on.
SCRIPT = r"""
import json, sys
import jax, numpy as np
import tempjax as tj
sys.path.insert(0, "tests")
from helpers import as_events, random_map_history

history = random_map_history(3, num_features=1000, num_maps=37, num_steps=12, origin=1.7e9)
times = np.array([1.7e9 + 15 * 86400, 1.7e9 + 15.3 * 86400])
results, spread = {}, {}
for layout, data in (("maps", history), ("events", as_events(history))):
    for name, model in (("sliding_average", tj.models.sliding_average(43200.0)),
                        ("weighted_sum", tj.models.weighted_sum(2.0)),
                        ("persistence", tj.models.persistence())):
        state = tj.fit(model, data)
        scores = model.predict(state, times)
        spread[f"{layout} {name}"] = len(jax.tree_util.tree_leaves(state.stats)[0].devices())
        results[f"{layout} {name}"] = np.asarray(scores).tolist()
        for strategy in ("n_best:7", "quantile:0.3"):
            chosen = tj.strategies.parse(strategy).select(np.asarray(scores).T,
                                                          data.feature_map, data.num_maps)
            results[f"{layout} {name} {strategy}"] = np.asarray(chosen).astype(int).tolist()
print(json.dumps({"devices": jax.local_device_count(), "spread": spread, "results": results}))
"""


def run(devices: int) -> dict:
    environment = dict(os.environ, XLA_FLAGS=f"--xla_force_host_platform_device_count={devices}",
                       JAX_PLATFORMS="cpu")
    done = subprocess.run([sys.executable, "-c", SCRIPT], cwd=ROOT, env=environment,
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
    return json.loads(done.stdout.strip().splitlines()[-1])


def test_four_devices_give_the_results_of_one():
    one, four = run(1), run(4)
    assert (one["devices"], four["devices"]) == (1, 4)
    assert set(one["spread"].values()) == {1}
    assert set(four["spread"].values()) == {4}  # the statistics are split over the devices
    assert one["results"].keys() == four["results"].keys()
    for case, expected in one["results"].items():
        np.testing.assert_array_equal(np.array(four["results"][case]), np.array(expected),
                                      err_msg=case)
