"""The demo's navigation table: every model x strategy plus the baseline, from the repeat loop."""
import jax
import numpy as np

import tempjax as tj
from tempjax.cli import demo


def test_navigation_table_rows_are_replays_of_the_route():
    route = tj.datasets.simulate_route(num_maps=5, features_per_map=40, days=4, seed=3)
    entries = [demo.MODELS[0], demo.MODELS[3]]  # static (the baseline) and the sliding average
    experiment = demo.prepare(route, 3, entries, show_progress=False)
    table = demo.navigation_table(experiment)
    counts = demo.scaled_n(40)
    assert counts == [5, 10, 20]
    labels = [row[0] for row in table.rows]
    assert labels[0] == "static all" and len(labels) == 1 + 9
    assert labels[1:4] == [f"{entries[1].label} n_best({n}->{c})"
                           for n, c in zip(demo.THESIS_N, counts)]
    assert labels[4] == f"{entries[1].label} quantile(p=0.25)"
    assert labels[-1] == f"{entries[1].label} monte_carlo(1000->20)"
    visits = demo.later_visits(experiment)
    assert len(visits) == len(experiment.test_columns)
    model = entries[1].build()
    _, outcome = tj.replay(model, tj.fit(model, experiment.train),
                           tj.strategies.strategy("quantile", 0.5), visits,
                           key=jax.random.key(route.settings["seed"]))
    expected = tj.evaluation.navigation.summary(outcome.metrics)
    row = table.rows[labels.index(f"{entries[1].label} quantile(p=0.5)")]
    assert row[1:] == [f"{expected['n_correct']:.1f}", f"{expected['n_matched']:.1f}",
                       f"{expected['r_ci']:.2f}", f"{expected['r_ca']:.3f}",
                       f"{expected['mean_deviation']:.2f}", f"{expected['median_deviation']:.2f}"]
    baseline = [float(cell) for cell in table.rows[0][1:3]]
    assert baseline[0] <= baseline[1]  # correctly matched <= matched
    assert "Best temporal configuration" in table.notes[-1]
    assert demo.navigation_table in demo.TABLES
