"""A synthetic teach-and-repeat route with ground truth: feature behaviours, heading shifts, dx.

Generative model (every draw from one `numpy.random.Generator(seed)`, vectorised over features and
traversals):

- Route: `num_maps` local maps, `features_per_map` features each (keypoints drawn in an image of
  `image_size` pixels). The working day (06:00-22:00 on the simulation's clock) has
  `traversals_per_day` equal slots; traversal k happens on day `k // traversals_per_day` in slot
  `k % traversals_per_day`, at a random time within the slot; map m is
  visited `map_interval` x U(0.5, 1.5) seconds after map m - 1. With probability
  `abort_probability` a traversal stops at a random map (the later maps are not visited).
- Conditions: every traversal has a quality c = 1 - 0.4 Beta(2, 5) (weather, light) that scales
  every detection probability of that traversal; with probability `adverse_probability` it is an
  adverse one (rain, fog, low sun) with c = U(0.05, 0.35), where few features are found.
- Behaviours (ground truth, `BEHAVIOURS`), each feature drawn with `behaviour_fractions`:
  stable (always there), daily (there only around its `peak_hour`, for 4-9 hours of the day: a
  shadow, a lit window), vanishing (there until its `change_time`, then gone for good), appearing
  (there from its `change_time` on), noisy (there at random, 30-70% of the time). Per feature a
  detection probability d, a probability w that a match of the present feature is wrong, and a
  probability e of a false match while the feature is absent; noisy features have low d, high w, e.
- Outcome of feature f at a visit at time t with presence probability a(t):
  P(+1) = a d c (1 - w), P(-1) = a d c w + (1 - a) e, P(0) = the rest. `match_probability` is P(+1).
- Heading: the true shift of map m at traversal k (px, `dx = x_map - x_view` of a correct match)
  varies smoothly along the route (a moving sum of white noise over 11 maps) with standard deviation
  `shift_std`. A correct match has dx =
  shift + normal(0, pixel_noise) (truncated inside the tolerance); an incorrect one pairs the map
  keypoint with a view column outside the tolerance band: with probability `alias_probability` the
  look-alike in the map's repeated structure (windows, posts, trunks: a per-map offset of 2-8
  tolerances from the true shift, so such wrong matches agree with each other and can outvote the
  correct ones when few features are found), else a uniformly random column. So labelling the matches
  against the true shift with `tolerance` gives back exactly the states.
"""
from __future__ import annotations

import json
import os
from pathlib import Path
from typing import NamedTuple

import numpy as np

from .. import _checks
from .._time import TIME_LIMIT, as_origin
from ..history import History, read_npz

BEHAVIOURS = ("stable", "daily", "vanishing", "appearing", "noisy")
DEFAULT_FRACTIONS = {"stable": 0.35, "daily": 0.25, "vanishing": 0.15, "appearing": 0.10,
                     "noisy": 0.15}
DAY = 86400.0
WORKING_HOURS = (6.0, 22.0)
START = 1711929600  # 2024-04-01T00:00Z

# Uniform ranges per behaviour (rows in BEHAVIOURS order): detection probability when present,
# probability that a match of a present feature is wrong, probability of a false match when absent.
_DETECTION = np.array([(0.75, 0.95), (0.70, 0.95), (0.70, 0.95), (0.70, 0.95), (0.25, 0.60)])
_WRONG = np.array([(0.01, 0.05), (0.03, 0.10), (0.02, 0.08), (0.02, 0.08), (0.25, 0.50)])
_FALSE = np.array([(0.01, 0.04), (0.06, 0.20), (0.06, 0.20), (0.06, 0.20), (0.10, 0.25)])
_DAILY_SHARPNESS = 15.0  # how abruptly a daily feature appears and disappears around its window
_SHIFT_SMOOTHING = 11  # maps over which the heading shift is correlated
_MAX_PIXELS = float(1 << 24)  # pixel quantities are float32: beyond, they lose whole pixels


