"""Emergence / mixture filters and Perpetua against the original implementation's outputs
(perpetua_reference.npz: fixed parameters, float32), and their parameter checks."""
import functools
import importlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import tempjax as tj
from tempjax.models import _mixture_filter as mixture

# tempjax.models.perpetua is the constructor; the module holds the kernel's parts.
perpetua_module = importlib.import_module("tempjax.models.perpetua")

SYNTHETIC = 1e-5   # the tolerances of the reference file's README
ROOM = 1e-3
LOG_RTOL = 2e-6  # log-likelihoods and evidences: a few float32 roundings of their size
PRIORS = {"exponential": lambda r, p: tj.models.exponential_prior(r[f"{p}_lambda_"]),
          "lognormal": lambda r, p: tj.models.lognormal_prior(r[f"{p}_logmu"], r[f"{p}_std"]),
          "weibull": lambda r, p: tj.models.weibull_prior(r[f"{p}_k"], r[f"{p}_lambda_"])}


@pytest.fixture(scope="module")
def ref(request):
    from conftest import reference_dir
    path = reference_dir() / "perpetua_reference.npz"
    if not path.is_file():
        pytest.skip(f"the Perpetua reference outputs are not at {path} (set TEMPJAX_REFERENCE)")
    with np.load(path) as archive:
        return dict(archive)


def prior_of(ref, family, prefix, weights=None):
    prior = PRIORS[family](ref, prefix)
    if weights is not None:
        prior = prior._replace(weights=np.broadcast_to(weights, prior.first.shape))
    return prior


def assert_close(actual, expected, atol, valid, what, rtol=0.0):
    """Max abs error where `valid`; log-domain quantities (rtol > 0) also get float32's relative
    rounding of their size (the original's |log-likelihoods| reach thousands)."""
    actual, expected = np.asarray(actual, np.float64), np.asarray(expected)
    error = np.abs(np.where(valid, actual - expected, 0.0))
    allowed = atol + rtol * np.abs(np.where(valid, expected, 0.0))
    assert np.isfinite(error).all(), what
    worst = np.unravel_index(np.argmax(error - allowed), error.shape)
    assert (error <= allowed).all(), (f"{what}: abs error {error[worst]:.3g} at {worst} > "
                                      f"{allowed[worst]:.3g}")
    return float(error.max())


# -- parts 1-3: single and mixture persistence / emergence filters ------------------------------


@functools.partial(jax.jit, static_argnames=("family", "emergence"))
def run_filter(stats, detected, times, family, emergence):
    """States after every observation and the predictions of the protocol, for [F, S] inputs."""
    offsets = jnp.asarray([0.0, 10.0, 100.0, 1000.0], jnp.float32)

    def step(state, row):
        detected, time = row
        pre = mixture.component_beliefs(state, stats.prior, family, time[:, None], emergence)
        pre_mode = mixture.mode_belief(state, stats.prior, family, time[:, None], emergence)
        state = mixture.observe(state, stats.prior, family, detected, time, stats.p_miss,
                                stats.p_false, jnp.ones_like(detected))
        query = time[:, None] + offsets
        post = mixture.component_beliefs(state, stats.prior, family, query, emergence)
        post_mode = mixture.mode_belief(state, stats.prior, family, query, emergence)
        return state, (pre[..., 0], pre_mode[:, 0], post, post_mode, state.log_likelihood,
                       state.lower, state.evidence, mixture.log_weights(state))

    _, out = jax.lax.scan(step, stats.filter, (detected.T, times.T))
    return out


