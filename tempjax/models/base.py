"""The one mechanism behind every temporal model.

A model is written as a `Kernel`: pure, jit-able functions on arrays whose times are float32
offsets from the state's exact integer `reference` (array data of the state: a `Clock`).
`make_model` wraps a kernel into the public `TemporalModel(init, update, predict)`: host-side
validation, clocks, padding to shape buckets, and one compiled call per operation. Every model
shares that wrapper, so padding, epoch clocks and the two layouts behave the same for all of
them.
"""
from __future__ import annotations

import functools
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .. import _checks, _sharding
from .._time import PREDICTION_LIMIT, as_origin, bucket, checked_offsets
from ..history import History, Observations


class Kernel(NamedTuple):
    """Array-level model functions (jit-able, no host work).

    init(num_features, **options) -> stats, for the padded number of features; `options` are the
        arrays that the model's `init_options` made of the options given to `TemporalModel.init`.
    update(stats, observations) -> stats; `observations` is an `Observations` of jax arrays whose
        times are offsets from the state's reference.
    predict(stats, offsets [Q] float32) -> scores [F, Q].
    """

    init: Callable[[int], Any]
    update: Callable[[Any, Observations], Any]
    predict: Callable[[Any, jax.Array], jax.Array]


# A clock is exact integer seconds high * 2**31 + low, 0 <= low < 2**31, as two int32 words: device
# code holds it without jax_enable_x64, and both words are array data, so one compiled function
# serves every clock.
_WORD = 1 << 31
CLOCK_RANGE = (-(1 << 62), (1 << 62) - 1)  # the representable references, in seconds


class Clock(NamedTuple):
    """The exact integer seconds that a state's times are offsets from, as array data.

    high, low: int32 [] words, seconds = high * 2**31 + low with 0 <= low < 2**31.
    known: bool [], False until the first history (or `init`'s options) sets the clock.
    """

    high: Any
    low: Any
    known: Any

    @classmethod
    def of(cls, reference) -> "Clock":
        """The clock of `reference` (integer seconds, or None for a clock not set yet); a
        reference outside CLOCK_RANGE is a ValueError, never wrapped."""
        if reference is None:
            return cls(np.int32(0), np.int32(0), np.bool_(False))
        if isinstance(reference, Clock):
            return reference
        seconds = as_origin("reference", reference)
        if not CLOCK_RANGE[0] <= seconds <= CLOCK_RANGE[1]:
            raise ValueError(f"reference = {seconds!r} s is outside the range a state's clock "
                             f"holds exactly, [-2**62, 2**62 - 1] s")
        high, low = divmod(seconds, _WORD)
        return cls(np.int32(high), np.int32(low), np.bool_(True))

    def seconds(self) -> int | None:
        """The reference as a Python int (None while not set); on the host only."""
        if any(isinstance(word, jax.core.Tracer) for word in self):
            raise TypeError("a state's reference is array data: inside compiled code, work with "
                            "offsets from it (model.kernel); read state.reference on the host")
        if not bool(np.asarray(self.known)):
            return None
        return int(np.asarray(self.high)) * _WORD + int(np.asarray(self.low))


@jax.tree_util.register_pytree_node_class
class ModelState:
    """Statistics of a model (a pytree of [F_padded, ...] arrays), the `clock` (a `Clock`, array
    data like the statistics) that their times are relative to, and, as static data, the real
    `num_features`.

    `reference` is the clock as exact integer seconds (None until a history sets it). Both are
    leaves, so a function compiled over a state serves states on every clock.
    """

    def __init__(self, stats, reference, num_features: int):
        self.stats = stats
        self.clock = Clock.of(reference)
        self.num_features = num_features

    @property
    def reference(self) -> int | None:
        return self.clock.seconds()

    def tree_flatten(self):
        return (self.stats, self.clock), (self.num_features,)

    @classmethod
    def tree_unflatten(cls, aux, children):
        # Children may be tracers or placeholders: bypass the clock's host-side checks.
        state = object.__new__(cls)
        state.stats, state.clock = children
        (state.num_features,) = aux
        return state

    def __repr__(self) -> str:
        try:
            reference = self.reference
        except TypeError:  # traced
            reference = "<traced>"
        return (f"ModelState(num_features={self.num_features}, reference={reference}, "
                f"stats={jax.tree_util.tree_map(lambda a: a.shape, self.stats)})")


