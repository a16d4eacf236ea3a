"""The persistence filter against the original Python implementation and a float64 recursion."""
import sys

import jax
import numpy as np
import pytest

import tempjax as tj
from tempjax import _native
from tempjax._special import log_e1
from tempjax._time import bucket
from tempjax.models import base

# The module (tj.models.persistence is its model factory).
persistence_module = sys.modules["tempjax.models.persistence"]

special = pytest.importorskip("scipy.special")


def float64_filter(times, detected, lambda_l, lambda_u, p_m, p_f, start, query):
    """Rosen's recursion in float64 with scipy's E1 (linear space: where nothing underflows)."""
    def survival(t):
        t = max(t - start, 0.0)
        if t == 0:
            return 1.0
        difference = special.exp1(lambda_l * t) - special.exp1(lambda_u * t)
        return difference / np.log(lambda_u / lambda_l)

    likelihood, lower, previous = 1.0, 0.0, 1.0
    for t, hit in zip(times, detected):
        now = survival(t)
        lower = (p_f if hit else 1 - p_f) * (lower + likelihood * (previous - now))
        likelihood *= (1 - p_m) if hit else p_m
        previous = now
    return likelihood * survival(query) / (lower + likelihood * previous)


@pytest.fixture
def persistence_reference(reference):
    path = reference / "persistence_filter.npz"
    if not path.exists():
        pytest.skip(f"{path} is missing")
    with np.load(path) as data:
        return {key: data[key] for key in data.files}


def test_matches_the_original_implementation(persistence_reference):
    ref = persistence_reference
    num_series = len(ref["times"])
    model = tj.models.persistence(ref["lambda_l"], ref["lambda_u"], ref["P_M"], ref["P_F"])
    history = tj.History.from_events(ref["times"], np.where(ref["detections"], 1, 0))
    diagonal = np.arange(num_series)

    state = model.init(num_series, initialization_time=ref["initialization_time"])
    after_each = []
    for step in range(history.num_steps):
        state = model.update(state, history.step(step))
        scores = np.asarray(model.predict(state, ref["times"][:, step]))
        after_each.append(scores[diagonal, diagonal])
    np.testing.assert_allclose(np.stack(after_each, axis=1), ref["posterior_at_observation"],
                               atol=1e-4)

    batch = model.update(model.init(num_series, initialization_time=ref["initialization_time"]),
                         history)
    num_queries = ref["pred_times"].shape[1]
    for final in (state, batch):
        predicted = np.asarray(model.predict(final, ref["pred_times"].ravel()))
        predicted = predicted.reshape(num_series, num_series, num_queries)[diagonal, diagonal]
        np.testing.assert_allclose(predicted, ref["pred"], atol=1e-4)
    np.testing.assert_array_equal(np.asarray(model.predict(state, 1000.0)),
                                  np.asarray(model.predict(batch, 1000.0)))


def test_log_e1_is_accurate_and_never_underflows():
    x = np.geomspace(1e-9, 80.0, 4000)
    np.testing.assert_allclose(np.asarray(log_e1(x)), np.log(special.exp1(x)), atol=2e-6,
                               rtol=2e-7)
    huge = np.array([1e3, 1e6, 1e9], np.float32)
    # log E1(x) = -x - log x - 1/x + O(1/x^2), far below what E1 itself could represent.
    np.testing.assert_allclose(np.asarray(log_e1(huge)), -huge - np.log(huge) - 1 / huge, rtol=1e-6)


def test_survives_where_the_prior_underflows():
    """After 2e6 s at lambda_l = 1e-4 the prior S(t) ~ e^-200 is far below float32 (E1 itself
    underflows); the log-space filter still gives the posterior of a float64 log-space recursion."""
    times = np.arange(0.0, 2e6, 2000.0)
    detected = np.ones(len(times), bool)
    detected[3::7] = False
    model = tj.models.persistence(1e-4, 1e-3, 0.1, 0.05)
    history = tj.History.from_events(times[None], np.where(detected, 1, -1)[None])
    query = times[-1] + np.array([0.0, 50.0, 5000.0])
    posterior = np.asarray(model.predict(tj.fit(model, history), query))[0]
    expected = [np.exp(_log_posterior_float64(times, detected, 1e-4, 1e-3, 0.1, 0.05, q))
                for q in query]
    np.testing.assert_allclose(posterior, expected, atol=1e-4)
    assert posterior[0] > 0.9  # detected nearly every time: it is still there
    assert posterior[2] < posterior[1] < posterior[0]