def filter_outputs(ref, kind, family, mixture_of):
    """Reference fields and our outputs, [pair, sequence, observation, ...]."""
    pairs = ref["seq_pm_pf_pairs"]
    detector = ref[f"seq_{kind}_detector"].astype(bool)
    times = np.nan_to_num(ref["seq_t"], nan=0.0)
    lengths = ref["seq_len"]
    steps = detector.shape[1]
    times = np.where(np.arange(steps) < lengths[:, None], times,
                     times.max(axis=1, keepdims=True))  # padding: repeat the last time
    weights = ref[f"mix_{family}_param_pi"] if mixture_of else None
    prior = prior_of(ref, family, f"{'mix' if mixture_of else 'single'}_{family}_param", weights)
    build = tj.models.emergence if kind == "ef" else tj.models.persistence_mixture
    model = build(prior=prior, P_M=np.repeat(pairs[:, 0], 16), P_F=np.repeat(pairs[:, 1], 16))
    stats = model.init(32, initialization_time=0.0).stats
    detected = jnp.asarray(np.tile(detector, (2, 1)))
    padded = len(stats.p_miss)
    detected = jnp.pad(detected, ((0, padded - 32), (0, 0)))
    query = jnp.asarray(np.pad(np.tile(times, (2, 1)), ((0, padded - 32), (0, 0))), jnp.float32)
    out = run_filter(stats, detected, query, prior.family, kind == "ef")
    # [S, F, ...] -> [pair, sequence, S, ...]
    out = [np.moveaxis(np.asarray(a)[:, :32], 0, 1).reshape((2, 16, steps) + a.shape[2:])
           for a in out]
    valid = np.broadcast_to(np.arange(steps) < lengths[:, None], (2, 16, steps))
    return out, valid


@pytest.mark.parametrize("family", ["exponential", "lognormal", "weibull"])
@pytest.mark.parametrize("kind", ["pf", "ef"])
@pytest.mark.parametrize("mixture_of", [False, True], ids=["single", "mixture"])
def test_filters_match_the_original(ref, kind, family, mixture_of):
    (pre, pre_mode, post, post_mode, loglik, lower, evidence, log_tau), valid = filter_outputs(
        ref, kind, family, mixture_of)
    key = f"{'mix' if mixture_of else 'single'}_{kind}_{family}"
    check = functools.partial(assert_close, atol=SYNTHETIC)
    if mixture_of:
        check(post, ref[f"{key}_post_comp"], valid=valid[..., None, None],
              what=f"{key} post_comp")
        check(pre, ref[f"{key}_pre_comp"], valid=valid[..., None], what=f"{key} pre_comp")
        check(log_tau, ref[f"{key}_log_tau"], valid=valid[..., None], what=f"{key} log_tau")
        check(pre_mode, ref[f"{key}_pre"], valid=valid, what=f"{key} pre")
        check(post_mode, ref[f"{key}_post"], valid=valid[..., None], what=f"{key} post")
        lower_ref, evidence_ref = ref[f"{key}_llesum"], ref[f"{key}_lcondev"]
        component = valid[..., None]
    else:
        check(post[..., 0, :], ref[f"{key}_post"], valid=valid[..., None], what=f"{key} post")
        check(pre[..., 0], ref[f"{key}_pre"], valid=valid, what=f"{key} pre")
        lower, evidence = lower[..., 0], evidence[..., 0]
        lower_ref, evidence_ref = ref[f"{key}_llesum"], ref[f"{key}_lcondev"]
        component = valid
    check = functools.partial(assert_close, atol=SYNTHETIC, rtol=LOG_RTOL)
    check(loglik, ref[f"{key}_loglik"], valid=valid, what=f"{key} loglik")
    check(lower, lower_ref, valid=component, what=f"{key} llesum")
    check(evidence, evidence_ref, valid=component, what=f"{key} lcondev")


# -- parts 4-5: Perpetua ------------------------------------------------------------------------


def perpetua_model(ref, prefix, family, parameters):
    """The model of the reference's settings `prefix` ("pp", "room") and priors `parameters`."""
    weights = {kind: ref[f"{parameters}_{kind}_param_pi"] for kind in ("persistence", "emergence")}
    priors = {kind: prior_of(ref, family, f"{parameters}_{kind}_param", weights[kind])
              for kind in weights}
    p_miss, p_false = ref[f"{prefix}_pm_pf"]
    return tj.models.perpetua(priors["persistence"], priors["emergence"], P_M=p_miss,
                              P_F=p_false, delta_low=ref[f"{prefix}_delta_low"],
                              delta_high=ref[f"{prefix}_delta_high"], eps=ref[f"{prefix}_eps"],
                              num_steps=int(ref[f"{prefix}_num_steps"]))


