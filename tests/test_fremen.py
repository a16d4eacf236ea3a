"""FreMEn: parity with the original C++ on every reference case (both layouts, epoch clocks),
exact phases, incremental use, inspection, order errors and the memory-lean fit + predict."""
import importlib

import jax
import numpy as np
import pytest

import tempjax as tj
from helpers import compiled_functions

fremen_module = importlib.import_module("tempjax.models.fremen")

EPOCH = 1_700_000_000
# (reference case, layout): shared-time cases run in both layouts, per-series times in events.
CASES = [("fremen_shared_times", "maps"), ("fremen_shared_times", "events"),
         ("fremen_shared_times_day", "maps"), ("fremen_shared_times_day", "events"),
         ("fremen_per_feature_times", "events"),
         ("fremen_greg_door", "maps"), ("fremen_greg_door", "events")]


def oracle(times, states, mask, periods, order, pred_times, clip=(0.01, 0.99)):
    """FreMEn in float64 numpy (times relative to any origin; phases reduced exactly)."""
    x = (states == 1) & mask
    n = np.maximum(mask.sum(1), 1)
    mean = x.sum(1) / n
    phasors = np.exp(2j * np.pi * np.fmod(times[..., None], periods) / periods) * mask[..., None]
    c = np.einsum("ft,ftk->fk", x - mean[:, None], phasors) / n[:, None]
    kept = np.argsort(-np.abs(c), axis=1, kind="stable")[:, :order]
    coefficients = np.take_along_axis(c, kept, axis=1)
    angle = 2 * np.pi * np.fmod(pred_times[:, None], periods[kept][:, None, :]) / periods[kept][
        :, None, :]
    waves = np.real(coefficients[:, None, :] * np.exp(-1j * angle))
    scores = mean[:, None] + 2 * waves.sum(-1)
    return scores if clip is None else np.clip(scores, *clip)


def load(reference, name):
    with np.load(reference / f"{name}.npz") as case:
        return {key: case[key] for key in case.files}


def reference_history(case, layout, shift=0):
    times = case["obs_times"].astype(np.int64) + shift
    states = case["states"].astype(np.int8)
    if layout == "maps":
        return tj.History.from_maps(times[None], states, np.zeros(len(states), np.int64))
    return tj.History.from_events(np.broadcast_to(times, states.shape), states)


def reference_predictions(model, state, case, shift=0):
    """Predictions at the case's times: [N, M] for shared or per-series prediction times."""
    pred_times = case["pred_times"].astype(np.int64) + shift
    if pred_times.ndim == 1:
        return np.asarray(model.predict(state, pred_times))
    every = np.asarray(model.predict(state, pred_times.ravel()))
    rows = np.arange(len(pred_times))
    return every.reshape(len(rows), len(rows), -1)[rows, rows]


def within(actual, expected, tolerance):
    return np.mean(np.abs(actual - expected) <= tolerance)


@pytest.fixture(scope="module")
def fitted_cases():
    """{(case, layout, shift): (case arrays, state)}, fitted once for all orders (the statistics do
    not depend on the order)."""
    return {}


def fitted(reference, fitted_cases, name, layout, shift):
    key = (name, layout, shift)
    if key not in fitted_cases:
        case = load(reference, name)
        model = tj.models.fremen(order=int(case["orders"].max()),
                                 max_period=int(case["max_period"]))
        fitted_cases[key] = case, tj.fit(model, reference_history(case, layout, shift))
    return fitted_cases[key]