class TemporalModel(NamedTuple):
    """A temporal model: `init(num_features, **options)`, `update(state, history)`,
    `predict(state, times)`.

    predict takes absolute seconds on the history's clock: a scalar gives scores [F], times [Q] give
    [F, Q]. `kernel` holds the array-level functions for use inside other compiled code.
    """

    init: Callable[..., ModelState]
    update: Callable[[ModelState, History], ModelState]
    predict: Callable[[ModelState, Any], jax.Array]
    name: str
    params: dict
    kernel: Kernel
    # update(init(F), history) as one compiled call (`tj.fit`), where the model has one.
    fit: Callable[[History], ModelState] | None = None


def make_model(name: str, params: dict, kernel: Kernel,
               check: Callable[[ModelState, History], None] | None = None,
               init_options: Callable[..., tuple[int | None, dict]] | None = None) -> TemporalModel:
    """Wrap `kernel` into a TemporalModel; `check(state, history)` adds model-specific validation.

    `init_options(num_features, padded_features, **options) -> (reference, arrays)` validates, on the
    host, the model-specific options of `init` (called also when none are given): `arrays` (padded to
    `padded_features`) go to `kernel.init`, and `reference` (exact integer seconds, or None to take the
    first history's origin) becomes the state's clock, so that absolute times given to `init` are
    offsets on the same clock as every later update. Without it, `init` takes no options.
    """
    init_compiled = jax.jit(kernel.init, static_argnums=0)
    update_compiled = jax.jit(kernel.update)
    predict_compiled = jax.jit(kernel.predict)

    @functools.partial(jax.jit, static_argnums=0)
    def fit_compiled(num_features, arrays, obs):
        # The initial statistics are constants inside the update: never written, never read.
        return kernel.update(kernel.init(num_features, **arrays), obs)

    def initial(num_features: int, **options):
        """(reference, arrays for kernel.init) of the initial state, checked on the host."""
        if init_options is not None:
            return init_options(num_features, bucket(num_features), **options)
        if options:
            raise TypeError(f"{name}.init takes no options, got {', '.join(sorted(options))}")
        return None, {}

    stats_types = []

    def check_state(state) -> None:
        _check_state(state)
        if not stats_types:  # the kind of this model's statistics, traced once
            # For the state's own number of features: per-feature parameters fix it.
            features = state.num_features
            stats_types.append(_stats_kind(jax.eval_shape(
                lambda: kernel.init(bucket(features), **initial(features)[1]))))
        if _stats_kind(state.stats) is not stats_types[0]:
            raise TypeError(f"state holds {type(state.stats).__name__} statistics, not those of "
                            f"a {name} model: pass a state made by this model's init/update")

    def init(num_features, **options) -> ModelState:
        num_features = _checks.count("num_features", num_features)
        reference, arrays = initial(num_features, **options)
        clock = Clock.of(reference)
        return ModelState(init_compiled(bucket(num_features), **arrays), clock, num_features)

    def update(state: ModelState, history: History) -> ModelState:
        check_state(state)
        _check_history(history)
        _checks.check_same("history.num_features", history.num_features,
                           "state.num_features", state.num_features)
        if check is not None:
            check(state, history)
        reference = state.reference
        if reference is None:  # the first history sets the clock
            reference = history.origin
        clock = Clock.of(reference)
        obs = device_observations(history, bucket(state.num_features), reference)
        return ModelState(update_compiled(state.stats, obs), clock, state.num_features)

    def predict(state: ModelState, times) -> jax.Array:
        check_state(state)
        offsets, scalar = prediction_offsets(times, state.reference)
        scores = predict_compiled(state.stats, jnp.asarray(_pad_queries(offsets)))
        return _slice_scores(scores, state.num_features, len(offsets), scalar)

    def fit(history: History) -> ModelState:
        _check_history(history)
        if check is not None:  # its checks need the initial state
            return update(init(history.num_features), history)
        padded = bucket(history.num_features)
        reference, arrays = initial(history.num_features)
        reference = history.origin if reference is None else reference
        clock = Clock.of(reference)  # an unrepresentable clock is refused before any device work
        obs = device_observations(history, padded, reference)
        return ModelState(fit_compiled(padded, arrays, obs), clock, history.num_features)

    return TemporalModel(init, update, predict, name, dict(params), kernel, fit)