def flatten(stats):
    """[S, F, ...] leaves -> [S F, ...]."""
    return jax.tree_util.tree_map(lambda a: a.reshape((-1,) + a.shape[2:]), stats)


@functools.partial(jax.jit, static_argnames=("families", "num_steps"))
def run_perpetua(stats, detected, times, valid, families, num_steps):
    """The states before the first and after every observation: leaves [S + 1, F, ...]."""
    def step(stats, row):
        stats = perpetua_module.observe(stats, families, num_steps, *row)
        return stats, stats

    _, states = jax.lax.scan(step, stats, (detected.T, times.T, valid.T))
    return jax.tree_util.tree_map(lambda first, rest: jnp.concatenate([first[None], rest]),
                                  stats, states)


@functools.partial(jax.jit, static_argnames=("families", "num_steps", "chained"))
def predict_states(stats, offsets, families, num_steps, chained):
    belief, mode, weights = perpetua_module.predict_pairs(stats, families, offsets, num_steps,
                                                          chained)
    return belief, mode, weights, perpetua_module.best(belief, weights)


def perpetua_states(model, detected, times, valid):
    """Every state of a run ([S + 1] leading axis), for F = len(times) features."""
    stats = model.init(len(times), initialization_time=0.0).stats
    padded = len(stats.latest)
    pad = ((0, padded - len(times)), (0, 0))
    families = perpetua_module.Families(model.params["persistence"].family,
                                        model.params["emergence"].family)
    return run_perpetua(stats, jnp.asarray(np.pad(detected, pad)),
                        jnp.asarray(np.pad(times, pad), jnp.float32),
                        jnp.asarray(np.pad(valid, pad)), families,
                        model.params["num_steps"]), families


@pytest.mark.parametrize("family", ["exponential", "lognormal"])
def test_perpetua_matches_the_original_on_synthetic_sequences(ref, family):
    lengths, steps = ref["pp_len"], ref["pp_t"].shape[1]
    valid = np.arange(steps) < lengths[:, None]
    times = np.nan_to_num(ref["pp_t"], nan=0.0)
    model = perpetua_model(ref, "pp", family, f"pp_{family}")
    states, families = perpetua_states(model, ref["pp_detector"] == 1, times, valid)
    num_steps, features = model.params["num_steps"], len(states.latest[0])
    key = f"pp_{family}"
    query = np.pad(times, ((0, features - len(times)), (0, 0))).T.reshape(-1)   # [S F]
    before = jax.tree_util.tree_map(lambda a: a[:-1], states)
    after = jax.tree_util.tree_map(lambda a: a[1:], states)
    check = functools.partial(assert_close, atol=SYNTHETIC)
    steps_first = (slice(None), slice(None, len(times)))

    def reshaped(array):
        # [S F, ...] -> [sequence, S, ...] of the real features
        array = np.asarray(array).reshape((steps, features) + array.shape[1:])[steps_first]
        return np.moveaxis(array, 0, 1)

    pre = predict_states(flatten(before), jnp.asarray(query[:, None], jnp.float32), families,
                         num_steps, False)
    offsets = query[:, None] + ref["query_offsets"]
    post = predict_states(flatten(after), jnp.asarray(offsets, jnp.float32), families,
                          num_steps, True)
    indep = predict_states(flatten(after), jnp.asarray(offsets, jnp.float32), families,
                           num_steps, False)
    for name, (belief, mode, weights, best_belief) in (("pre", pre), ("post", post),
                                                      ("indep", indep)):
        belief, mode, best_belief = reshaped(belief), reshaped(mode), reshaped(best_belief)
        if name == "pre":
            belief, mode, best_belief = belief[:, :, 0], mode[:, :, 0], best_belief[:, :, 0]
            mask = valid
        else:
            mask = valid[..., None]
        check(belief, ref[f"{key}_{name}_belief"], valid=mask[..., None], what=f"{key} {name}")
        check(best_belief, ref[f"{key}_{name}_best"], valid=mask, what=f"{key} {name}_best")
        np.testing.assert_array_equal(np.where(mask[..., None], mode, -1),
                                      np.where(mask[..., None], ref[f"{key}_{name}_states"], -1))
        weights = reshaped(weights)
        expected = ref[f"{key}_{name}_weights"][:, :, 0] if name != "pre" else \
            ref[f"{key}_{name}_weights"]
        check(weights, expected, valid=valid[..., None], what=f"{key} {name}_weights")

    def field(array):
        return np.moveaxis(np.asarray(array)[steps_first], 0, 1)

    np.testing.assert_array_equal(np.where(valid, field(after.mode), -1),
                                  np.where(valid, ref[f"{key}_current_state"], -1))
    np.testing.assert_array_equal(np.where(valid, field(after.switches), -1),
                                  np.where(valid, ref[f"{key}_switch_counter"], -1))
    check(field(after.latest), ref[f"{key}_last_observation_time"], valid=valid,
          what="last_observation_time")
    check(field(after.persistence.start), ref[f"{key}_pf_init_time"], valid=valid,
          what="pf_init_time")
    ef_start, ef_expected = field(after.emergence.start), ref[f"{key}_ef_init_time"]
    np.testing.assert_array_equal(np.isinf(ef_start) & valid, np.isinf(ef_expected) & valid)
    check(np.where(np.isinf(ef_start), 0, ef_start), np.where(np.isinf(ef_expected), 0,
                                                              ef_expected),
          valid=valid, what="ef_init_time")
    for name, state in (("pf", after.persistence), ("ef", after.emergence)):
        check(field(mixture.log_weights(flatten(state)).reshape(
            state.pi.shape)), ref[f"{key}_{name}_log_tau"], valid=valid[..., None],
              what=f"{name}_log_tau", rtol=LOG_RTOL)
        check(field(state.pi), ref[f"{key}_{name}_pi"], valid=valid[..., None], what=f"{name}_pi")
        check(field(state.log_likelihood), ref[f"{key}_{name}_loglik"], valid=valid,
              what=f"{name}_loglik", rtol=LOG_RTOL)