@pytest.mark.parametrize("shift", [0, EPOCH], ids=["own clock", "epoch"])
@pytest.mark.parametrize("name,layout", CASES, ids=[f"{n}-{l}" for n, l in CASES])
def test_parity_with_the_original(reference, fitted_cases, name, layout, shift):
    case, state = fitted(reference, fitted_cases, name, layout, shift)
    for order in case["orders"]:
        model = tj.models.fremen(order=int(order), max_period=int(case["max_period"]))
        predicted = reference_predictions(model, state, case, shift)
        assert within(predicted, case[f"pred_order{order}"], 1e-4) >= 0.999, order

        kept = tj.models.fremen_components(model, state)
        np.testing.assert_allclose(kept.mean, case[f"gain_order{order}"], atol=1e-6)
        periods = case[f"periods_order{order}"]
        assert kept.periods.shape == periods.shape
        same = kept.periods == periods
        if order:
            assert same.mean() >= 0.999
        np.testing.assert_allclose(kept.amplitudes[same], case[f"amplitudes_order{order}"][same],
                                   atol=1e-5)
        # Phases on the user's clock: the reference's phases, turned by the epoch shift.
        expected = case[f"phases_order{order}"] + 2 * np.pi * np.fmod(shift, periods) / periods
        difference = np.angle(np.exp(1j * (kept.phases - expected)))
        strong = same & (kept.amplitudes > 0.01)
        assert np.abs(difference[strong]).max(initial=0) < 1e-3


@pytest.mark.parametrize("name,layout", CASES[:2] + CASES[4:6], ids=["shared-maps", "shared-events",
                                                                     "per-feature", "door"])
def test_epoch_shift_changes_no_prediction(reference, fitted_cases, name, layout):
    case, plain = fitted(reference, fitted_cases, name, layout, 0)
    _, shifted = fitted(reference, fitted_cases, name, layout, EPOCH)
    model = tj.models.fremen(order=int(case["orders"].max()), max_period=int(case["max_period"]))
    np.testing.assert_allclose(reference_predictions(model, shifted, case, EPOCH),
                               reference_predictions(model, plain, case), atol=1e-5)
    assert shifted.reference == plain.reference + EPOCH


def test_any_split_of_updates_gives_the_batch_result(reference):
    """Visits built as separate histories on epoch clocks (each its own origin) fold into the batch
    fit: integer-second times are exact offsets, so the tolerance is the design's 1e-5."""
    case = load(reference, "fremen_shared_times")
    model = tj.models.fremen(order=5)
    batch = tj.fit(model, reference_history(case, "maps", EPOCH))
    times = case["obs_times"].astype(np.int64) + EPOCH
    states = case["states"].astype(np.int8)
    state = model.init(len(states))
    for start, stop in [(0, 1), (1, 40), (40, 41), (41, 120)]:
        part = tj.History.from_maps(times[None, start:stop], states[:, start:stop],
                                    np.zeros(len(states), np.int64))
        state = model.update(state, part)
    np.testing.assert_allclose(reference_predictions(model, state, case, EPOCH),
                               reference_predictions(model, batch, case, EPOCH), atol=1e-5)


def test_phases_of_large_offsets_are_exact():
    """Observations up to 190 days after the origin with 2-hour periods: float32 angles 2 pi t / P
    would be ~1e-3 rad off; exact reduction matches float64."""
    rng = np.random.default_rng(0)
    periods = fremen_module.default_periods(604800)
    times = np.sort(rng.integers(0, 190 * 86400, (16, 300)), axis=1) + EPOCH
    hours = (times % 86400) / 3600
    states = np.where(rng.random(times.shape) < 0.5 + 0.4 * np.sin(2 * np.pi * hours / 2), 1, -1)
    history = tj.History.from_events(times, states)
    model = tj.models.fremen(order=3)
    queries = times.max() + np.arange(0, 86400, 900)
    expected = oracle((times - history.origin).astype(np.float64), states,
                      np.ones(times.shape, bool), periods, 3,
                      (queries - history.origin).astype(np.float64))
    actual = np.asarray(model.predict(tj.fit(model, history), queries))
    np.testing.assert_allclose(actual, expected, atol=1e-4)