class SimulatedRoute(NamedTuple):
    """A simulated route and its ground truth.

    history: map-layout History (M maps, F features, T traversals) with keypoints and ids.
    behaviour: [F] int8 index into `BEHAVIOURS`.
    shifts: [M, T] float32 true heading shift (px) of every map visit; NaN where not visited.
    dx: [F, T] float32 `x_map - x_view` (px) of every match; NaN where not matched (state 0).
    match_probability: [F, T] float32 true P(state = +1) at every visit; NaN where not visited.
    change_times: [F] float64 absolute seconds a vanishing feature disappears or an appearing one
        appears; NaN for the other behaviours.
    peak_hours: [F] float32 hour of the day a daily feature is most visible; NaN for the others.
    settings: the arguments of `simulate_route` that made it.
    """

    history: History
    behaviour: np.ndarray
    shifts: np.ndarray
    dx: np.ndarray
    match_probability: np.ndarray
    change_times: np.ndarray
    peak_hours: np.ndarray
    settings: dict

    @property
    def behaviour_names(self) -> np.ndarray:
        """[F] behaviour of every feature, as a name."""
        return np.asarray(BEHAVIOURS)[self.behaviour]

    def save(self, path) -> Path:
        """Write the History to `path` (`History.save`) and the ground truth beside it, to
        `truth_path(path)`; returns the latter."""
        self.history.save(path)
        truth = truth_path(path)
        with open(truth, "wb") as file:
            np.savez_compressed(
                file, behaviour=self.behaviour, behaviours=np.asarray(BEHAVIOURS),
                shifts=self.shifts, dx=self.dx, match_probability=self.match_probability,
                change_times=self.change_times, peak_hours=self.peak_hours,
                settings=np.asarray(json.dumps(self.settings)))
        return truth

    @classmethod
    def load(cls, path) -> "SimulatedRoute":
        """Read a route written by `save` (the History at `path`, the truth beside it); a truth
        file that is damaged or does not fit the history is a ValueError naming it."""
        history = History.load(path)
        truth = truth_path(path)
        names = [field for field in cls._fields if field not in ("history", "settings")]
        fields = read_npz(truth, (*names, "settings"), ("behaviours",),
                          "a simulated-route truth file")
        try:
            settings = json.loads(str(fields["settings"]))
            if not isinstance(settings, dict):
                raise ValueError("settings are not a JSON object")
            features, steps = history.num_features, history.num_steps
            shapes = dict(behaviour=(features,), shifts=(history.num_maps, steps),
                          dx=(features, steps), match_probability=(features, steps),
                          change_times=(features,), peak_hours=(features,))
            for name, shape in shapes.items():
                _checks.as_numeric(name, fields[name])
                if fields[name].shape != shape:
                    raise ValueError(f"{name} has shape {fields[name].shape}, but the history "
                                     f"at {path} needs {shape}")
            _checks.as_indices("behaviour", fields["behaviour"], len(BEHAVIOURS))
        except (TypeError, ValueError) as error:
            raise ValueError(f"{truth}: not a simulated-route truth file ({error})") from None
        return cls(history, *(fields[name] for name in names), settings=settings)


def truth_path(path) -> Path:
    """Where `SimulatedRoute.save(path)` writes the ground truth: route.npz -> route.truth.npz."""
    path = Path(path)
    return path.with_name(path.name.removesuffix(".npz") + ".truth.npz")