def room_case(ref, split, steps):
    """(detected, times, valid) [8, steps] of a room split, padded to `steps` observations."""
    counts = ref[f"room_{split}_n_obs"]
    times = ref[f"room_{split}_obs_t"]
    valid = np.arange(times.shape[1]) < counts[:, None]
    pad = ((0, 0), (0, steps - times.shape[1]))
    return (np.pad(ref[f"room_{split}_obs"] == 1, pad), np.pad(np.where(valid, times, 0.0), pad),
            np.pad(valid, pad))


def grid_calls(obs_times, counts, grid, size):
    """The original's grid calls: grid points in [t_i, t_{i+1}) in one chained call from the
    state after observation i (i = -1: the initial state). (feature, state index, queries [size],
    the queries' grid indices, -1 padded) of each call."""
    calls = []
    for feature, (times, count) in enumerate(zip(obs_times, counts)):
        after = np.searchsorted(times[:count], grid, side="right")   # state index (0: initial)
        for index in np.unique(after):
            points = np.flatnonzero(after == index)
            assert len(points) <= size
            calls.append((feature, index, np.pad(grid[points], (0, size - len(points)), mode="edge"),
                          np.pad(points, (0, size - len(points)), constant_values=-1)))
    return calls


@pytest.mark.parametrize("split", ["test", "train"])
def test_perpetua_matches_the_original_on_the_room_data(ref, split):
    steps = max(ref["room_test_obs_t"].shape[1], ref["room_train_obs_t"].shape[1])
    detected, times, valid = room_case(ref, split, steps)
    model = perpetua_model(ref, "room", "exponential", "room")
    states, families = perpetua_states(model, detected, times, valid)
    num_steps, features = model.params["num_steps"], len(states.latest[0])
    after = jax.tree_util.tree_map(lambda a: a[1:], states)
    key = f"room_{split}"
    real = valid[:, :ref[f"{key}_obs_t"].shape[1]]
    width = real.shape[1]

    def field(array):   # [S, F, ...] -> [landmark, observation, ...]
        return np.moveaxis(np.asarray(array)[:width, :8], 0, 1)

    np.testing.assert_array_equal(np.where(real, field(after.mode), -1),
                                  np.where(real, ref[f"{key}_current_state"], -1))
    np.testing.assert_array_equal(np.where(real, field(after.switches), -1),
                                  np.where(real, ref[f"{key}_switch_counter"], -1))
    query = np.pad(times, ((0, features - 8), (0, 0))).T.reshape(-1, 1)
    belief, mode, weights, best_belief = predict_states(
        flatten(after), jnp.asarray(query, jnp.float32), families, num_steps, False)

    def per_observation(array):
        array = np.asarray(array).reshape((steps, features) + array.shape[1:])
        return field(array)

    assert_close(per_observation(belief)[:, :, 0], ref[f"{key}_obs_belief"], ROOM,
                 real[..., None], f"{key} obs_belief")
    assert_close(per_observation(best_belief)[:, :, 0], ref[f"{key}_obs_best"], ROOM, real,
                 f"{key} obs_best")
    assert_close(per_observation(weights), ref[f"{key}_obs_weights"], ROOM, real[..., None],
                 f"{key} obs_weights")
    np.testing.assert_array_equal(np.where(real[..., None], per_observation(mode)[:, :, 0], -1),
                                  np.where(real[..., None], ref[f"{key}_obs_states"], -1))
    # The grid, called as the original's run_perpetua does.
    grid = ref["room_grid_t"]
    calls = grid_calls(ref[f"{key}_obs_t"], ref[f"{key}_n_obs"], grid, size=8)
    batch = 8 * len(grid)
    call_features, call_states, call_queries, call_points = (np.array(a) for a in zip(*calls))
    padding = batch - len(calls)
    take = np.pad(call_states, (0, padding)), np.pad(call_features, (0, padding))
    stats = jax.tree_util.tree_map(lambda a: a[take], states)
    queries = np.pad(call_queries, ((0, padding), (0, 0)), mode="edge")
    belief, mode, weights, best_belief = (np.asarray(a) for a in predict_states(
        stats, jnp.asarray(queries, jnp.float32), families, num_steps, True))
    expected = {name: ref[f"{key}_grid_{name}"] for name in ("belief", "states", "best")}
    got = {"belief": np.zeros((8, len(grid), 4)), "states": np.zeros((8, len(grid), 4), int),
           "best": np.zeros((8, len(grid)))}
    for row, (feature, points) in enumerate(zip(call_features, call_points)):
        keep = points >= 0
        got["belief"][feature, points[keep]] = belief[row][keep]
        got["states"][feature, points[keep]] = mode[row][keep]
        got["best"][feature, points[keep]] = best_belief[row][keep]
    everywhere = np.ones((8, len(grid)), bool)
    assert_close(got["belief"], expected["belief"], ROOM, everywhere[..., None],
                 f"{key} grid_belief")
    assert_close(got["best"], expected["best"], ROOM, everywhere, f"{key} grid_best")
    np.testing.assert_array_equal(got["states"], expected["states"])