def test_explicit_periods_any_order_and_raw_estimate():
    rng = np.random.default_rng(1)
    periods = [86400 / 7, 86400.0, 86400 / 3, 43200.0, 86400 / 5]     # not sorted, not integers
    times = np.sort(rng.uniform(0, 20 * 86400, (12, 64)), axis=1).round(3)
    states = rng.integers(-1, 2, times.shape)
    mask = rng.random(times.shape) < 0.9
    history = tj.History.from_events(times, states, mask)
    queries = times.max() + np.linspace(0, 2 * 86400, 17)
    model = tj.models.fremen(order=2, periods=periods, clip=None)
    assert model.params["periods"] == tuple(sorted(periods, reverse=True))
    offsets = np.where(mask, times - history.origin, 0.0)
    expected = oracle(offsets, states, mask, np.sort(periods)[::-1], 2, queries - history.origin,
                      clip=None)
    actual = np.asarray(model.predict(tj.fit(model, history), queries))
    np.testing.assert_allclose(actual, expected, atol=1e-4)


def test_ties_go_to_the_longer_period_and_order_zero_is_the_mean():
    history = tj.History.from_events(np.arange(40.0).reshape(2, 20) * 3600,
                                     np.array([[1] * 20, [1, -1] * 10]))
    model = tj.models.fremen(order=2, periods=[7200.0, 86400.0, 14400.0])
    state = tj.fit(model, history)
    kept = tj.models.fremen_components(model, state)
    np.testing.assert_array_equal(kept.periods[0], [86400.0, 14400.0])   # constant: all |c| = 0
    np.testing.assert_array_equal(kept.amplitudes[0], [0.0, 0.0])
    assert kept.periods[1, 0] == 7200.0                                  # alternating every hour
    np.testing.assert_allclose(np.asarray(model.predict(state, [1e6, 2e6]))[0], 0.99)
    mean_only = tj.models.fremen(order=0, periods=[7200.0, 86400.0, 14400.0])
    np.testing.assert_allclose(np.asarray(mean_only.predict(state, [1e6, 2e6])),
                               [[0.99, 0.99], [0.5, 0.5]], atol=1e-7)
    np.testing.assert_allclose(np.asarray(model.predict(model.init(3), 5.0)), 0.5)


def test_spectrum_and_components_agree_with_the_formula():
    rng = np.random.default_rng(2)
    times = np.sort(rng.integers(0, 14 * 86400, (5, 200)), axis=1)
    states = rng.integers(-1, 2, times.shape)
    history = tj.History.from_events(times, states)
    model = tj.models.fremen(order=3)
    state = tj.fit(model, history)
    periods = fremen_module.default_periods(604800)
    spectrum = tj.models.fremen_spectrum(model, state)
    x = states == 1
    c = np.einsum("ft,ftk->fk", x - x.mean(1, keepdims=True),
                  np.exp(2j * np.pi * (times[..., None] % periods) / periods)) / times.shape[1]
    np.testing.assert_array_equal(spectrum.periods, np.broadcast_to(periods, c.shape))
    np.testing.assert_allclose(spectrum.amplitudes, np.abs(c), atol=2e-6)
    strong = np.abs(c) > 0.01
    np.testing.assert_allclose(np.angle(np.exp(1j * (spectrum.phases - np.angle(c))))[strong], 0,
                               atol=1e-4)
    kept = tj.models.fremen_components(model, state)
    top = np.argsort(-spectrum.amplitudes, axis=1, kind="stable")[:, :3]
    np.testing.assert_array_equal(kept.periods, periods[top])
    lean = tj.models.fremen_components(model, history)
    for field in ("mean", "periods", "amplitudes", "phases"):
        np.testing.assert_allclose(getattr(lean, field), getattr(kept, field), atol=1e-5)


