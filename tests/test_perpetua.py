"""Emergence / mixture filters and Perpetua against the original implementation's outputs
(perpetua_reference.npz: fixed parameters, float32), and their parameter checks."""
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import tempjax as tj
from tempjax.models import _mixture_filter as mixture
from tempjax.models import perpetua as perpetua_module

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