def test_more_than_one_block_of_features_filters_each_feature_as_alone():
    # 1100 features pad to 2048, two blocks of 1024 filtered in turn (the second holds 76 real
    # features, shorter histories from step 3, then padding): every feature as if filtered alone.
    rng = np.random.default_rng(7)
    features, steps = 1100, 6
    times = np.sort(rng.uniform(0, 20000, (features, steps)), axis=1).round(1)
    states = np.where(rng.random((features, steps)) < 0.6, 1, 0)
    mask = np.ones((features, steps), bool)
    mask[1024:, 3:] = False
    model = tj.models.perpetua(num_steps=2)
    query = 30000.0
    history = tj.History.from_events(times, states, mask=mask, origin=0)
    together = np.asarray(model.predict(tj.fit(model, history), query)).reshape(features)
    for row in (0, 1023, 1024, 1099):
        alone = tj.History.from_events(times[row:row + 1], states[row:row + 1],
                                       mask=mask[row:row + 1], origin=0)
        expected = np.asarray(model.predict(tj.fit(model, alone), query)).reshape(1)
        np.testing.assert_allclose(together[row], expected[0], atol=1e-6, err_msg=f"row {row}")
    assert np.isfinite(together).all()


def replay_every_pair(stats, families, num_steps, detected, time, valid):
    """One observation as the original folds it: every pair of every feature simulated, the
    highest-weight one's beliefs replayed at every checkpoint."""
    begin = valid & jnp.isnan(stats.latest)
    stats = stats._replace(
        persistence=stats.persistence._replace(
            start=jnp.where(begin, time, stats.persistence.start),
            latest=jnp.where(begin, time, stats.persistence.latest)),
        latest=jnp.where(begin, time, stats.latest))
    latest = jnp.where(valid, stats.latest, time)
    checkpoints = perpetua_module.refine(jnp.stack([latest, time], axis=1), num_steps)
    paths = perpetua_module.refine(jnp.stack([jnp.broadcast_to(latest[:, None], checkpoints.shape),
                                              checkpoints], axis=-1), num_steps)
    belief, _ = perpetua_module.simulate(stats, families, paths, record=False)
    predictions = perpetua_module.best(belief, perpetua_module.pair_weights(stats))
    persistence, emergence, mode, switches = (stats.persistence, stats.emergence, stats.mode,
                                              stats.switches)
    eps = stats.eps[:, None]
    for at, prediction in zip(checkpoints.T, predictions.T):
        vanished = valid & (mode == 1) & (prediction <= stats.delta_low)
        pi = jnp.exp(mixture.log_weights(emergence)) * (1 - eps) + stats.emergence_pi * eps
        emergence = perpetua_module._restart(emergence, at, pi, vanished)
        mode = jnp.where(vanished, 0, mode)
        appeared = valid & (mode == 0) & (prediction >= stats.delta_high)
        pi = jnp.exp(mixture.log_weights(persistence)) * (1 - eps) + stats.persistence_pi * eps
        persistence = perpetua_module._restart(persistence, at, pi, appeared)
        mode = jnp.where(appeared, 1, mode)
        switches = switches + appeared.astype(jnp.int32)
    p_miss, p_false = mixture.detector(stats.p_miss, stats.p_false, False)
    persistence = mixture.observe(persistence, stats.persistence_prior, families.persistence,
                                  detected, time, p_miss, p_false, valid)
    p_miss, p_false = mixture.detector(stats.p_miss, stats.p_false, True)
    emergence = mixture.observe(emergence, stats.emergence_prior, families.emergence, detected,
                                time, p_miss, p_false, valid)
    return stats._replace(persistence=persistence, emergence=emergence, mode=mode,
                          switches=switches, latest=jnp.where(valid, time, stats.latest))