@pytest.mark.parametrize("layout", ["maps", "events"])
def test_fit_predict_equals_fit_then_predict_and_compiles_once(layout):
    rng = np.random.default_rng(3)
    model = tj.models.fremen(order=2)

    def history(features):
        visit_times = np.sort(rng.integers(0, 21 * 86400, (7, 30)), axis=1) + EPOCH
        states = rng.integers(-1, 2, (features, 30))
        built = tj.History.from_maps(visit_times, states, rng.integers(0, 7, features))
        return built if layout == "maps" else tj.History.from_events(built.times, built.states)

    first, second = history(40), history(50)     # one bucket of features
    queries = EPOCH + 22 * 86400 + np.arange(5) * 3600.0
    np.testing.assert_allclose(np.asarray(tj.models.fremen_fit_predict(model, first, queries)),
                               np.asarray(model.predict(tj.fit(model, first), queries)), atol=1e-6)
    with compiled_functions() as compiled:
        scores = tj.models.fremen_fit_predict(model, second, queries)
    assert compiled == []
    assert scores.shape == (50, 5)
    assert tj.models.fremen_fit_predict(model, second, queries[0]).shape == (50,)


@pytest.mark.parametrize("layout", ["maps", "events"])
def test_fit_predict_of_order_zero_is_the_clipped_mean(layout):
    rng = np.random.default_rng(6)
    history = tj.History.from_maps(np.sort(rng.integers(0, 86400, (3, 20)), axis=1),
                                   rng.integers(-1, 2, (12, 20)), rng.integers(0, 3, 12))
    if layout == "events":
        history = tj.History.from_events(history.times, history.states)
    model = tj.models.fremen(order=0)
    scores = np.asarray(tj.models.fremen_fit_predict(model, history, [1e5, 2e5]))
    positives = ((history.states == 1) & history.mask).sum(axis=1)
    mean = np.clip(positives / history.mask.sum(axis=1), 0.01, 0.99)
    np.testing.assert_allclose(scores, np.stack([mean, mean], axis=1), atol=1e-6)
    assert tj.models.fremen_components(model, history).periods.shape == (12, 0)