def test_dense_observations_keep_float32_accuracy():
    """Half-second detections for 2.8 hours: the vanishing probability of each short interval is
    integrated, not taken as a difference of two float32 log S (which is off by 1.4e-3 here)."""
    rng = np.random.default_rng(4)
    times = np.arange(20000) * 0.5
    lambda_l, lambda_u, p_m, p_f = 1 / 36000, 1 / 60, 0.1, 0.1
    present = np.ones((4, len(times)), bool)
    present[1, -10:] = present[3, -60:] = False  # feature 1 gone for 5 s: posterior ~0.24
    detected = np.where(present, rng.random(present.shape) > p_m, rng.random(present.shape) < p_f)
    model = tj.models.persistence(lambda_l, lambda_u, p_m, p_f)
    history = tj.History.from_events(np.broadcast_to(times, present.shape), detected.astype(int))
    query = times[-1] + 1.0
    actual = np.asarray(model.predict(tj.fit(model, history), query))
    expected = [np.exp(_log_posterior_float64(times, row, lambda_l, lambda_u, p_m, p_f, query))
                for row in detected]
    np.testing.assert_allclose(actual, expected, atol=1e-5)


def _log_e1_float64(x):
    """log E1(x): scipy's E1 below 600 (where it is representable), else its asymptotic series."""
    return np.log(special.exp1(x)) if x < 600 else -x - np.log(x) + np.log1p(-1 / x + 2 / x / x)


def _log_posterior_float64(times, detected, lambda_l, lambda_u, p_m, p_f, query):
    """The same recursion in float64, in log space."""
    def log_s(t):
        if t <= 0:
            return 0.0
        log_low, log_high = _log_e1_float64(lambda_l * t), _log_e1_float64(lambda_u * t)
        return log_low + np.log1p(-np.exp(log_high - log_low)) - np.log(np.log(lambda_u / lambda_l))

    start = times[0]
    log_likelihood, log_lower, previous = 0.0, -np.inf, 0.0
    for t, hit in zip(times, detected):
        now = log_s(t - start)
        gap = previous + np.log1p(-np.exp(now - previous)) if now < previous else -np.inf
        log_lower = np.log(p_f if hit else 1 - p_f) + np.logaddexp(log_lower, log_likelihood + gap)
        log_likelihood += np.log(1 - p_m if hit else p_m)
        previous = now
    log_evidence = np.logaddexp(log_lower, log_likelihood + previous)
    return log_likelihood + log_s(query - start) - log_evidence


def test_agrees_with_float64_on_random_series():
    rng = np.random.default_rng(3)
    num_series, num_steps = 12, 30
    times = np.sort(rng.uniform(0, 5e4, (num_series, num_steps)), axis=1)
    states = rng.choice([-1, 0, 1], (num_series, num_steps), p=[0.2, 0.3, 0.5])
    lambda_l = rng.uniform(1e-6, 1e-5, num_series)
    lambda_u = lambda_l * rng.uniform(10, 1000, num_series)
    p_m, p_f = rng.uniform(0.05, 0.4, num_series), rng.uniform(0.01, 0.2, num_series)
    model = tj.models.persistence(lambda_l, lambda_u, p_m, p_f)
    history = tj.History.from_events(times, states)
    query = times.max() + 3600.0
    actual = np.asarray(model.predict(tj.fit(model, history), query))
    expected = [float64_filter(times[i], states[i] == 1, lambda_l[i], lambda_u[i], p_m[i], p_f[i],
                               times[i, 0], query) for i in range(num_series)]
    np.testing.assert_allclose(actual, expected, atol=1e-4)


def test_unmatched_and_mismatched_are_both_misses():
    times = np.array([[0.0, 100.0, 200.0]] * 2)
    model = tj.models.persistence(1e-6, 1e-3, 0.2, 0.05)
    scores = model.predict(tj.fit(model, tj.History.from_events(times, [[1, 0, -1], [1, -1, 0]])),
                           300.0)
    assert scores[0] == scores[1]


def test_initialization_time_sets_the_prior():
    model = tj.models.persistence(1e-6, 1e-3, 0.2, 0.05)
    start = 1.7e9 + np.array([0.0, 5000.0])
    state = model.init(2, initialization_time=start)
    query = 1.7e9 + 1e4
    expected = [float64_filter([], [], 1e-6, 1e-3, 0.2, 0.05, s, query) for s in start]
    np.testing.assert_allclose(np.asarray(model.predict(state, query)), expected, atol=1e-5)
    # Observations before the initialization time are out of order.
    with pytest.raises(ValueError, match="before the state's latest"):
        model.update(state, tj.History.from_events([[1.7e9 + 100.0], [1.7e9 + 100.0]], [[1], [1]]))