def fit(model: TemporalModel, history: History) -> ModelState:
    """`model.update(model.init(history.num_features), history)`, in one compiled call where the
    model has one (`model.fit`)."""
    if model.fit is not None:
        return model.fit(history)
    return model.update(model.init(history.num_features), history)


def device_observations(history: History, num_features: int, reference: int) -> Observations:
    """The history's arrays, padded, as jax arrays with times relative to `reference`."""
    obs = history.observations(pad=True, num_features=num_features)
    shift = history.origin - reference
    times = obs.times
    if shift:
        # Exact in float64 before the one rounding to float32.
        times = np.where(obs.mask, times.astype(np.float64) + shift, 0).astype(np.float32)
    # device_put, not jnp.asarray: on the CPU it adopts the history's aligned arrays without a copy.
    # The feature axis is split over the local devices where there are several; the event
    # layout's times and mask have one row per feature, the map layout's one per map.
    per_feature = obs.group is None
    return Observations(_sharding.place_features(obs.states),
                        _sharding.place_features(times) if per_feature else jax.device_put(times),
                        (_sharding.place_features(obs.mask) if per_feature
                         else jax.device_put(obs.mask)),
                        None if per_feature else _sharding.place_features(obs.group))


def prediction_offsets(times, reference: int | None) -> tuple[np.ndarray, bool]:
    """float32 offsets [Q] of absolute prediction times, and whether a scalar was given."""
    if isinstance(times, jax.core.Tracer):
        raise TypeError("predict takes concrete times (absolute seconds); inside compiled code "
                        "call model.kernel.predict with offsets from state.reference")
    array = _checks.as_numeric("times", times)
    if array.ndim > 1:
        raise ValueError(f"times must be a scalar or a 1-D array, got shape {array.shape}")
    _checks.check_finite("times", array)
    scalar = array.ndim == 0
    return checked_offsets("times", np.atleast_1d(array), reference or 0,
                           limit=PREDICTION_LIMIT), scalar


def _slice_scores(scores: jax.Array, num_features: int, num_queries: int, scalar: bool):
    """The real features' scores, [F] (scalar time) or [F, Q], of the padded scores [F', Q'].

    On the CPU, where they are a prefix of the buffer (Q = Q', or Q' = 1 for a scalar time), the
    result is a view of it: no copy, where slicing would copy them (about 12 ms for 1e5 x 100).
    """
    if (1 if scalar else num_queries) == scores.shape[1] and _on_cpu(scores):
        prefix = np.asarray(scores)[:num_features]
        return jax.device_put(prefix[:, 0] if scalar else prefix)  # adopts the aligned buffer
    return _slice_compiled(scores, num_features, num_queries, scalar)


@functools.partial(jax.jit, static_argnums=(1, 2, 3))
def _slice_compiled(scores: jax.Array, num_features: int, num_queries: int, scalar: bool):
    # One slicing call, like an eager slice compiled per shape, instead of two.
    return scores[:num_features, 0] if scalar else scores[:num_features, :num_queries]


def _on_cpu(array: jax.Array) -> bool:
    return all(device.platform == "cpu" for device in array.devices())


def _pad_queries(offsets: np.ndarray) -> np.ndarray:
    return np.pad(offsets, (0, bucket(len(offsets), minimum=1) - len(offsets)))


def _stats_kind(stats):
    """The container type of a model's statistics (None for one bare array)."""
    leaf = jax.tree_util.treedef_is_leaf(jax.tree_util.tree_structure(stats))
    return None if leaf else type(stats)


def _check_history(history) -> None:
    if not isinstance(history, History):
        raise TypeError(f"history must be a tempjax History, got {type(history).__name__}")


def _check_state(state) -> None:
    if not isinstance(state, ModelState):
        raise TypeError(f"state must be a ModelState from model.init, got {type(state).__name__}")