def simulate_route(num_maps: int = 100, features_per_map: int = 100, days: int = 28,
                   traversals_per_day: int = 4, seed: int = 0, start=START,
                   map_interval: float = 2.0, abort_probability: float = 0.05,
                   behaviour_fractions: dict | None = None, shift_std: float = 40.0,
                   pixel_noise: float = 3.0, tolerance: float = 30.0,
                   image_size: tuple = (1024, 384), alias_probability: float = 0.6,
                   adverse_probability: float = 0.2) -> SimulatedRoute:
    """Simulate a teach-and-repeat route (see the module docstring for the generative model).

    num_maps: M local maps; features_per_map: features of each (F = M x features_per_map).
    days, traversals_per_day: T = days x traversals_per_day traversals. start: absolute seconds (an
    integer) of midnight of the first day. map_interval: mean seconds between consecutive maps.
    behaviour_fractions: {behaviour name: weight} (default `DEFAULT_FRACTIONS`; normalised).
    shift_std, pixel_noise, tolerance, image_size: pixels. alias_probability: share of the wrong
    matches that go to the map's repeated structure; adverse_probability: share of adverse
    traversals. Deterministic for a seed.
    """
    num_maps = _at_least_one("num_maps", num_maps)
    features_per_map = _at_least_one("features_per_map", features_per_map)
    days = _at_least_one("days", days)
    traversals_per_day = _at_least_one("traversals_per_day", traversals_per_day)
    seed = _checks.count("seed", seed)
    start = as_origin("start", start)
    map_interval = _checks.positive("map_interval", map_interval)
    abort_probability = _checks.probability("abort_probability", abort_probability)
    fractions = _fractions(behaviour_fractions)
    shift_std = _checks.within("shift_std", shift_std, 0.0, _MAX_PIXELS, " px")
    pixel_noise = _checks.within("pixel_noise", pixel_noise, 0.0, _MAX_PIXELS, " px")
    tolerance = _checks.positive("tolerance", tolerance)
    tolerance = _checks.within("tolerance", tolerance, 0.0, _MAX_PIXELS, " px")
    width, height = _image_size(image_size)
    latest = abs(start) + days * DAY + 1.5 * map_interval * num_maps
    if latest > TIME_LIMIT:
        raise ValueError(f"start = {start} s, days = {days} and map_interval = {map_interval!r} s "
                         f"x num_maps = {num_maps} put visits up to {latest:.4g} s from 0, beyond "
                         "+-2**53 s, the times tempjax holds")
    alias_probability = _checks.probability("alias_probability", alias_probability)
    adverse_probability = _checks.probability("adverse_probability", adverse_probability)
    settings = dict(num_maps=num_maps, features_per_map=features_per_map, days=days,
                    traversals_per_day=traversals_per_day, seed=seed, start=start,
                    map_interval=map_interval, abort_probability=abort_probability,
                    behaviour_fractions=dict(zip(BEHAVIOURS, fractions.tolist())),
                    shift_std=shift_std, pixel_noise=pixel_noise, tolerance=tolerance,
                    image_size=[width, height], alias_probability=alias_probability,
                    adverse_probability=adverse_probability)

    rng = np.random.default_rng(seed)
    num_features = num_maps * features_per_map
    num_traversals = days * traversals_per_day
    _check_memory(num_features, num_maps, num_traversals)
    feature_map = np.repeat(np.arange(num_maps, dtype=np.int32), features_per_map)

    visit_times, visit_mask = _visits(rng, num_maps, days, traversals_per_day, map_interval,
                                      abort_probability)
    quality = 1.0 - 0.4 * rng.beta(2.0, 5.0, num_traversals)
    adverse = rng.random(num_traversals) < adverse_probability
    quality = np.where(adverse, rng.uniform(0.05, 0.35, num_traversals), quality).astype(np.float32)

    behaviour = rng.choice(len(BEHAVIOURS), num_features, p=fractions).astype(np.int8)
    detection = _uniform(rng, _DETECTION[behaviour])
    wrong = _uniform(rng, _WRONG[behaviour])
    false_match = _uniform(rng, _FALSE[behaviour])
    span = (visit_times[visit_mask].min(), visit_times[visit_mask].max())
    changing = (behaviour == BEHAVIOURS.index("vanishing")) | (
        behaviour == BEHAVIOURS.index("appearing"))
    change_times = np.where(changing, rng.uniform(*span, num_features), np.nan)  # since `start`
    daily = behaviour == BEHAVIOURS.index("daily")
    peak_hours = np.where(daily, rng.uniform(*WORKING_HOURS, num_features), np.nan)
    visible_hours = rng.uniform(4.0, 9.0, num_features)

    times = visit_times[feature_map]  # [F, T] seconds since the first midnight
    presence = _presence(rng, behaviour, times, change_times, peak_hours, visible_hours)
    detected = presence * (detection[:, None] * quality[None, :])
    p_correct = detected * (1.0 - wrong[:, None])
    p_incorrect = detected * wrong[:, None] + (1.0 - presence) * false_match[:, None]
    draw = rng.random((num_features, num_traversals), dtype=np.float32)
    visited = visit_mask[feature_map]
    states = np.where(draw < p_correct, 1, np.where(draw < p_correct + p_incorrect, -1, 0))
    states = np.where(visited, states, 0).astype(np.int8)

    keypoints = _keypoints(rng, num_features, width, height)
    shifts = np.where(visit_mask, _shifts(rng, num_maps, num_traversals, shift_std), np.nan)
    alias_offsets = rng.choice([-1.0, 1.0], num_maps) * rng.uniform(2.0, 8.0, num_maps) * tolerance
    dx = _match_dx(rng, states, keypoints[:, 0], shifts[feature_map].astype(np.float32),
                   pixel_noise, tolerance, width, alias_offsets[feature_map], alias_probability)

    index_in_map = np.tile(np.arange(features_per_map), num_maps)
    ids = np.char.add(np.char.add(index_in_map.astype(str), "_map"),
                      np.char.zfill(feature_map.astype(str), len(str(num_maps - 1))))
    history = History.from_maps(visit_times + start, states, feature_map, visit_mask,
                                keypoints=keypoints, ids=ids)
    match_probability = np.where(visited, p_correct, np.nan).astype(np.float32)
    return SimulatedRoute(history, behaviour, shifts.astype(np.float32), dx, match_probability,
                          change_times + start, peak_hours.astype(np.float32), settings)