def test_out_of_order_observations_raise():
    model = tj.models.persistence(1e-6, 1e-3, 0.2, 0.05)
    with pytest.raises(ValueError, match=r"times\[0, 2\] = 50.0 is earlier than 100.0"):
        tj.fit(model, tj.History.from_events([[0.0, 100.0, 50.0]], [[1, 1, 1]]))
    maps = tj.History.from_maps([[0.0, 10.0], [5.0, 1.0]], [[1, 1], [1, 0]], [0, 1])
    with pytest.raises(ValueError, match=r"visit_times\[1, 1\]"):
        tj.fit(model, maps)
    state = tj.fit(model, tj.History.from_events([[0.0, 100.0]], [[1, 1]]))
    with pytest.raises(ValueError, match="latest observation or initialization time 100.0"):
        model.update(state, tj.History.from_events([[99.0]], [[1]]))
    # Masked steps and equal times are fine.
    tj.fit(model, tj.History.from_events([[0.0, 500.0, 100.0, 100.0]], [[1, 1, 0, 1]],
                                         mask=[[1, 0, 1, 1]]))
    model.update(state, tj.History.from_events([[100.0]], [[0]]))


def test_bad_init_options_raise():
    model = tj.models.persistence([1e-6, 2e-6], 1e-3, 0.2, 0.05)
    with pytest.raises(ValueError, match="num_features"):
        model.init(3)
    with pytest.raises(ValueError, match="initialization_time"):
        model.init(2, initialization_time=[0.0, 1.0, 2.0])
    with pytest.raises(ValueError, match=r"initialization_time\[1\] = nan"):
        model.init(2, initialization_time=[0.0, np.nan])
    with pytest.raises(TypeError, match="takes no options"):
        tj.models.sum().init(2, initialization_time=0.0)


@pytest.mark.parametrize("params, message", [
    ({"P_M": 1.5}, r"P_M = 1.5 must be in \[0, 1\]"),
    ({"P_F": [0.1, -0.2]}, r"P_F\[1\] = -0.2 must be in \[0, 1\]"),
    ({"lambda_l": 1e-3, "lambda_u": 1e-3}, "lambda_l = 0.001 must be < lambda_u = 0.001"),
    ({"lambda_l": [1e-6, 2e-3], "lambda_u": 1e-3}, r"lambda_l\[1\] = 0.002 must be < lambda_u"),
    ({"lambda_l": 0.0}, "lambda_l = 0.0 must be finite and > 0"),
    ({"lambda_u": -1.0}, "lambda_u = -1.0 must be finite and > 0"),
])
def test_bad_parameters_name_the_value(params, message):
    with pytest.raises(ValueError, match=message):
        tj.models.persistence(**{"lambda_l": 1e-7, "lambda_u": 1e-4, "P_M": 0.2, "P_F": 0.05,
                                 **params})


def _posterior_and_float64(lambda_l, lambda_u, seed=1):
    rng = np.random.default_rng(seed)
    times = np.sort(rng.uniform(0, 1e6, 60))
    times -= times[0]
    detected = rng.random(60) > 0.3
    model = tj.models.persistence(lambda_l, lambda_u, 0.1, 0.05)
    history = tj.History.from_events(times[None], np.where(detected, 1, -1)[None])
    query = times[-1] + np.array([0.0, 100.0, 1e4])
    actual = np.asarray(model.predict(tj.fit(model, history), query))[0]
    expected = [np.exp(_log_posterior_float64(times, detected, lambda_l, lambda_u, 0.1, 0.05, q))
                for q in query]
    return actual, np.array(expected)


@pytest.mark.parametrize("lambda_l", [1e-30, 1e-40, 1e-50, 1e-300])
def test_rates_below_float32_keep_their_logarithm(lambda_l):
    """lambda_l = 1e-50 is 0 in float32; its logarithm, taken on the host, keeps the prior (the
    posterior was constant, off by 1e-4, when the device took log(0))."""
    actual, expected = _posterior_and_float64(lambda_l, 1e-3)
    np.testing.assert_allclose(actual, expected, atol=1e-6)
    assert actual[2] < actual[0]  # the prior still decays (it was constant)


@pytest.mark.parametrize("lambda_u", [1e3, 1e30, 1e39, 1e300])
def test_rates_beyond_float32_act_as_their_limit(lambda_u):
    actual, expected = _posterior_and_float64(1e-7, lambda_u)
    np.testing.assert_allclose(actual, expected, atol=1e-6)