@pytest.mark.parametrize("largest", [6, 2 ** 23])   # packed 32-bit sort; too wide for it
def test_tiles_order_features_stably_by_key(largest):
    rng = np.random.default_rng(4)
    key = rng.integers(0, 7, 1000).astype(np.int32) * (largest // 6)
    order = np.asarray(fremen_module._stable_order(jax.numpy.asarray(key), largest))
    np.testing.assert_array_equal(order, np.argsort(key, kind="stable"))


@pytest.mark.parametrize("steps", [1, 3])
def test_few_step_map_sums_equal_the_tiles(steps):
    """update's elementwise sums of a few steps (the repeat loop's one-step update) equal the
    tiles' products, with missed visits, invalid steps and features never matched."""
    rng = np.random.default_rng(6)
    features, maps = 300, 7
    engine = tj.models.fremen(order=2).kernel.engine
    group = rng.integers(0, maps, features).astype(np.int32)
    mask = rng.random((maps, steps)) < 0.7
    states = rng.choice(np.array([-1, 0, 1], np.int8), (features, steps))
    states = np.where(mask[group], states, 0).astype(np.int8)
    states[:20] = np.minimum(states[:20], 0)
    obs = fremen_module.Observations(
        jax.numpy.asarray(states), jax.numpy.asarray(rng.uniform(0, 1e6, (maps, steps)),
                                                     dtype=np.float32),
        jax.numpy.asarray(mask), jax.numpy.asarray(group))
    signal, balance = fremen_module._direct_sums(obs, engine.table)
    map_balance = fremen_module._map_balance(obs, engine.table)
    tiles = fremen_module._tile_spectra(obs, engine.table,
                                        lambda members, s, b: jax.numpy.moveaxis(s, -1, 1))
    np.testing.assert_allclose(np.asarray(signal), np.asarray(tiles), rtol=0, atol=1e-6)
    np.testing.assert_allclose(np.asarray(balance), np.asarray(map_balance)[group], rtol=0,
                               atol=1e-6)
    assert np.abs(np.asarray(signal)[:20]).max() == 0 and np.abs(np.asarray(signal)).max() > 0.5


@pytest.mark.parametrize("order", [1, 2, 3])     # streamed over the periods; lax.top_k
def test_strongest_components_equal_top_k_with_ties(order):
    amplitude = np.random.default_rng(5).integers(0, 4, (300, 84)).astype(np.float32)
    index = fremen_module._strongest(jax.numpy.asarray(amplitude.T), order)   # periods first
    np.testing.assert_array_equal(np.asarray(index).T, jax.lax.top_k(amplitude, order)[1])


def test_order_errors_match_the_formula():
    rng = np.random.default_rng(4)
    times = np.sort(rng.integers(0, 14 * 86400, (6, 150)), axis=1)
    hours = (times % 86400) / 3600
    states = np.where(rng.random(times.shape) < 0.5 + 0.3 * np.cos(2 * np.pi * hours / 24), 1, 0)
    history = tj.History.from_events(times, states)
    later = tj.History.from_events(times + 14 * 86400, states)
    periods = fremen_module.default_periods(604800)
    model = tj.models.fremen(order=4)
    for metric, evaluate_on in [("absolute", None), ("squared", later)]:
        result = tj.models.fremen_order_errors(model, history, evaluate_on, metric=metric)
        target = later if evaluate_on is not None else history
        assert result.errors.shape == (6, 5)
        for order in range(5):
            predicted = np.stack([oracle((times - history.origin).astype(np.float64), states,
                                         np.ones(times.shape, bool), periods, order,
                                         target.times[f] - history.origin)[f]
                                  for f in range(6)])
            deviation = (states == 1) - predicted
            expected = (deviation ** 2 if metric == "squared" else np.abs(deviation)).mean(1)
            np.testing.assert_allclose(result.errors[:, order], expected, atol=1e-5)


def test_best_order_follows_fremen():
    errors = np.array([[0.30, 0.20, 0.1995, 0.10], [0.2, 0.25, 0.21, 0.2], [np.nan] * 4])
    np.testing.assert_array_equal(fremen_module._best_order(errors), [3, 0, 0])


def test_door_mse_per_order_matches_fremen(data):
    """The data README: FreMEn (orders 0..5, 84 periods) on test weeks 1-4 has MSE 0.0839, 0.0755,
    0.0715, 0.0684, 0.0685, 0.0687."""
    folder = data / "greg_door"
    train = np.loadtxt(folder / "training_data.txt", dtype=np.int64)
    test = np.concatenate([np.loadtxt(folder / f"test_week_{week}.txt", dtype=np.int64)
                           for week in range(1, 5)])
    history = tj.History.from_events(train[None, :, 0], train[None, :, 1])
    weeks = tj.History.from_events(test[None, :, 0], test[None, :, 1])
    result = tj.models.fremen_order_errors(tj.models.fremen(order=5), history, weeks,
                                           metric="squared")
    np.testing.assert_array_equal(np.round(result.errors[0], 4),
                                  [0.0839, 0.0755, 0.0715, 0.0684, 0.0685, 0.0687])


def test_the_extras_take_a_fremen_model_by_type_not_by_name():
    history = tj.History.from_events(np.arange(10.0)[None] * 3600, np.ones((1, 10)))
    impostor = tj.models.sum()._replace(name="fremen", params=tj.models.fremen().params)
    state = tj.fit(impostor, history)
    for helper in (lambda: tj.models.fremen_components(impostor, state),
                   lambda: tj.models.fremen_spectrum(impostor, state),
                   lambda: tj.models.fremen_fit_predict(impostor, history, 0.0),
                   lambda: tj.models.fremen_order_errors(impostor, history)):
        with pytest.raises(TypeError, match="FreMEn model .* got 'fremen'"):
            helper()
    renamed = tj.models.fremen(order=1)._replace(name="my_fremen")
    assert isinstance(renamed.kernel, tj.models.FremenKernel)
    components = tj.models.fremen_components(renamed, tj.fit(renamed, history))
    assert components.periods.shape == (1, 1)
    with pytest.raises(TypeError, match="FreMEn model .* got 'int'"):
        tj.models.fremen_spectrum(3, state)


def test_bad_use_of_the_extras_raises():
    history = tj.History.from_events(np.arange(10.0)[None] * 3600, np.ones((1, 10)))
    with pytest.raises(TypeError, match="FreMEn"):
        tj.models.fremen_components(tj.models.sum(), history)
    model = tj.models.fremen()
    with pytest.raises(ValueError, match="metric"):
        tj.models.fremen_order_errors(model, history, metric="hinge")
    other = tj.History.from_events(np.zeros((2, 3)), np.ones((2, 3)))
    with pytest.raises(ValueError, match="num_features"):
        tj.models.fremen_order_errors(model, history, other)
    with pytest.raises(ValueError, match=r"periods\[1\] = 0.0"):
        tj.models.fremen(periods=[3600, 0])
    with pytest.raises(ValueError, match="order = 3 is more than the 2"):
        tj.models.fremen(order=3, periods=[3600, 7200])
    with pytest.raises(TypeError, match="clip"):
        tj.models.fremen(clip=0.5)


@pytest.mark.parametrize("period", [1e39, 2.0 ** 31 + 1, 0.5])
def test_periods_outside_the_supported_range_are_refused(period):
    # 1e39 s has no float32 constants (its 2 pi / P would be 0, its period inf: NaN predictions).
    with pytest.raises(ValueError, match=r"periods\[1\] = .* outside the supported range "
                                         r"\[1, 2\*\*31\] s"):
        tj.models.fremen(periods=[86400.0, period])


def _daily_history(features=8, days=14):
    rng = np.random.default_rng(5)
    times = np.sort(rng.integers(0, days * 86400, (features, 400)), axis=1) + EPOCH
    hours = (times % 86400) / 3600
    states = np.where(rng.random(times.shape) < 0.5 + 0.4 * np.cos(2 * np.pi * hours / 24), 1, -1)
    return tj.History.from_events(times, states), times, states


def test_predictions_far_from_the_reference_follow_the_day():
    """2**30 s (34 years) after the reference, float32 offsets are 128 s apart; their phases are
    reduced exactly, so the predictions over a day are those of the float64 formula at the
    rounded times, not noise."""
    history, times, states = _daily_history()
    model = tj.models.fremen(order=2)
    state = tj.fit(model, history)
    queries = state.reference + 2 ** 30 + np.arange(0, 86400, 1800)
    actual = np.asarray(model.predict(state, queries))
    rounded = (queries - state.reference).astype(np.float32).astype(np.float64)
    expected = oracle((times - state.reference).astype(np.float64), states,
                      np.ones(times.shape, bool), fremen_module.default_periods(604800), 2,
                      rounded)
    # The remainder of a product above 2**24 s rounds by up to 64 s: 5e-3 rad of a day.
    np.testing.assert_allclose(actual, expected, atol=5e-3)
    hours = (queries % 86400) / 3600
    pattern = np.cos(2 * np.pi * hours / 24)
    assert (actual.max(axis=1) - actual.min(axis=1)).min() > 0.4
    # The daily component dominates (the second one fits noise).
    assert all(np.corrcoef(row, pattern)[0, 1] > 0.85 for row in actual)


def test_predictions_beyond_the_supported_span_are_refused():
    history, _, _ = _daily_history(features=2, days=2)
    model = tj.models.fremen(order=2)
    state = tj.fit(model, history)
    far = state.reference + 1e12 + np.arange(0, 86400, 3600.0)
    with pytest.raises(ValueError, match=r"times\[0\] = .* more than 2\*\*31 s from the reference"):
        model.predict(state, far)
    with pytest.raises(ValueError, match=r"times\[0\] = .* more than 2\*\*31 s from the reference"):
        tj.models.fremen_fit_predict(model, history, far)
