"""Perpetua, batched over features, against a loop over the features and against numpy.

Histories: event layout, F features x 128 observations each at random times over two days, every
feature alternating present / absent phases (exponential durations, means 3 h / 1 h), detector
outputs with P_M = P_F = 0.1. Perpetua: exponential priors, two components, num_steps = 5.

- `fit priors+filter`: `tj.models.fit_perpetua(history)` (BIC over 1-2 components for both
  priors) then `tj.fit(model, history)` and `model.predict(state, t)`: what a user calls.
- `filter`: `tj.fit` + `predict` of a model with fixed priors.
- `loop`: the same calls one feature at a time (a one-feature History each), as the original runs
  (it filters one landmark at a time); timed on `LOOP_FEATURES` features and scaled linearly.
  `loop per observation`: the filter only, one `model.update` per observation, the original's
  call pattern (one update call per detection); timed on `LOOP_FEATURES` features and scaled.
- numpy: the same float32 recursion and switching simulation of the filter (exponential prior),
  vectorised over the features with loops over the observations and the sub-steps; the ratio is
  that of the `filter` case. Its beliefs are checked against the kernel's (1e-3 on 99 % of the
  features: a belief within float32 rounding of a threshold may switch in one and not the other);
  timed on at most `NUMPY_FEATURES` features and scaled linearly.

Run: python -m benchmarks perpetua --sizes 1e3,1e4 --repeats 3
"""
from __future__ import annotations

import time

import jax
import numpy as np

import tempjax as tj
from tempjax._time import bucket

from ._harness import Row, median, time_interleaved

STEPS = 128
LOOP_FEATURES = 8
NUMPY_FEATURES = 1000
NUM_STEPS = 5
P_MISS = P_FALSE = 0.1
PERSISTENCE = ([1 / 3600, 1 / 36000], [0.6, 0.4])
EMERGENCE = ([1 / 1800, 1 / 18000], [0.6, 0.4])
LOW, HIGH = np.float32(np.log(np.float32(1e-10))), np.float32(np.log(np.float32(0.999999)))
P_LOW, P_HIGH = np.float32(np.exp(LOW)), np.float32(0.999999)