@pytest.mark.parametrize("persistence, emergence", [
    (tj.models.exponential_prior([1 / 300, 1 / 3000], [0.7, 0.3]),
     tj.models.exponential_prior([1 / 200, 1 / 2000], [0.4, 0.6])),
    (tj.models.lognormal_prior([5.0, 7.0], [1.0, 0.5], [0.5, 0.5]),
     tj.models.weibull_prior([0.8, 1.5], [300.0, 2000.0], [0.3, 0.7]))], ids=["exp", "mixed"])
def test_update_replays_only_what_can_switch_and_equals_the_full_replay(persistence, emergence):
    # Fast priors and close thresholds: many features switch at once (more than one chunk of
    # replays per step), others stay clear; the update equals replaying every pair everywhere.
    rng = np.random.default_rng(11)
    features, steps = 64, 30
    times = np.sort(rng.uniform(0, 20000, (features, steps)), axis=1).astype(np.float32)
    detected = rng.random((features, steps)) < 0.5
    valid = rng.random((features, steps)) < 0.9
    model = tj.models.perpetua(persistence, emergence, delta_low=0.3, delta_high=0.7, num_steps=3)
    families = perpetua_module.Families(persistence.family, emergence.family)
    stats = model.init(features).stats

    def run(observe):
        @jax.jit
        def scan(stats):
            def step(stats, row):
                return observe(stats, families, 3, *row), stats.switches
            return jax.lax.scan(step, stats, (jnp.asarray(detected.T), jnp.asarray(times.T),
                                              jnp.asarray(valid.T)))
        return jax.tree_util.tree_map(np.asarray, scan(stats))

    (fast, fast_switches), (full, full_switches) = run(perpetua_module.observe), \
        run(replay_every_pair)
    assert full.switches.sum() > 100 and np.diff(full_switches, axis=0).sum(axis=1).max() > 8
    for got, expected in zip(jax.tree_util.tree_leaves(fast), jax.tree_util.tree_leaves(full)):
        np.testing.assert_array_equal(got, expected)
    np.testing.assert_array_equal(fast_switches, full_switches)


