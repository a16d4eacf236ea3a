"""FreMEn fit, predict and update against a vectorised numpy implementation of the same formula.

Cases per layout and size (features x 128 observations, 84 periods, order 2, 100 prediction times):
fit (tj.fit), predict (100 times), update (one more visit folded into the fitted state),
fit+predict (tj.fit then model.predict) and fit_predict (tj.models.fremen_fit_predict, which never
forms the [F, K] statistics). numpy computes the same sums in float64: per observation phasors (event layout) or
per map phasors gathered for every feature (map layout), in blocks of features; it is timed on at
most `NUMPY_FEATURES` features and scaled linearly (its cost is linear in the number of features).
`fit/maps vs numpy matmul` compares the same fit with numpy doing one BLAS matrix product per map
instead (float64, both cores), a far stronger baseline than the vectorised formula.

`memory_row(features)` runs, in a fresh process, a map-layout fit + predict of that many features
by `tj.models.fremen_fit_predict` and by `tj.fit` + `model.predict`, and reports the peak resident
memory above the process's memory with the history loaded, against the history's own bytes.

Run: python -m benchmarks fremen --sizes 1e4,1e5,1e6
"""
from __future__ import annotations

import json
import subprocess
import sys
import time

import jax
import numpy as np

import tempjax as tj

from ._harness import Row, median, time_jax, time_numpy

STEPS = 128
FEATURES_PER_MAP = 500
QUERIES = 100
ORDER = 2
NUMPY_FEATURES = 10_000
NUMPY_BLOCK = 64