def _visits(rng, num_maps, days, traversals_per_day, map_interval, abort_probability):
    """visit_times [M, T] seconds since the first midnight, visit_mask [M, T]."""
    num_traversals = days * traversals_per_day
    slot = (WORKING_HOURS[1] - WORKING_HOURS[0]) * 3600.0 / traversals_per_day
    gaps = map_interval * rng.uniform(0.5, 1.5, (num_maps, num_traversals))
    gaps[0] = 0.0
    along_route = np.cumsum(gaps, axis=0)
    # A traversal starts anywhere in its slot that leaves room to finish the route inside it.
    room = np.maximum(slot - 1.5 * map_interval * num_maps, 0.0)
    traversal = np.arange(num_traversals)
    starts = (traversal // traversals_per_day * DAY + WORKING_HOURS[0] * 3600.0
              + traversal % traversals_per_day * slot + rng.uniform(0.0, room, num_traversals))
    aborted = rng.random(num_traversals) < abort_probability
    last_map = np.where(aborted, rng.integers(0, num_maps, num_traversals), num_maps - 1)
    visit_mask = np.arange(num_maps)[:, None] <= last_map[None, :]
    return starts[None, :] + along_route, visit_mask


def _presence(rng, behaviour, times, change_times, peak_hours, visible_hours):
    """[F, T] float32 probability that each feature is there at each visit."""
    kind = behaviour[:, None]
    hours = (times % DAY) / 3600.0
    # Visible within +-visible/2 hours of the peak: the logistic of cos(phase) - cos(half window).
    phase = 2.0 * np.pi * (hours - np.nan_to_num(peak_hours)[:, None]) / 24.0
    half_window = np.cos(np.pi * visible_hours / 24.0)[:, None]
    daily = 1.0 / (1.0 + np.exp(-_DAILY_SHARPNESS * (np.cos(phase) - half_window)))
    change = np.nan_to_num(change_times)[:, None]
    noisy = rng.uniform(0.3, 0.7, len(behaviour))[:, None]
    presence = np.select(
        [kind == BEHAVIOURS.index(name) for name in BEHAVIOURS],
        [np.ones_like(times), daily, (times < change).astype(float),
         (times >= change).astype(float), np.broadcast_to(noisy, times.shape)])
    return presence.astype(np.float32)


def _shifts(rng, num_maps, num_traversals, shift_std):
    """[M, T] smooth random heading shifts (px): a moving sum of white noise along the route."""
    noise = rng.standard_normal((num_maps + _SHIFT_SMOOTHING, num_traversals))
    window = np.cumsum(noise, axis=0)
    smooth = window[_SHIFT_SMOOTHING:] - window[:-_SHIFT_SMOOTHING]
    return shift_std * smooth / np.sqrt(_SHIFT_SMOOTHING)