# -- learned priors ------------------------------------------------------------------------------


def alternating_history(present, absent):
    """Event history of features that alternate present / absent phases of the given durations
    [F, R] (present first), observed at every change and half a second before it."""
    features, phases = present.shape
    durations = np.stack([present, absent], axis=2).reshape(features, -1)
    changes = np.concatenate([np.zeros((features, 1)), np.cumsum(durations, axis=1)], axis=1)
    times = np.stack([changes[:, :-1], changes[:, 1:] - 0.5], axis=2).reshape(features, -1)
    states = np.tile(np.repeat([[1, 0]], 2, axis=0).T.reshape(-1), phases)[None]
    states = np.repeat(np.where(states == 1, 1, 0), features, axis=0)
    return tj.History.from_events(np.round(times * 2) / 2, states, origin=0)


def test_fitting_recovers_the_priors_and_picks_the_component_count():
    rng = np.random.default_rng(3)
    phases = 800
    mixed = rng.random((2, phases)) < 0.5
    present = np.where(mixed, rng.exponential(60.0, (2, phases)),
                       rng.exponential(6000.0, (2, phases))) + 1.0
    absent = rng.exponential(900.0, (2, phases)) + 1.0
    history = alternating_history(present, absent)
    model = tj.models.fit_perpetua(history, "exponential", max_components=2, num_steps=1)
    persistence, emergence = model.params["persistence"], model.params["emergence"]
    # Two components for the mixture of presence times, one for the absence times.
    assert ((persistence.weights > 0.05).sum(axis=1) == 2).all()
    assert ((emergence.weights > 0).sum(axis=1) == 1).all()
    order = np.argsort(-np.where(persistence.weights > 0, persistence.first, 0), axis=1)
    rates = np.take_along_axis(persistence.first, order, axis=1)
    weights = np.take_along_axis(persistence.weights, order, axis=1)
    np.testing.assert_allclose(rates, [[1 / 61, 1 / 6001]] * 2, rtol=0.2)
    np.testing.assert_allclose(weights, 0.5, atol=0.08)
    np.testing.assert_allclose(emergence.first[:, 0], 1 / 901, rtol=0.1)


def test_a_fitted_perpetua_model_is_ready_for_tj_fit():
    rng = np.random.default_rng(5)
    history = alternating_history(rng.exponential(600.0, (3, 3)) + 1,
                                  rng.exponential(300.0, (3, 3)) + 1)
    model = tj.models.fit_perpetua(history, "exponential", max_components=1, num_steps=1)
    assert model.params["persistence"].first.shape == (3, 1)
    state = tj.fit(model, history)
    last = history.times[history.mask].max()
    scores = np.asarray(model.predict(state, [last, last + 1e5]))
    assert scores.shape == (3, 2) and np.isfinite(scores).all()
    assert ((scores >= 0) & (scores <= 1)).all()
    # The model is Perpetua over the learned priors.
    direct = tj.models.perpetua(model.params["persistence"], model.params["emergence"],
                                num_steps=1)
    np.testing.assert_array_equal(scores, np.asarray(direct.predict(tj.fit(direct, history),
                                                                    [last, last + 1e5])))


@pytest.mark.parametrize("family, first, second", [("lognormal", 6.0, 0.7),
                                                   ("weibull", 1.8, 1500.0)])