def make_history(features: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    times = np.sort(rng.uniform(0, 2 * 86400, (features, STEPS)), axis=1).round(1)
    phases = rng.exponential([3 * 3600, 3600], (features, 40, 2)).reshape(features, -1)
    changes = np.cumsum(phases, axis=1)
    present = np.array([np.searchsorted(row, t) % 2 == 0 for row, t in zip(changes, times)])
    detected = np.where(present, rng.random(times.shape) > P_MISS, rng.random(times.shape) < P_FALSE)
    states = np.where(detected, 1, 0).astype(np.int8)
    return tj.History.from_events(times, states, origin=0), (times, detected)


def fixed_model():
    return tj.models.perpetua(tj.models.exponential_prior(*PERSISTENCE),
                              tj.models.exponential_prior(*EMERGENCE), P_M=P_MISS, P_F=P_FALSE,
                              num_steps=NUM_STEPS)


def subset(history, rows):
    return tj.History.from_events(history.times[rows], history.states[rows], origin=0)


# -- numpy: the same recursion --------------------------------------------------------------------


def _log_s(elapsed, rate):
    return np.clip(-rate * elapsed, LOW, HIGH)


def _fresh(features, components, start):
    zeros = np.zeros((features, components), np.float32)
    return {"start": start.astype(np.float32), "latest": start.astype(np.float32),
            "loglik": np.zeros(features, np.float32), "lower": zeros, "evidence": zeros.copy(),
            "fresh": np.ones(features, bool)}


def _observe_filter(f, rate, detected, time, p_miss, p_false):
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        log_now = _log_s(time[:, None] - f["start"][:, None], rate)
        log_before = _log_s(f["latest"][:, None] - f["start"][:, None], rate)
        ratio = np.exp(log_now - log_before)
        same = np.all(np.abs(ratio - 1) <= np.float32(1e-8) + np.float32(1e-5), axis=1)
        diff = np.nan_to_num(log_before + np.log1p(-ratio), nan=LOW, neginf=LOW, posinf=HIGH)
        vanished = np.where(same[:, None], LOW, diff)
        log_gone = np.log(np.where(detected, p_false, 1 - p_false))[:, None]
        cont = np.logaddexp(f["lower"], f["loglik"][:, None] + vanished) + log_gone
        first = log_gone + np.log1p(-np.clip(np.exp(log_now), P_LOW, P_HIGH))
        lower = np.where(f["fresh"][:, None], first, cont)
        loglik = f["loglik"] + np.log(np.where(detected, 1 - p_miss, p_miss))
        evidence = np.logaddexp(lower, loglik[:, None] + log_now)
    keep = np.isfinite(f["start"])
    out = {"start": f["start"], "latest": np.where(keep, time, f["latest"]),
           "loglik": np.where(keep, loglik, f["loglik"]),
           "lower": np.where(keep[:, None], lower, f["lower"]),
           "evidence": np.where(keep[:, None], evidence, f["evidence"]),
           "fresh": f["fresh"] & ~keep}
    return out


def _log_tau(f, pi):
    with np.errstate(divide="ignore"):
        joint = f["evidence"] + np.log(pi)
    return joint - np.logaddexp.reduce(joint, axis=1, keepdims=True)


def _beliefs(f, rate, times, emergence):
    """[F, K, ...] at times [F, ...]."""
    extra = (None,) * (times.ndim - 1)
    with np.errstate(invalid="ignore", over="ignore"):
        log_s = _log_s(times[:, None] - f["start"][(slice(None), None) + extra],
                       rate[(slice(None), slice(None)) + extra])
        p = np.clip(np.exp((f["loglik"][:, None] - f["evidence"])[(slice(None), slice(None))
                                                                   + extra] + log_s),
                    P_LOW, P_HIGH)
    if not emergence:
        return p
    inactive = np.isinf(f["latest"])[(slice(None), None) + extra]
    return np.where(inactive, 0.0, np.nan_to_num(1 - p, nan=P_LOW)).astype(np.float32)


def _refine(points, num_steps):
    fraction = np.arange(num_steps, dtype=np.float32) / np.float32(num_steps)
    between = points[..., :-1, None] * (1 - fraction) + points[..., 1:, None] * fraction
    return np.concatenate([between.reshape(points.shape[:-1] + (-1,)), points[..., -1:]], axis=-1)


def _simulate(s, times):
    """Best-pair beliefs [F, B] at the last of the sub-steps times [F, B, S]."""
    kp = s["pf_rate"].shape[1]
    pairs = kp * s["ef_rate"].shape[1]
    e_of, p_of = np.arange(pairs) // kp, np.arange(pairs) % kp
    e_rate, p_rate = s["ef_rate"][:, None, e_of], s["pf_rate"][:, None, p_of]
    e0 = 1 - np.clip(np.exp(_log_s(0.0, e_rate)), P_LOW, P_HIGH)
    p0 = np.clip(np.exp(_log_s(0.0, p_rate)), P_LOW, P_HIGH)
    shape = times.shape[:2] + (pairs,)
    mode = np.broadcast_to(s["mode"][:, None, None], shape).copy()
    e_since, p_since = np.full(shape, np.nan, np.float32), np.full(shape, np.nan, np.float32)
    for step in range(times.shape[2]):
        now = times[..., step]
        e_data = np.moveaxis(_beliefs(s["ef"], s["ef_rate"], now, True)[:, e_of], 1, -1)
        p_data = np.moveaxis(_beliefs(s["pf"], s["pf_rate"], now, False)[:, p_of], 1, -1)
        with np.errstate(invalid="ignore"):
            e_fresh = 1 - np.clip(np.exp(_log_s(now[..., None] - e_since, e_rate)), P_LOW, P_HIGH)
            p_fresh = np.clip(np.exp(_log_s(now[..., None] - p_since, p_rate)), P_LOW, P_HIGH)
        e = np.where(np.isnan(e_since), e_data, e_fresh)
        p = np.where(np.isnan(p_since), p_data, p_fresh)
        gone = (mode == 1) & (p <= s["low"])
        e, e_since, mode = np.where(gone, e0, e), np.where(gone, now[..., None], e_since), \
            np.where(gone, 0, mode)
        back = (mode == 0) & (e >= s["high"])
        p, p_since, mode = np.where(back, p0, p), np.where(back, now[..., None], p_since), \
            np.where(back, 1, mode)
    belief = np.where(mode == 1, p, e)
    tau_e = np.exp(_log_tau(s["ef"], s["ef_pi"]))
    tau_p = np.exp(_log_tau(s["pf"], s["pf_pi"]))
    weights = (tau_e[:, :, None] + tau_p[:, None, :]).reshape(len(tau_e), -1)
    return np.take_along_axis(belief, np.argmax(weights, axis=1)[:, None, None], axis=2)[..., 0]


def numpy_perpetua(times, detected, query):
    """Beliefs [F] at `query` after filtering every feature's observations from its first."""
    features = len(times)
    s = {"pf_rate": np.tile(np.float32(PERSISTENCE[0]), (features, 1)),
         "ef_rate": np.tile(np.float32(EMERGENCE[0]), (features, 1)),
         "low": np.float32(0.05), "high": np.float32(0.95), "eps": np.float32(0.1),
         "mode": np.ones(features, int), "latest": times[:, 0].astype(np.float32)}
    pf_pi0 = np.tile(np.float32(PERSISTENCE[1]), (features, 1))
    ef_pi0 = np.tile(np.float32(EMERGENCE[1]), (features, 1))
    s.update(pf=_fresh(features, 2, s["latest"]), ef=_fresh(features, 2, np.full(features, np.inf)),
             pf_pi=pf_pi0, ef_pi=ef_pi0)
    pm, pfa = np.float32(P_MISS), np.float32(P_FALSE)
    for step in range(times.shape[1]):
        t, y = times[:, step].astype(np.float32), detected[:, step]
        checkpoints = _refine(np.stack([s["latest"], t], axis=1), NUM_STEPS)
        paths = _refine(np.stack([np.broadcast_to(s["latest"][:, None], checkpoints.shape),
                                  checkpoints], axis=-1), NUM_STEPS)
        predictions = _simulate(s, paths)
        for k in range(NUM_STEPS + 1):
            at, prediction = checkpoints[:, k], predictions[:, k]
            gone = (s["mode"] == 1) & (prediction <= s["low"])
            pi = np.exp(_log_tau(s["ef"], s["ef_pi"])) * (1 - s["eps"]) + ef_pi0 * s["eps"]
            fresh = _fresh(features, 2, at)
            s["ef"] = {key: np.where(gone.reshape((-1,) + (1,) * (v.ndim - 1)), fresh[key], v)
                       for key, v in s["ef"].items()}
            s["ef_pi"] = np.where(gone[:, None], pi, s["ef_pi"])
            s["mode"] = np.where(gone, 0, s["mode"])
            back = (s["mode"] == 0) & (prediction >= s["high"])
            pi = np.exp(_log_tau(s["pf"], s["pf_pi"])) * (1 - s["eps"]) + pf_pi0 * s["eps"]
            s["pf"] = {key: np.where(back.reshape((-1,) + (1,) * (v.ndim - 1)), fresh[key], v)
                       for key, v in s["pf"].items()}
            s["pf_pi"] = np.where(back[:, None], pi, s["pf_pi"])
            s["mode"] = np.where(back, 1, s["mode"])
        s["pf"] = _observe_filter(s["pf"], s["pf_rate"], y, t, pm, pfa)
        s["ef"] = _observe_filter(s["ef"], s["ef_rate"], y, t, 1 - pfa, 1 - pm)
        s["latest"] = t
    query = np.maximum(np.float32(query), s["latest"])
    outer = _refine(np.stack([s["latest"], query], axis=1)[:, None, :], NUM_STEPS)
    inner = _refine(np.concatenate([s["latest"][:, None, None], outer], axis=-1), NUM_STEPS)
    return _simulate(s, inner)[:, 0]


# -- the benchmark --------------------------------------------------------------------------------


def run(sizes, repeats) -> list[Row]:
    rows = []
    model = fixed_model()
    for features in sizes:
        history, (times, detected) = make_history(features)
        query = float(times.max() + 600)
        loop_rows = list(range(min(features, LOOP_FEATURES)))
        scale = features / len(loop_rows)
        numpy_rows = min(features, NUMPY_FEATURES)
        singles = [subset(history, [row]) for row in loop_rows]

        def learned():
            fitted = tj.models.fit_perpetua(history, "exponential", 2, P_M=P_MISS, P_F=P_FALSE,
                                            num_steps=NUM_STEPS)
            return fitted.predict(tj.fit(fitted, history), query)

        def learned_loop():
            for single in singles:
                fitted = tj.models.fit_perpetua(single, "exponential", 2, P_M=P_MISS,
                                                P_F=P_FALSE, num_steps=NUM_STEPS)
                jax.block_until_ready(fitted.predict(tj.fit(fitted, single), query))

        def filter_loop():
            for single in singles:
                jax.block_until_ready(model.predict(tj.fit(model, single), query))

        def observation_loop():
            for single in singles:
                state = model.init(1)
                for step in range(single.num_steps):
                    state = model.update(state, single.step(step))
                jax.block_until_ready(model.predict(state, query))

        calls = {"fit priors+filter": learned,
                 "filter": lambda: model.predict(tj.fit(model, history), query),
                 "loop fit priors+filter": learned_loop, "loop filter": filter_loop,
                 "loop filter per observation": observation_loop,
                 "numpy": lambda: numpy_perpetua(times[:numpy_rows], detected[:numpy_rows],
                                                 query)}
        first = {}
        for name in calls:
            start = time.perf_counter()
            result = jax.block_until_ready(calls[name]())
            first[name] = time.perf_counter() - start
            if name == "filter":
                batched = np.asarray(result)
            if name == "numpy":
                close = np.abs(batched[:numpy_rows] - result) <= 1e-3
                assert close.mean() >= 0.99, f"numpy agrees on {close.mean():.1%} of features"
        seconds = time_interleaved(calls, repeats)
        notes = {"steps": STEPS, "num_steps": NUM_STEPS, "padded_features": bucket(features),
                 "loop_features": len(loop_rows), "numpy_features": numpy_rows,
                 "device": str(jax.devices()[0]), "repeats": repeats}
        numpy_runs = [s * features / numpy_rows for s in seconds["numpy"]]
        for case in ("fit priors+filter", "filter"):
            loop = "loop fit priors+filter" if case != "filter" else "loop filter"
            loop_s = median(seconds[loop]) * scale
            case_notes = {**notes, "loop_s (scaled)": loop_s,
                          "x loop": loop_s / median(seconds[case])}
            if case == "filter":
                per_observation = median(seconds["loop filter per observation"]) * scale
                case_notes.update({"loop per observation_s (scaled)": per_observation,
                                   "x loop per observation": per_observation
                                   / median(seconds[case])})
            rows.append(Row("perpetua", case, features, STEPS, first[case], median(seconds[case]),
                            median(numpy_runs) if case == "filter" else None, seconds[case],
                            numpy_runs if case == "filter" else [], case_notes))
        for case in ("loop fit priors+filter", "loop filter", "loop filter per observation"):
            runs = [s * scale for s in seconds[case]]
            rows.append(Row("perpetua", case, features, STEPS, first[case], median(runs), None,
                            runs, [], {**notes, "scaled from": len(loop_rows)}))
        del history, calls
    return rows