def make_history(features: int, layout: str, seed: int = 0) -> tj.History:
    """Random states over four weeks; map layout: 500 features per map; integer-second times."""
    rng = np.random.default_rng(seed)
    maps = max(1, features // FEATURES_PER_MAP)
    states = rng.integers(-1, 2, (features, STEPS), dtype=np.int8)
    if layout == "maps":
        visit_times = np.sort(rng.integers(0, 28 * 86400, (maps, STEPS)), axis=1)
        return tj.History.from_maps(visit_times + 1_700_000_000, states,
                                    rng.integers(0, maps, features))
    times = np.sort(rng.integers(0, 28 * 86400, (features, STEPS)), axis=1)
    return tj.History.from_events(times + 1_700_000_000, states)


def run(sizes, repeats) -> list[Row]:
    rows = []
    model = tj.models.fremen(order=ORDER)
    periods = np.asarray(model.params["periods"])
    for features in sizes:
        for layout in ("maps", "events"):
            history = make_history(features, layout)
            queries = history.times[history.mask].max() + np.linspace(0, 7 * 86400, QUERIES)
            numpy_history = _subset(history, min(features, NUMPY_FEATURES))
            scale = features / numpy_history.num_features
            numpy_runs = max(1, min(repeats, 3))
            note = {"layout": layout, "numpy_features": numpy_history.num_features,
                    "periods": len(periods), "order": ORDER}

            fit_compile, fit_runs = time_jax(lambda: tj.fit(model, history).stats,
                                             repeats=repeats)
            numpy_fit = time_numpy(lambda: numpy_sums(numpy_history, periods), repeats=numpy_runs)
            rows.append(_row(f"fit/{layout}", features, STEPS, fit_compile, fit_runs, numpy_fit,
                             scale, note))
            if layout == "maps":
                numpy_matmul = time_numpy(lambda: numpy_sums_by_map(numpy_history, periods),
                                          repeats=numpy_runs)
                rows.append(_row("fit/maps vs numpy matmul", features, STEPS, fit_compile,
                                 fit_runs, numpy_matmul, scale,
                                 {**note, "numpy": "one BLAS matrix product per map"}))

            state = tj.fit(model, history)
            sums = numpy_sums(numpy_history, periods)
            origin = numpy_history.origin
            predict_compile, predict_runs = time_jax(model.predict, state, queries,
                                                     repeats=repeats)
            numpy_predict_runs = time_numpy(
                lambda: numpy_predict(sums, periods, ORDER, queries - origin), repeats=numpy_runs)
            rows.append(_row(f"predict/{layout}", features, QUERIES, predict_compile,
                             predict_runs, numpy_predict_runs, scale,
                             {**note, "observations_are": "prediction times"}))

            visit = history.step(STEPS - 1)
            numpy_visit = numpy_history.step(STEPS - 1)
            update_compile, update_runs = time_jax(lambda: model.update(state, visit).stats,
                                                   repeats=repeats)
            numpy_update = time_numpy(
                lambda: _add(sums, numpy_sums(numpy_visit, periods)), repeats=numpy_runs)
            rows.append(_row(f"update/{layout}", features, 1, update_compile, update_runs,
                             numpy_update, scale, {**note, "observations_are": "one visit"}))

            both_compile, both_runs = time_jax(
                lambda: model.predict(tj.fit(model, history), queries), repeats=repeats)
            numpy_both = [fit + predict for fit, predict in zip(numpy_fit, numpy_predict_runs)]
            rows.append(_row(f"fit+predict/{layout}", features, STEPS, both_compile, both_runs,
                             numpy_both, scale, {**note, "queries": QUERIES}))

            lean_compile, lean_runs = time_jax(
                lambda: tj.models.fremen_fit_predict(model, history, queries), repeats=repeats)
            rows.append(_row(f"fit_predict/{layout}", features, STEPS, lean_compile, lean_runs,
                             numpy_both, scale, {**note, "queries": QUERIES,
                                                 "path": "tj.models.fremen_fit_predict"}))
            del state, history
        if features == max(sizes):
            rows.append(memory_row(features))
    return rows


def _row(case, features, observations, compile_s, runs, numpy_runs, scale, notes) -> Row:
    return Row("fremen", case, features, observations, compile_s, median(runs),
               median(numpy_runs) * scale, runs, [r * scale for r in numpy_runs], dict(notes))


# -- numpy: the same formula, vectorised ----------------------------------------------------------


def numpy_sums(history: tj.History, periods: np.ndarray):
    """(n [F], sum x [F], sum x e^{jwt} [F, K], sum e^{jwt} [F, K]) in float64, times since the
    history's origin."""
    obs = history.observations()
    x = (obs.states == 1).astype(np.float64)
    valid = obs.feature_mask
    omega = 2 * np.pi / periods
    signal = np.empty((len(x), len(periods)), np.complex128)
    balance = np.empty_like(signal)
    if obs.group is not None:
        map_phasors = np.exp(1j * omega * np.fmod(obs.times.astype(np.float64)[..., None],
                                                  periods)) * obs.mask[..., None]
    for start in range(0, len(x), NUMPY_BLOCK):
        block = slice(start, start + NUMPY_BLOCK)
        if obs.group is None:
            phasors = np.exp(1j * omega * np.fmod(obs.times[block].astype(np.float64)[..., None],
                                                  periods)) * valid[block, :, None]
        else:
            phasors = map_phasors[obs.group[block]]
        signal[block] = np.einsum("ft,ftk->fk", x[block], phasors)
        balance[block] = phasors.sum(axis=1)
    return valid.sum(axis=1), x.sum(axis=1), signal, balance


def numpy_sums_by_map(history: tj.History, periods: np.ndarray):
    """`numpy_sums` of a map-layout history with one float64 BLAS product [features of the map, T]
    x [T, 2K] per map (a Python loop over the maps): what a numpy user who knows BLAS writes."""
    obs = history.observations()
    x = (obs.states == 1).astype(np.float64)
    angle = 2 * np.pi / periods * np.fmod(obs.times.astype(np.float64)[..., None], periods)
    phasors = np.concatenate([np.cos(angle), np.sin(angle)], axis=-1) * obs.mask[..., None]
    order = np.argsort(obs.group, kind="stable")
    bounds = np.searchsorted(obs.group[order], np.arange(len(obs.times) + 1))
    sums = np.zeros((len(x), 2 * len(periods)))
    for row in range(len(obs.times)):
        members = order[bounds[row]:bounds[row + 1]]
        sums[members] = x[members] @ phasors[row]
    balance = phasors.sum(axis=1)[obs.group]
    signal, balance = (a[:, :len(periods)] + 1j * a[:, len(periods):] for a in (sums, balance))
    return obs.feature_mask.sum(axis=1), x.sum(axis=1), signal, balance


def numpy_predict(sums, periods, order, offsets):
    count, positives, signal, balance = sums
    n = np.maximum(count, 1)
    mean = positives / n
    c = (signal - mean[:, None] * balance) / n[:, None]
    kept = np.argsort(-np.abs(c), axis=1, kind="stable")[:, :order]
    coefficients = np.take_along_axis(c, kept, axis=1)
    waves = np.exp(-1j * 2 * np.pi * np.fmod(offsets[:, None], periods) / periods)   # [Q, K]
    scores = mean[:, None] + 2 * np.real(np.einsum("fj,fjq->fq", coefficients, waves.T[kept]))
    return np.clip(scores, 0.01, 0.99)


def _add(sums, more):
    return tuple(a + b for a, b in zip(sums, more))


def _subset(history: tj.History, features: int) -> tj.History:
    """About `features` features for numpy to time; in the map layout the features of the first
    maps, so that features per map (and the per-map share of the work) stay as in the full route."""
    obs = history.observations()
    if features == history.num_features:
        return history
    if obs.group is None:
        return tj.History(obs.states[:features], obs.times[:features], obs.mask[:features],
                          history.origin)
    maps = max(1, round(history.num_maps * features / history.num_features))
    chosen = obs.group < maps
    return tj.History(obs.states[chosen], obs.times[:maps], obs.mask[:maps], history.origin,
                      obs.group[chosen])


# -- peak memory --------------------------------------------------------------------------------


def memory_row(features: int) -> Row:
    """Peak RSS of a map-layout fit + predict, each way in its own process."""
    notes = {"layout": "maps", "queries": 1}
    runs = {}
    for way in ("fit_predict", "fit_then_predict"):
        output = subprocess.run([sys.executable, "-m", "benchmarks.bench_fremen", way,
                                 str(features)], check=True, capture_output=True, text=True)
        runs[way] = json.loads(output.stdout.splitlines()[-1])
    lean = runs["fit_predict"]
    notes.update({way: result for way, result in runs.items()})
    return Row("fremen", "memory/maps", features, STEPS, lean["compile_s"], lean["run_s"],
               notes=notes)


def _rss_bytes() -> int:
    with open("/proc/self/status") as status:
        fields = dict(line.split(":", 1) for line in status)
    return int(fields["VmRSS"].split()[0]) * 1024


def _peak_bytes() -> int:
    with open("/proc/self/status") as status:
        fields = dict(line.split(":", 1) for line in status)
    return int(fields["VmHWM"].split()[0]) * 1024


def _reset_peak() -> None:
    # Linux: writing 5 to clear_refs resets the peak resident set size (VmHWM) to the current one.
    with open("/proc/self/clear_refs", "w") as file:
        file.write("5")


def _measure(way: str, features: int) -> dict:
    history = make_history(features, "maps")
    model = tj.models.fremen(order=ORDER)
    time_point = float(history.times[history.mask].max() + 86400)
    small = make_history(1000, "maps", seed=1)
    if way == "fit_predict":
        def call(h):
            return tj.models.fremen_fit_predict(model, h, time_point)
    else:
        def call(h):
            return model.predict(tj.fit(model, h), time_point)
    jax.block_until_ready(call(small))  # libraries loaded, so they count in the baseline
    result = {"history_bytes": history.nbytes}
    for stage in ("first", "again"):  # the first call compiles, the second only runs
        _reset_peak()
        baseline = _rss_bytes()
        start = time.perf_counter()
        scores = jax.block_until_ready(call(history))
        result[f"{stage}_s"] = time.perf_counter() - start
        result[f"{stage}_peak_above_baseline_bytes"] = _peak_bytes() - baseline
        result[f"{stage}_ratio_to_history"] = (_peak_bytes() - baseline) / history.nbytes
        result[f"{stage}_baseline_rss_bytes"] = baseline
        del scores
    result["compile_s"] = result["first_s"] - result["again_s"]
    result["run_s"] = result["again_s"]
    return result

if __name__ == "__main__":
    print(json.dumps(_measure(sys.argv[1], int(float(sys.argv[2])))))