def test_fitting_recovers_lognormal_and_weibull_priors(family, first, second):
    rng = np.random.default_rng(4)
    phases = 800
    durations = (rng.lognormal(first, second, (1, phases)) if family == "lognormal"
                 else second * rng.weibull(first, (1, phases)))
    from tempjax.models._prior_fit import fit_priors
    censored = np.zeros((1, phases), bool)
    prior = fit_priors(family, durations, censored, np.ones((1, phases), bool), 2)
    assert prior.weights[0, 0] == 1.0   # BIC: one component
    np.testing.assert_allclose([prior.first[0, 0], prior.second[0, 0]], [first, second],
                               rtol=0.08)


def test_phases_of_a_history():
    from tempjax.models._prior_fit import phase_durations
    states = np.array([[1, 1, 0, 0, 1, 0], [0, 0, 0, 0, 0, 0]])
    times = np.array([[0.0, 10.0, 20.0, 30.0, 50.0, 0.0], [5.0, 6.0, 7.0, 8.0, 0.0, 0.0]])
    mask = np.array([[1, 1, 1, 1, 1, 0], [1, 1, 1, 1, 0, 0]], bool)
    durations, present, censored, valid = phase_durations(states, times, mask)
    np.testing.assert_allclose(durations[0], [15.0, 25.0, 10.0])
    np.testing.assert_array_equal(present[0], [True, False, True])
    np.testing.assert_array_equal(censored[0], [False, False, True])
    np.testing.assert_allclose(durations[1, :1], [3.0])
    np.testing.assert_array_equal(valid, [[1, 1, 1], [1, 0, 0]])


# -- parameter checks ----------------------------------------------------------------------------


@pytest.mark.parametrize("build, message", [
    (lambda: tj.models.exponential_prior(0.0), r"rate = 0.0"),
    (lambda: tj.models.exponential_prior([1e-3, -1e-4]), r"rate\[1\] = -0.0001"),
    (lambda: tj.models.lognormal_prior(7.0, 0.0), r"log_std = 0.0"),
    (lambda: tj.models.weibull_prior(-1.0, 10.0), r"shape = -1.0"),
    (lambda: tj.models.weibull_prior(1.0, 0.0), r"scale = 0.0"),
    (lambda: tj.models.exponential_prior([1e-3, 1e-4], [0.5, 1.5]), r"weights\[1\] = 1.5"),
    (lambda: tj.models.exponential_prior([1e-3, 1e-4], [0.5, 0.6]), r"sum to"),
    (lambda: tj.models.perpetua(delta_low=0.6, delta_high=0.4), r"delta_low = 0.6"),
    (lambda: tj.models.perpetua(num_steps=0), r"num_steps = 0"),
    (lambda: tj.models.perpetua(eps=-0.5), r"eps = -0.5"),
    (lambda: tj.models.emergence(P_M=2.0), r"P_M = 2.0"),
    (lambda: tj.models.fit_perpetua(alternating_history(np.ones((1, 2)), np.ones((1, 2))),
                                    max_components=0), r"max_components = 0"),
])
def test_bad_parameters_name_the_parameter_and_value(build, message):
    with pytest.raises(ValueError, match=message):
        build()


def test_predict_command_writes_perpetua_scores_and_parameters(tmp_path):
    import contextlib
    import io
    import json

    from tempjax.cli import main
    history = tj.History.from_events(1.7e9 + np.array([[0.0, 600, 1200, 1800]] * 3),
                                     [[1, 1, 0, 0], [1, 1, 1, 1], [0, 0, 1, 1]])
    history.save(tmp_path / "history.npz")
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
        code = main(["predict", str(tmp_path / "history.npz"), "--model", "perpetua",
                     "--num-steps", "2", "--at", "1700003600", "--out",
                     str(tmp_path / "scores.npz")])
    assert code == 0
    model = tj.models.perpetua(num_steps=2)
    expected = np.asarray(model.predict(tj.fit(model, history), 1700003600.0))
    with np.load(tmp_path / "scores.npz") as written:
        np.testing.assert_allclose(written["scores"][:, 0], expected, atol=1e-6)
        params = json.loads(str(written["params"]))
    assert params["num_steps"] == 2 and params["persistence"][0] == "exponential"