def _match_dx(rng, states, x_map, shifts, pixel_noise, tolerance, width, alias_offsets,
              alias_probability):
    """[F, T] float32 dx of every match (NaN where state 0). alias_offsets: [F] offset (px) of
    the look-alike of each feature's map from the true shift."""
    noise = np.clip(pixel_noise * rng.standard_normal(states.shape, dtype=np.float32),
                    -0.99 * tolerance, 0.99 * tolerance)
    correct = shifts + noise
    # A wrong match pairs the keypoint with a view column uniform on [0, width) outside the band
    # of columns a correct match could have.
    x_map = x_map[:, None].astype(np.float32)
    low = np.clip(x_map - shifts - tolerance, 0.0, width)
    high = np.clip(x_map - shifts + tolerance, 0.0, width)
    column = rng.uniform(0.0, 1.0, states.shape).astype(np.float32) * (width - (high - low))
    column = np.where(column >= low, column + (high - low), column)
    incorrect = x_map - column
    # The look-alike in the repeated structure, where it is inside the view image.
    alias = shifts + alias_offsets[:, None].astype(np.float32) + noise
    inside = (x_map - alias >= 0.0) & (x_map - alias < width)
    aliased = inside & (rng.random(states.shape, dtype=np.float32) < alias_probability)
    incorrect = np.where(aliased, alias, incorrect)
    return np.where(states == 1, correct,
                    np.where(states == -1, incorrect, np.nan)).astype(np.float32)


def _keypoints(rng, num_features, width, height):
    """[F, 6] (x, y, size, angle, response, octave) like ORB keypoints."""
    octave = rng.choice(4, num_features, p=[0.4, 0.3, 0.2, 0.1])
    return np.column_stack([rng.uniform(0, width, num_features),
                            rng.uniform(0, height, num_features),
                            31.0 * 1.2 ** octave,
                            rng.uniform(0, 360, num_features),
                            rng.exponential(5e-4, num_features),
                            octave])


def _uniform(rng, ranges):
    """One uniform draw per row of `ranges` [F, 2] (low, high)."""
    return rng.uniform(ranges[:, 0], ranges[:, 1]).astype(np.float32)


def _fractions(fractions) -> np.ndarray:
    if fractions is None:
        fractions = DEFAULT_FRACTIONS
    if not isinstance(fractions, dict):
        raise TypeError(f"behaviour_fractions must be a dict of {BEHAVIOURS} to weights, "
                        f"got {fractions!r}")
    unknown = sorted(set(fractions) - set(BEHAVIOURS))
    if unknown:
        raise ValueError(f"behaviour_fractions has unknown behaviour(s) {unknown}; "
                         f"choose from {BEHAVIOURS}")
    weights = np.array([_checks.non_negative(f"behaviour_fractions[{name!r}]",
                                             fractions.get(name, 0.0)) for name in BEHAVIOURS])
    if weights.max() <= 0:
        raise ValueError(f"behaviour_fractions must have a positive weight, got {fractions!r}")
    weights = weights / weights.max()  # a sum of weights near the largest float stays finite
    return weights / weights.sum()


def _image_size(image_size):
    if len(image_size) != 2:
        raise ValueError(f"image_size must be (width, height), got {image_size!r}")
    width, height = (_checks.positive(f"image_size[{i}]", v) for i, v in enumerate(image_size))
    for index, value in enumerate((width, height)):
        _checks.within(f"image_size[{index}]", value, 0.0, _MAX_PIXELS, " px")
    return width, height


# Peak bytes the simulation holds per feature (or map) and traversal: its [F, T] and [M, T]
# temporaries (75-100 bytes measured).
_BYTES_PER_CELL = 128


def _check_memory(num_features: int, num_maps: int, num_traversals: int) -> None:
    """Refuse a route whose simulation would need more than the machine's memory (it would be
    killed, not raise)."""
    needed = (num_features + num_maps) * num_traversals * _BYTES_PER_CELL
    try:
        total = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (AttributeError, ValueError, OSError):  # not known on this system
        return
    if needed > total:
        raise ValueError(f"{num_features} features x {num_traversals} traversals (num_maps x "
                         "features_per_map x days x traversals_per_day) need about "
                         f"{needed / 2**30:.3g} GiB to simulate, more than this machine's "
                         f"{total / 2**30:.3g} GiB")


def _at_least_one(name, value) -> int:
    value = _checks.count(name, value)
    if value < 1:
        raise ValueError(f"{name} must be >= 1, got {value}")
    return value
