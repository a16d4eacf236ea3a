"""FreMEn fit, predict and update against a vectorised numpy implementation of the same formula.

Cases per layout and size (features x 128 observations, 84 periods, order 2, 100 prediction times):
fit (tj.fit), predict (100 times), update (one more visit folded into the fitted state),
fit+predict (tj.fit then model.predict) and fit_predict (tj.models.fremen_fit_predict, which never
forms the [F, K] statistics). numpy computes the same sums in float64: per observation phasors (event layout) or
per map phasors gathered for every feature (map layout), in blocks of features; it is timed on at
most `NUMPY_FEATURES` features and scaled linearly (its cost is linear in the number of features).
`fit/maps vs numpy matmul` compares the same fit with numpy doing one BLAS matrix product per map
instead (float64, both cores), a far stronger baseline than the vectorised formula.

`c_rows(features)` times the original algorithm in C against the event-layout fit + predict: per
feature, one cosf and one sinf per observation and period feeding four sums (CFrelement::add), the
amplitudes, phases and sort of the components (CFrelement::update) and the estimate loop over the
prediction times (CFrelement::estimate), on the same uint32 epoch times (prediction times
truncated to whole seconds), timed on at most `C_FEATURES` features and scaled linearly like
numpy. `cc -O2` compiles it into a temporary folder at benchmark time (the rows are skipped, with
the reason printed, without a compiler). Each repeat runs C once and then each tempjax call once,
so both see the same background load: tempjax on one thread (a subprocess pinned to one core
with `taskset -c 0`, XLA's thread pool off), and on every core in this process.

`memory_row(features)` runs, in a fresh process, a map-layout fit + predict of that many features
by `tj.models.fremen_fit_predict` and by `tj.fit` + `model.predict`, and reports the peak resident
memory above the process's memory with the history loaded, against the history's own bytes.

Run: python -m benchmarks fremen --sizes 1e4,1e5,1e6
"""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import tempfile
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
C_FEATURES = 10_000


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
            queries = _queries(history)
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
        rows += c_rows(features, repeats)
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


# -- the original algorithm in C, one thread -------------------------------------------------------

C_SOURCE = r"""
#include <math.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <time.h>

typedef struct { float amplitude, phase, period; } component;

static int stronger(const void *a, const void *b) {
    float x = ((const component *)a)->amplitude, y = ((const component *)b)->amplitude;
    return (x < y) - (x > y);
}

static double now(void) {
    struct timespec t;
    clock_gettime(CLOCK_MONOTONIC, &t);
    return t.tv_sec + 1e-9 * t.tv_nsec;
}

/* argv: F T K Q order data-file; prints the seconds of one fit + predict of every feature. */
int main(int argc, char **argv) {
    if (argc != 7) return 2;
    long F = atol(argv[1]), T = atol(argv[2]), K = atol(argv[3]), Q = atol(argv[4]);
    int order = atoi(argv[5]);
    FILE *file = fopen(argv[6], "rb");
    uint32_t *times = malloc(F * T * 4), *queries = malloc(Q * 4);
    float *states = malloc(F * T * 4), *periods = malloc(K * 4), *probs = malloc(F * Q * 4);
    float *sums = malloc(4 * K * 4);
    component *spectrum = malloc(K * sizeof(component));
    if (file == NULL || fread(times, 4, F * T, file) != (size_t)(F * T)
        || fread(states, 4, F * T, file) != (size_t)(F * T)
        || fread(periods, 4, K, file) != (size_t)K || fread(queries, 4, Q, file) != (size_t)Q)
        return 3;
    fclose(file);
    double start = now();
    for (long f = 0; f < F; f++) {
        const uint32_t *t = times + f * T;
        const float *x = states + f * T;
        float gain = 0;
        for (long k = 0; k < 4 * K; k++) sums[k] = 0;
        for (long j = 0; j < T; j++) gain += x[j];
        gain /= T;
        for (long j = 0; j < T; j++)
            for (long k = 0; k < K; k++) {
                float angle = 2 * M_PI * (float)t[j] / periods[k];
                float c = cosf(angle), s = sinf(angle);
                sums[4 * k] += x[j] * c;
                sums[4 * k + 1] += x[j] * s;
                sums[4 * k + 2] += gain * c;
                sums[4 * k + 3] += gain * s;
            }
        for (long k = 0; k < K; k++) {
            float re = sums[4 * k] - sums[4 * k + 2], im = sums[4 * k + 1] - sums[4 * k + 3];
            spectrum[k].amplitude = sqrtf(re * re + im * im) / T;
            spectrum[k].phase = atan2f(im, re);
            spectrum[k].period = periods[k];
        }
        qsort(spectrum, K, sizeof(component), stronger);
        for (long q = 0; q < Q; q++) {
            float time = queries[q], estimate = gain;
            for (int i = 0; i < order; i++)
                estimate += 2 * spectrum[i].amplitude *
                            cosf(time / spectrum[i].period * 2 * M_PI - spectrum[i].phase);
            probs[f * Q + q] = estimate < 0.01f ? 0.01f : estimate > 0.99f ? 0.99f : estimate;
        }
    }
    double seconds = now() - start;
    double total = 0;  /* read every prediction, so that none of the work can be left out */
    for (long i = 0; i < F * Q; i++) total += probs[i];
    printf("%.9f %.6f\n", seconds, total);
    return 0;
}
"""
ONE_THREAD_FLAGS = "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1"