@pytest.mark.parametrize("params, message", [
    ({"lambda_l": 1e-6, "lambda_u": 1.001e-6}, r"lambda_u = 1.001e-06 must be at least 1.01 x "
                                                r"lambda_l = 1e-06"),
    ({"lambda_l": [1e-7, 1e-6], "lambda_u": [1e-3, 1.005e-6]}, r"lambda_u\[1\] = 1.005e-06"),
    ({"lambda_l": 1e-50, "lambda_u": 1e-31}, r"lambda_u = 1e-31 must be >= 1e-30"),
    ({"lambda_l": 1e-50, "lambda_u": [1e-3, 1e-35]}, r"lambda_u\[1\] = 1e-35 must be >= 1e-30"),
])
def test_rates_float32_cannot_resolve_raise(params, message):
    with pytest.raises(ValueError, match=message):
        tj.models.persistence(**params, P_M=0.2, P_F=0.05)


def test_supported_range_edges_match_float64():
    for lambda_l, lambda_u in [(1e-6, 1.01e-6), (1e-50, 1e-30)]:
        actual, expected = _posterior_and_float64(lambda_l, lambda_u)
        np.testing.assert_allclose(actual, expected, atol=5e-5)


def _random_history(layout, rng, num_features=70, num_steps=40):
    """Random histories (masked steps, sparse and dense features, per-feature parameters)."""
    scale = np.where(np.arange(num_features) % 3 == 0, 6e4, 3e6)[:, None]
    if layout == "events":
        times = 1.7e9 + np.sort(rng.uniform(0, 1, (num_features, num_steps)), axis=1) * scale
        mask = rng.random(times.shape) < 0.8
        states = rng.choice([-1, 0, 1], times.shape, p=[0.2, 0.3, 0.5])
        return lambda steps: tj.History.from_events(times[:, steps], states[:, steps],
                                                    mask[:, steps], origin=1_700_000_000)
    maps = 5
    visits = 1.7e9 + np.sort(rng.uniform(0, 1, (maps, num_steps)), axis=1) * scale[:maps]
    visit_mask = rng.random(visits.shape) < 0.8
    feature_map = rng.integers(0, maps, num_features)
    states = rng.choice([-1, 0, 1], (num_features, num_steps), p=[0.2, 0.3, 0.5])
    return lambda steps: tj.History.from_maps(visits[:, steps], states[:, steps], feature_map,
                                              visit_mask[:, steps], origin=1_700_000_000)


def _random_model(rng, num_features):
    lambda_l = 10.0 ** rng.uniform(-8, -4, num_features)
    return tj.models.persistence(lambda_l, lambda_l * 10.0 ** rng.uniform(0.1, 4, num_features),
                                 rng.uniform(0.05, 0.4, num_features),
                                 rng.uniform(0.01, 0.2, num_features))


@pytest.mark.skipif(not _native.available(), reason="the C++ kernels are not loaded")
@pytest.mark.parametrize("layout", ["events", "maps"])
@pytest.mark.parametrize("initialized", [False, True])
def test_the_cpp_update_equals_the_scan(layout, initialized):
    rng = np.random.default_rng(11)
    history = _random_history(layout, rng)(slice(None))
    features = history.num_features
    model = _random_model(rng, features)
    start = (1.7e9 - rng.uniform(0, 1e5, features)) if initialized else None
    state = model.init(features, initialization_time=start)
    reference = history.origin if state.reference is None else state.reference
    obs = base.device_observations(history, bucket(features), reference)
    native = jax.jit(persistence_module._update_native)(state.stats, obs)
    scan = jax.jit(persistence_module._update_scan)(state.stats, obs)
    for name in ("start", "latest"):
        np.testing.assert_array_equal(np.asarray(getattr(native, name)),
                                      np.asarray(getattr(scan, name)), err_msg=name)
    for name in ("log_survival", "log_ratio"):
        np.testing.assert_allclose(np.asarray(getattr(native, name)),
                                   np.asarray(getattr(scan, name)), rtol=1e-5, atol=1e-5,
                                   err_msg=name)
    offsets = jax.numpy.asarray([0.0, 3e6, 1e7], jax.numpy.float32) + float(
        np.nanmax(np.asarray(scan.latest)))
    np.testing.assert_allclose(np.asarray(persistence_module._predict(native, offsets)),
                               np.asarray(persistence_module._predict(scan, offsets)), atol=1e-5)


@pytest.mark.parametrize("layout", ["events", "maps"])
def test_updates_in_pieces_equal_the_batch(layout):
    rng = np.random.default_rng(12)
    pieces = _random_history(layout, rng)
    model = _random_model(rng, 70)
    batch = tj.fit(model, pieces(slice(None)))
    state = model.init(70)
    for steps in (slice(0, 13), slice(13, 14), slice(14, 40)):
        state = model.update(state, pieces(steps))
    query = 1.7e9 + 4e6
    np.testing.assert_allclose(np.asarray(model.predict(state, query)),
                               np.asarray(model.predict(batch, query)), atol=1e-5)