def c_rows(features: int, repeats: int) -> list[Row]:
    """Event-layout fit + predict (both ways) against the original algorithm in C, tempjax on one
    thread and on every core; [] with a printed reason where C cannot be compiled or run."""
    compiler = shutil.which("cc")
    if compiler is None:
        print("fremen: C rows skipped: no `cc` compiler on PATH", file=sys.stderr)
        return []
    with tempfile.TemporaryDirectory() as folder:
        binary, data = os.path.join(folder, "fremen"), os.path.join(folder, "data.bin")
        built = subprocess.run([compiler, "-O2", "-o", binary, "-x", "c", "-", "-lm"],
                               input=C_SOURCE, capture_output=True, text=True)
        if built.returncode:
            print(f"fremen: C rows skipped: `cc -O2` failed: {built.stderr.strip()}",
                  file=sys.stderr)
            return []
        c_features = min(features, C_FEATURES)
        _write_c_inputs(data, features, c_features)
        command = [binary, str(c_features), str(STEPS), str(len(_periods())), str(QUERIES),
                   str(ORDER), data]
        pinned = shutil.which("taskset") is not None
        child = ([shutil.which("taskset"), "-c", "0"] if pinned else []) + [
            sys.executable, "-m", "benchmarks.bench_fremen", "one_thread", str(features),
            str(repeats), str(features / c_features), *command]
        environment = {**os.environ, "XLA_FLAGS": (os.environ.get("XLA_FLAGS", "") + " "
                                                   + ONE_THREAD_FLAGS).strip()}
        output = subprocess.run(child, check=True, capture_output=True, text=True,
                                env=environment)
        one_thread = json.loads(output.stdout.splitlines()[-1])
        every_core = _against_c(command, features, repeats, features / c_features)
    rows = []
    for threads, result in (("1 thread", one_thread), ("every core", every_core)):
        for way in ("fit+predict", "fit_predict"):
            notes = {"layout": "events", "queries": QUERIES, "periods": len(_periods()),
                     "order": ORDER, "baseline": "original FreMEn algorithm in C, cc -O2, one "
                     "thread (the numpy columns)", "tempjax_threads": threads,
                     "pinned_to_one_core": pinned and threads == "1 thread",
                     "c_features": c_features,
                     "c_ns_per_observation_period": 1e9 * median(result["c"])
                     / (features * STEPS * len(_periods())),
                     "tempjax_ns_per_observation_period": 1e9 * median(result[way])
                     / (features * STEPS * len(_periods()))}
            rows.append(Row("fremen", f"{way}/events vs C ({threads})", features, STEPS,
                            result[f"{way}_compile"], median(result[way]), median(result["c"]),
                            result[way], result["c"], notes))
    return rows


def _periods() -> np.ndarray:
    return np.asarray(tj.models.fremen(order=ORDER).params["periods"])


def _queries(history: tj.History) -> np.ndarray:
    return history.times[history.mask].max() + np.linspace(0, 7 * 86400, QUERIES)


def _write_c_inputs(path: str, features: int, first: int) -> None:
    """The `first` features of the event history of `run` (`features` features) as the C program
    reads them: uint32 times [F, T], float32 states [F, T] (1 for +1, else 0), float32 periods [K],
    uint32 prediction times [Q]."""
    history = make_history(features, "events")
    with open(path, "wb") as file:
        history.times[:first].astype(np.uint32).tofile(file)
        (history.observations().states[:first] == 1).astype(np.float32).tofile(file)
        _periods().astype(np.float32).tofile(file)
        _queries(history).astype(np.uint32).tofile(file)


def _against_c(command, features: int, repeats: int, scale: float) -> dict:
    """Seconds of the C program (its own timing, without its start and its reading of the
    inputs, times `scale`: the features of the history over those C was given) and of both
    tempjax fit + predict calls, one run of each per repeat."""
    history = make_history(features, "events")
    queries = _queries(history)
    model = tj.models.fremen(order=ORDER)
    calls = {"fit+predict": lambda: model.predict(tj.fit(model, history), queries),
             "fit_predict": lambda: tj.models.fremen_fit_predict(model, history, queries)}
    result = {"c": []}
    for way, call in calls.items():
        start = time.perf_counter()
        jax.block_until_ready(call())
        result[f"{way}_compile"], result[way] = time.perf_counter() - start, []
    for _ in range(repeats):
        output = subprocess.run(command, check=True, capture_output=True, text=True)
        result["c"].append(float(output.stdout.split()[0]) * scale)
        for way, call in calls.items():
            start = time.perf_counter()
            jax.block_until_ready(call())
            result[way].append(time.perf_counter() - start)
    return result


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
    if sys.argv[1] == "one_thread":  # features repeats scale C-command...
        print(json.dumps(_against_c(sys.argv[5:], int(sys.argv[2]), int(sys.argv[3]),
                                    float(sys.argv[4]))))
    else:
        print(json.dumps(_measure(sys.argv[1], int(float(sys.argv[2])))))
