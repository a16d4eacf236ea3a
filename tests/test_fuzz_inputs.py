"""Bad and extreme inputs: each is refused with a message naming the argument or the file, or handled
correctly; and bounded hypothesis fuzzing of the file readers (history text and .npz files, GRIEF
folders, local maps) finds no exception other than such a ValueError."""
import io
import os
import re
import shutil
import subprocess
import sys
import time
import warnings
import zipfile
from pathlib import Path

import cv2
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings, strategies as st

import tempjax as tj
from tempjax import _checks, _staging
from tempjax._time import TimeScaleWarning
from tempjax.datasets.grief import load_grief
from tempjax.datasets.local_maps import read_local_map, write_local_map
from tempjax.io.bearnav import read_history, write_history
from tempjax.models import fremen, sliding_average, time_histogram
from tempjax.vision import ImageFeatures

# Bounded and reproducible: every fuzzing test runs the same 100 examples (about a second each;
# raise max_examples and drop derandomize locally to search further). The time is bounded by the
# number of examples, not by a per-example deadline, which a loaded machine would miss.
FUZZ = settings(max_examples=100, deadline=None, database=None, derandomize=True,
                suppress_health_check=[HealthCheck.function_scoped_fixture,
                                       HealthCheck.too_slow])


def small_history(layout="events"):
    times = np.array([[100.0, 3700.0, 7300.0], [200.0, 3800.0, 7400.0]])
    states = np.array([[1, 0, -1], [1, 1, 0]])
    if layout == "maps":
        return tj.History.from_maps(times[:1], states, [0, 0], ids=["a", "b"],
                                    keypoints=np.ones((2, 6)))
    return tj.History.from_events(times, states, ids=["a", "b"], keypoints=np.ones((2, 6)))


def arrays_of(history, tmp_path):
    path = tmp_path / "good.npz"
    history.save(path)
    with np.load(path) as data:
        return {key: data[key] for key in data.files}


def refused_naming(path, call, match=None):
    with pytest.raises(ValueError, match=match) as caught:
        call()
    assert str(path) in str(caught.value)
    return caught.value


# -- History.load validates contents and names the file ------------------------------------------

CORRUPTIONS = {
    "state 5": lambda a: a["states"].__setitem__((0, 0), 5),
    "state 2": lambda a: a["states"].__setitem__((0, 0), 2),
    "state -2": lambda a: a["states"].__setitem__((0, 0), -2),
    "state 0.7": lambda a: a.__setitem__("states", a["states"] * 0.7),
    "NaN offset": lambda a: a["offsets"].__setitem__((0, 0), np.nan),
    "float64 offsets": lambda a: a.__setitem__("offsets", a["offsets"].astype(np.float64) + 1e-9),
    "ids of the wrong length": lambda a: a.__setitem__("ids", a["ids"][:1]),
    "keypoints of the wrong length": lambda a: a.__setitem__("keypoints", a["keypoints"][:1]),
    "NaN keypoint": lambda a: a["keypoints"].__setitem__((0, 0), np.nan),
    "negative format_version": lambda a: a.__setitem__("format_version", np.int64(-1)),
    "newer format_version": lambda a: a.__setitem__("format_version", np.int64(99)),
    "float format_version": lambda a: a.__setitem__("format_version", np.float64(1)),
    "origin 2**62": lambda a: a.__setitem__("origin", np.int64(2**62)),
    "3-D states": lambda a: a.__setitem__("states", a["states"][None]),
    "mask of another shape": lambda a: a.__setitem__("mask", a["mask"][:, :1]),
    "missing mask": lambda a: a.pop("mask"),
    "object ids": lambda a: a.__setitem__("ids", a["ids"].astype(object)),
}


@pytest.mark.parametrize("damage", sorted(CORRUPTIONS))
def test_load_refuses_inconsistent_contents_naming_the_file(tmp_path, damage):
    arrays = arrays_of(small_history(), tmp_path)
    CORRUPTIONS[damage](arrays)
    path = tmp_path / "bad.npz"
    with open(path, "wb") as file:
        np.savez(file, **arrays)
    refused_naming(path, lambda: tj.History.load(path))


@pytest.mark.parametrize("damage", ["feature_map out of range", "feature_map fractional",
                                    "feature_map of the wrong length"])
def test_load_refuses_a_broken_map_layout(tmp_path, damage):
    arrays = arrays_of(small_history("maps"), tmp_path)
    arrays["feature_map"] = {"feature_map out of range": np.array([0, 7], np.int32),
                             "feature_map fractional": np.array([0.0, 0.5]),
                             "feature_map of the wrong length": np.array([0, 0, 0])}[damage]
    path = tmp_path / "bad.npz"
    with open(path, "wb") as file:
        np.savez(file, **arrays)
    refused_naming(path, lambda: tj.History.load(path))


def npy_header_only(shape, dtype="|i1", payload=b"\0" * 16) -> bytes:
    buffer = io.BytesIO()
    np.lib.format.write_array_header_1_0(
        buffer, {"descr": dtype, "fortran_order": False, "shape": shape})
    return buffer.getvalue() + payload


def test_load_refuses_a_header_declaring_1e16_elements_without_allocating(tmp_path):
    history = small_history()
    arrays = arrays_of(history, tmp_path)
    path = tmp_path / "huge.npz"
    with zipfile.ZipFile(path, "w") as archive:
        for key, value in arrays.items():
            if key == "ids":
                continue
            buffer = io.BytesIO()
            np.lib.format.write_array(buffer, value)
            archive.writestr(key + ".npy", buffer.getvalue())
        archive.writestr("ids.npy", npy_header_only((10**16,)))
    refused_naming(path, lambda: tj.History.load(path), match="declares")


def test_load_refuses_damaged_files_naming_them(tmp_path):
    good = tmp_path / "good.npz"
    small_history().save(good)
    content = good.read_bytes()
    with zipfile.ZipFile(good) as archive:  # a byte in the middle of the states' data
        info = archive.getinfo("states.npy")
    start = info.header_offset + 30 + len(info.filename) + len(info.extra)
    flipped = bytearray(content)
    flipped[start + info.compress_size // 2] ^= 0xFF
    cases = {"truncated.npz": content[: len(content) // 2], "empty.npz": b"",
             "flipped.npz": bytes(flipped), "text.npz": b"not a history"}
    for name, data in cases.items():
        path = tmp_path / name
        path.write_bytes(data)
        refused_naming(path, lambda: tj.History.load(path), match="not a tempjax history")
    refused_naming(tmp_path / "absent.npz", lambda: tj.History.load(tmp_path / "absent.npz"))
    refused_naming(tmp_path, lambda: tj.History.load(tmp_path))


def test_load_round_trips_both_layouts(tmp_path):
    for layout in ("events", "maps"):
        history = small_history(layout)
        history.save(tmp_path / f"{layout}.npz")
        assert tj.History.load(tmp_path / f"{layout}.npz") == history


# -- values float32 / int32 / int64 cannot hold are refused, never wrapped -------------------------

@pytest.mark.parametrize("times, shown", [
    (np.array([[0, 2**62]], np.int64), "4611686018427387904"),
    (np.array([[-(2**62), 0]], np.int64), "-4611686018427387904"),
    (np.array([[0, 2**64 - 1]], np.uint64), "18446744073709551615"),
    (np.array([[0.0, 1e300]]), "1e+300"),
    (np.array([[-1e300, 0.0]]), "-1e+300"),
])
def test_times_beyond_the_supported_range_are_refused_naming_the_value(times, shown):
    with pytest.raises(ValueError, match=rf"times\[0, [01]\] = {re.escape(shown)} s is beyond"):
        tj.History.from_events(times, np.ones(times.shape))


def test_an_origin_too_far_for_float32_offsets_is_refused_and_a_near_one_is_exact():
    times = np.arange(211)[None]
    with pytest.raises(ValueError, match="too far from the origin 1000000000"):
        tj.History.from_events(times, np.ones(times.shape), origin=10**9)
    history = tj.History.from_events(times, np.ones(times.shape), origin=1000)
    assert history.times[0, 100] == 100.0
    np.testing.assert_array_equal(history.times, times)


@pytest.mark.filterwarnings("ignore::tempjax._time.TimeScaleWarning")
@settings(max_examples=40, deadline=None, database=None, derandomize=True)
@given(st.lists(st.integers(-(2**63), 2**63 - 1), min_size=1, max_size=6),
       st.integers(-(2**62), 2**62) | st.none())
def test_integer_times_are_exact_or_refused(values, origin):
    times = np.array([values], np.int64)
    try:
        history = tj.History.from_events(times, np.ones(times.shape), origin=origin)
    except ValueError as error:
        assert "times[0," in str(error) or "origin" in str(error)
        return
    # Kept: every time within the float32 rounding the span allows, none wrapped.
    span = max(max(values) - min(values), 1)
    assert np.all(np.abs(history.times[0] - np.array(values, np.float64)) <= span * 2.0**-23 + 1)


def test_append_visit_refuses_times_beyond_the_origins_reach():
    history = small_history()
    with pytest.raises(ValueError, match="times\\[1\\] = 4611686018427387904"):
        history.append_visit(np.array([0, 2**62]), [1, 1])


def test_scores_float32_cannot_hold_are_refused_naming_the_value():
    with pytest.raises(ValueError, match=r"scores\[0\] = 3000000000 is beyond \+-2\*\*24"):
        _checks.as_float32_values("scores", np.array([3_000_000_000, 1, 2]))
    with pytest.raises(ValueError, match=r"scores\[1\] = 1e\+40 is beyond \+-3.4e38"):
        _checks.as_float32_values("scores", np.array([1.0, 1e40]))
    kept = _checks.as_float32_values("scores", np.array([2**24, -(2**24), 3]))
    np.testing.assert_array_equal(kept.astype(np.float32), [2**24, -(2**24), 3])
    # Non-finite values are the caller's to judge.
    assert np.isinf(_checks.as_float32_values("scores", np.array([np.inf]))).all()


def test_strategies_refuse_scores_and_map_counts_float32_and_memory_cannot_hold():
    with pytest.raises(ValueError, match=r"scores\[0\] = 3000000000 is beyond \[-2\*\*31"):
        tj.strategies.n_best(np.array([3_000_000_000, 1, 2]), 1)
    with pytest.raises(ValueError, match=r"scores\[0\] = 1e\+39 is beyond"):
        tj.strategies.n_best(np.array([1e39, 1e40, 2.0]), 1)
    with pytest.raises(ValueError, match=r"num_groups = 1000000000 is outside the supported range"):
        tj.strategies.n_best(np.array([3.0, 1.0, 2.0]), 1, groups=[0, 0, 1], num_groups=10**9)
    assert tj.strategies.n_best(np.array([2**31 - 1, 2**31 - 2, 2]), 1).tolist() == [True, False,
                                                                                      False]


def test_prediction_times_far_from_the_reference_are_refused_with_the_range():
    model = fremen(order=1)
    state = tj.fit(model, small_history())
    with pytest.raises(ValueError, match=r"times\[0\] = 1000000000000.0 s is more than 2\*\*31 s "
                                         r"from the reference 100 s"):
        model.predict(state, 1e12)
    with pytest.raises(ValueError, match=r"times\[0\] = 9223372036854775807"):
        model.predict(state, np.array([2**63 - 1]))
    assert np.isfinite(np.asarray(model.predict(state, [100.0 + 2**30]))).all()


# -- float32 limits of the models: refused with the supported range ------------------------------

@pytest.mark.parametrize("build, match", [
    (lambda: sliding_average(tau=1e-50), r"tau = 1e-50 s is outside the supported range"),
    (lambda: sliding_average(tau=1e39), r"tau = 1e\+39 s is outside the supported range"),
    (lambda: fremen(periods=[86400.0, 1e39]), r"periods\[1\] = 1e\+39 s is outside the supported"),
    (lambda: fremen(periods=[0.5]), r"periods\[0\] = 0.5 s is outside the supported range"),
    (lambda: fremen(max_period=10**11), r"max_period = 100000000000 s is outside the supported "
                                        r"range \[7200, 58989599\] s"),
    (lambda: fremen(periods=np.arange(1.0, 9000.0)), r"at most 8192"),
    (lambda: time_histogram(1e10, 1), r"outside the supported range \[1, 1048576\]"),
    (lambda: time_histogram(1e39, 1e33), r"period = 1e\+39 s is outside the supported range"),
    (lambda: time_histogram(1e-40, 1e-40), r"period = 1e-40 s is outside the supported range"),
    (lambda: tj.models.adaptive_histogram(period=1e39), r"period = 1e\+39 s is outside"),
    (lambda: tj.models.adaptive_histogram(period=1e-36, depth=8),
     r"period = 1e-36 s is outside the supported range \[3.00927e-36"),
    (lambda: tj.models.adaptive_histogram(min_observations=2**40),
     r"min_observations = 1099511627776 is outside the supported range \[1, 2147483647\]"),
    (lambda: tj.models.weighted_sum(w=1e39), r"w = 1e\+39 is outside the supported range"),
    (lambda: tj.models.hypertime(regularization=1e-10),
     r"regularization = 1e-10 is outside the supported range \[9.53674e-07, 3.40282e\+38\]"),
    (lambda: tj.models.hypertime(regularization=1e39), r"regularization = 1e\+39 is outside"),
    (lambda: tj.models.weighted_sum(w=1e-50), r"w = 1e-50 is outside the supported range"),
    (lambda: tj.models.hypertime(components=10**9),
     r"components = 1000000000 is outside the supported range \[1, 64\]"),
    (lambda: tj.models.hypertime(iterations=2**31), r"iterations = 2147483648 is outside"),
    (lambda: tj.models.periodic(l2=3e38), r"l2 = 3e\+38 is outside the supported range"),
    (lambda: tj.models.periodic(learning_rate=1e30),
     r"learning_rate = 1e\+30 is outside the supported range"),
])
def test_parameters_beyond_float32_are_refused_with_the_supported_range(build, match):
    with pytest.raises(ValueError, match=match):
        build()


def test_a_weight_of_zero_and_the_largest_float32_weight_are_kept():
    history = tj.History.from_events([[0.0, 10.0, 20.0]], [[1, -1, 1]])
    for w, expected in ((0.0, 2.0), (float(np.finfo(np.float32).max), 2.0 - 3.4028235e38)):
        model = tj.models.weighted_sum(w=w)
        np.testing.assert_allclose(np.asarray(model.predict(tj.fit(model, history), 30.0)),
                                   [expected], rtol=1e-6)


def test_the_smallest_supported_hypertime_regularization_gives_probabilities():
    from tempjax.models.hypertime import REGULARIZATION_RANGE
    history = tj.History.from_events([[0.0, 3600.0, 7200.0, 10800.0], [100.0, 3700.0, 7300.0,
                                                                       10900.0]],
                                     [[1, 1, -1, 1], [1, 0, 1, -1]])
    for regularization in REGULARIZATION_RANGE:
        model = tj.models.hypertime(regularization=regularization)
        scores = np.asarray(model.predict(tj.fit(model, history), 20000.0))
        assert np.all((scores >= 0) & (scores <= 1)), (regularization, scores)


def test_the_smallest_supported_tau_keeps_only_the_latest_observation():
    model = sliding_average(tau=1e-30)
    history = tj.History.from_events([[0.0, 10.0, 20.0]], [[1, 1, -1]])
    np.testing.assert_allclose(np.asarray(model.predict(tj.fit(model, history), 30.0)), [-1.0])


# -- raw errors, minor -------------------------------------------------------------------------

def test_a_state_of_another_model_is_a_type_error():
    history = small_history()
    state = tj.fit(sliding_average(), history)
    with pytest.raises(TypeError, match="SlidingStats statistics, not those of a time_histogram"):
        time_histogram(bin_width=3600.0).predict(state, 200.0)
    with pytest.raises(TypeError, match="not those of a fremen model"):
        fremen().update(state, history)


def test_ragged_lists_are_refused_naming_the_argument():
    with pytest.raises(ValueError, match="times must be a rectangular array"):
        tj.History.from_events([[1.0, 2.0], [3.0]], [[1, 1], [1, 1]])
    with pytest.raises(ValueError, match="states must be a rectangular array"):
        tj.History.from_maps([[1.0, 2.0]], [[1, 1], [1]], [0, 0])
    with pytest.raises(ValueError, match="mask must be a rectangular array"):
        tj.History.from_events([[1.0, 2.0]], [[1, 1]], mask=[[True, True], [True]])
    with pytest.raises(ValueError, match="feature_map must be a rectangular array"):
        tj.History.from_maps([[1.0, 2.0]], [[1, 1]], [[0], [0, 1]])
    with pytest.raises(ValueError, match="keypoints must be a rectangular array"):
        tj.History.from_events([[1.0, 2.0]], [[1, 1]], keypoints=[[1.0] * 6, [1.0]])
    with pytest.raises(ValueError, match="ids must be a rectangular array"):
        tj.History.from_events([[1.0, 2.0]], [[1, 1]], ids=[["a"], ["b", "c"]])
    with pytest.raises(ValueError, match="times must be a rectangular array"):
        small_history().append_visit([[1.0], [2.0, 3.0]], [1, 1])


def test_an_origin_beyond_the_supported_range_is_refused_naming_it():
    with pytest.raises(ValueError, match=r"origin = 1e\+300 s is beyond \+-2\*\*53 s"):
        tj.History.from_events([[1.0, 2.0]], [[1, 1]], origin=1e300)


def test_padding_to_more_features_than_memory_holds_names_num_features():
    with pytest.raises(ValueError, match=r"num_features = 1099511627776: the padded arrays do not"):
        small_history().observations(pad=True, num_features=2**40)
    with pytest.raises(TypeError, match="num_features must be an integer"):
        small_history().observations(pad=True, num_features=2.5)


# -- history text files name the file and line --------------------------------------------------

def test_non_utf8_bytes_name_the_file_and_line(tmp_path):
    path = tmp_path / "history.txt"
    path.write_bytes(b"a 1 2 3 4 5 0 10 1\nb\xff 1 2 3 4 5 0 20 1\n")
    refused_naming(path, lambda: read_history(path), match=r"line 2: byte 0xff .* not UTF-8")


def test_a_byte_order_mark_is_not_part_of_the_first_id(tmp_path):
    path = tmp_path / "history.txt"
    path.write_bytes(b"\xef\xbb\xbffirst 1 2 3 4 5 0 10 1\nsecond 1 2 3 4 5 0 20 -1\n")
    assert list(read_history(path).ids) == ["first", "second"]


def test_a_first_id_beginning_with_a_byte_order_mark_is_not_written(tmp_path):
    path = tmp_path / "history.txt"
    path.write_bytes(b"\n\xef\xbb\xbffirst 1 2 3 4 5 0 10 1\n")  # not the file's first line: an id
    history = read_history(path)
    assert list(history.ids) == ["\ufefffirst"]
    with pytest.raises(ValueError, match=r"history.ids\[0\] = '\\ufefffirst' begins with U\+FEFF"):
        write_history(history, tmp_path / "again.txt")


def test_a_time_of_1e300_next_to_0_is_refused_with_its_line(tmp_path):
    path = tmp_path / "history.txt"
    path.write_text("a 1 2 3 4 5 0 0 1\nb 1 2 3 4 5 0 1e300 1\n")
    refused_naming(path, lambda: read_history(path), match=r"line 2, field 8 .*'1e300' s is beyond")


# -- local maps: OpenCV matrix errors are ValueErrors naming the file -----------------------------

HUGE_MATRIX = """%YAML:1.0
---
Keypoints: [ [ 1., 2., 3., 4., 5., 0, -1 ] ]
Descriptors: !!opencv-matrix
   rows: {rows}
   cols: {cols}
   dt: {dt}
   data: [ 1, 2, 3 ]
"""


def test_a_local_map_file_whose_top_level_is_a_sequence_names_the_file(tmp_path):
    path = tmp_path / "map_0.yaml"
    path.write_text("- 1\n- 2\n")
    refused_naming(path, lambda: read_local_map(path), match="top level is a mapping")


@pytest.mark.parametrize("rows, cols, dt", [(100000000, 100000000, "u"), (1, 3, "q"),
                                            (-1, 3, "u"), (1, 1, "u")])
def test_local_map_matrices_that_do_not_match_their_data_name_the_file(tmp_path, rows, cols, dt):
    path = tmp_path / "map_0.yaml"
    path.write_text(HUGE_MATRIX.format(rows=rows, cols=cols, dt=dt))
    refused_naming(path, lambda: read_local_map(path))


def local_map_text(keypoint="[ 1., 2., 3., 4., 5., 0, -1 ]", dt="u", data="[ 1 ]"):
    return (f"%YAML:1.0\n---\nKeypoints: [ {keypoint} ]\nDescriptors: !!opencv-matrix\n"
            f"   rows: 1\n   cols: 1\n   dt: {dt}\n   data: {data}\n")


@pytest.mark.parametrize("text, match", [
    (local_map_text(keypoint="[ 1., 2., 3., 4., 5., 0, 1e12 ]"),
     r"Keypoints\[0\]\[6\] = 1000000000000.0 is not a class_id"),
    (local_map_text(keypoint="[ 1., 2., 3., 4., 5., 0, 1.5 ]"),
     r"Keypoints\[0\]\[6\] = 1.5 is not a class_id"),
    (local_map_text(dt="d", data="[ 1e300 ]"), r"Descriptors\[0, 0\] = 1e\+300 is beyond"),
    (local_map_text(dt="i", data="[ 16777217 ]"), r"Descriptors\[0, 0\] = 16777217 is beyond"),
    (local_map_text(dt="f", data="[ .nan ]"), r"Descriptors\[0, 0\] = nan is not finite"),
])
def test_local_map_values_int32_and_float32_cannot_hold_are_refused(tmp_path, text, match):
    path = tmp_path / "map_0.yaml"
    path.write_text(text)
    refused_naming(path, lambda: read_local_map(path), match=match)


def test_local_map_descriptors_float32_holds_are_read_exactly(tmp_path):
    path = tmp_path / "map_0.yaml"
    path.write_text(local_map_text(dt="d", data="[ 0.5 ]"))
    local_map = read_local_map(path)
    assert local_map.descriptors.dtype == np.float32 and local_map.descriptors.tolist() == [[0.5]]


def one_feature(keypoints=(1.0, 2.0, 3.0, 4.0, 5.0, 0.0), descriptors=np.ones((1, 32), np.uint8)):
    return ImageFeatures(np.array([keypoints]), descriptors)


@pytest.mark.parametrize("call, error, match", [
    (lambda p: write_local_map(p, one_feature((1.0, 2.0, 3.0, 4.0, 5.0, 1e300))), ValueError,
     r"features.keypoints\[0, 5\] = 1e\+300 is not an integer int32 holds"),
    (lambda p: write_local_map(p, one_feature((1.0, 2.0, 3.0, 4.0, 5.0, np.nan))), ValueError,
     r"features: keypoints are not all finite"),
    (lambda p: write_local_map(p, one_feature(), class_id=[2**40]), ValueError,
     r"class_id\[0\] = 1099511627776 is not an integer int32 holds"),
    (lambda p: write_local_map(p, one_feature(), ratings=[np.inf]), ValueError,
     r"ratings\[0\] = inf is not finite"),
    (lambda p: write_local_map(p, one_feature(descriptors=np.array([["a"]]))), ValueError,
     r"features: descriptors are <U1"),
    (lambda p: write_local_map(p, one_feature(), image=np.array([[None]])), TypeError,
     r"image must be numeric"),
    (lambda p: write_local_map(p.parent / "absent" / p.name, one_feature()), ValueError,
     r"absent/map_0.yaml: cannot be written \(there is no folder"),
    (lambda p: write_local_map(p.parent, one_feature()), ValueError, r"cannot be written"),
    (lambda p: tj.datasets.write_path_profile(p, np.full((1, 4), np.nan)), ValueError,
     r"profile\[0, 0\] = nan is not finite"),
])
def test_local_map_writers_refuse_what_the_file_cannot_hold(tmp_path, call, error, match):
    path = tmp_path / "map_0.yaml"
    with pytest.raises(error, match=match):
        call(path)
    assert not path.exists() and not list(tmp_path.glob("*partial*"))


# -- Perpetua presence sequences: damaged files and arrays name the file --------------------------

def presence_arrays():
    return dict(l0_obs=np.array([1.0, 0.0]), l0_obs_t=np.array([0.0, 0.5]),
                l0_gt_obs=np.array([1.0]), l0_gt_t=np.array([0.0]))


@pytest.mark.parametrize("damage, match", [
    (lambda a: a.__setitem__("l0_obs_t", np.array([0.0, np.nan])), r"l0_obs_t\[1\] = nan"),
    (lambda a: a.__setitem__("l0_obs_t", np.array([0.0, 1e300])), r"l0_obs_t\[1\] = 1e\+300 s"),
    (lambda a: a.__setitem__("l0_obs", np.array(["a", "b"])), r"l0_obs must be numeric"),
    (lambda a: a.__setitem__("l0_gt_t", np.array([[0.0, 1.0]])), r"l0_gt_obs has 1 entries"),
    (lambda a: a.__setitem__("l0_gt_obs", np.array([0.5])), r"l0_gt_obs\[0\] = 0.5 is not 0"),
    (lambda a: a.pop("l0_gt_t"), r"landmark 0 has no 'l0_gt_obs' and 'l0_gt_t' pair"),
])
def test_presence_sequences_with_bad_arrays_name_the_file(tmp_path, damage, match):
    arrays = presence_arrays()
    damage(arrays)
    path = tmp_path / "room.npz"
    np.savez(path, **arrays)
    refused_naming(path, lambda: tj.datasets.read_presence_sequence(path), match=match)


def test_damaged_presence_sequence_files_name_the_file(tmp_path):
    path = tmp_path / "room.npz"
    np.savez(path, **presence_arrays())
    content = path.read_bytes()
    for data in (content[: len(content) // 2], b"", b"not an npz"):
        path.write_bytes(data)
        refused_naming(path, lambda: tj.datasets.read_presence_sequence(path),
                       match="not a Perpetua presence sequence")
    path.write_bytes(content)
    with pytest.raises(ValueError, match=r"l0_obs_t\[0\] = 0.0 s \(shifted by 1e\+300 s\)"):
        tj.datasets.read_presence_sequence(path, shift=1e300)


# -- the simulator: sizes memory cannot hold, pixels float32 cannot hold ---------------------------

@pytest.mark.parametrize("arguments, match", [
    (dict(features_per_map=10**9, days=1000),  # 116 TiB: more than any machine's memory
     r"1000000000 features x 1000 traversals .* need about 1.19e\+05 GiB to simulate"),
    (dict(start=2**60), r"start = 1152921504606846976 s, days = 1 .* beyond \+-2\*\*53 s"),
    (dict(map_interval=1e300), r"map_interval = 1e\+300 s x num_maps = 1 put visits"),
    (dict(shift_std=1e300), r"shift_std = 1e\+300 px is outside the supported range"),
    (dict(pixel_noise=1e39), r"pixel_noise = 1e\+39 px is outside the supported range"),
    (dict(tolerance=1e300), r"tolerance = 1e\+300 px is outside the supported range"),
    (dict(image_size=(1e300, 10)), r"image_size\[0\] = 1e\+300 px is outside the supported"),
])
def test_simulated_routes_beyond_memory_or_float32_are_refused_naming_the_argument(arguments,
                                                                                   match):
    sizes = dict(num_maps=1, features_per_map=1, days=1, traversals_per_day=1)
    with pytest.raises(ValueError, match=match):
        tj.datasets.simulate_route(**{**sizes, **arguments})


def test_behaviour_weights_near_the_largest_float_are_normalised():
    route = tj.datasets.simulate_route(num_maps=1, features_per_map=50, days=1,
                                       behaviour_fractions={"stable": 1e308, "noisy": 1e308})
    assert set(route.behaviour_names) == {"stable", "noisy"}


@pytest.mark.parametrize("damage, match", [
    ("truncated", r"File is not a zip file"),
    ("settings not JSON", r"not a simulated-route truth file \(Expecting"),
    ("settings a list", r"settings are not a JSON object"),
    ("dx of another shape", r"dx has shape \(1, 2\), but the history at .* needs \(6, 2\)"),
    ("behaviour out of range", r"behaviour\[0\] = 9 is outside \[0, 5\)"),
    ("missing shifts", r"missing \['shifts'\]"),
])
def test_a_damaged_simulated_route_truth_file_is_named(tmp_path, damage, match):
    route = tj.datasets.simulate_route(num_maps=2, features_per_map=3, days=1,
                                       traversals_per_day=2)
    truth = route.save(tmp_path / "route.npz")
    if damage == "truncated":
        truth.write_bytes(truth.read_bytes()[:200])
    else:
        with np.load(truth) as data:
            arrays = {key: data[key] for key in data.files}
        {"settings not JSON": lambda: arrays.__setitem__("settings", np.asarray("{")),
         "settings a list": lambda: arrays.__setitem__("settings", np.asarray("[1]")),
         "dx of another shape": lambda: arrays.__setitem__("dx", arrays["dx"][:1]),
         "behaviour out of range": lambda: arrays["behaviour"].__setitem__(0, 9),
         "missing shifts": lambda: arrays.pop("shifts")}[damage]()
        with open(truth, "wb") as file:
            np.savez(file, **arrays)
    refused_naming(truth, lambda: tj.datasets.SimulatedRoute.load(tmp_path / "route.npz"),
                   match=match)


# -- the benchmark runner's arguments --------------------------------------------------------------

@pytest.mark.parametrize("arguments, message", [
    (["--sizes", "abc"], "argument --sizes: 'abc' is not a number of features"),
    (["--sizes", "0"], "argument --sizes: '0' is not a whole number of features in [1, "),
    (["--sizes", "1e4,-5"], "argument --sizes: '-5' is not a whole number of features"),
    (["--sizes", "1.5"], "argument --sizes: '1.5' is not a whole number of features"),
    (["--sizes", ","], "argument --sizes: ',' names no size"),
    (["--repeats", "0"], "argument --repeats: '0' is not >= 1"),
    (["nosuch"], "unknown benchmark(s) nosuch; choose from counting"),
])
def test_benchmark_arguments_are_checked_by_the_parser(capsys, arguments, message):
    from benchmarks.__main__ import main
    with pytest.raises(SystemExit) as caught:
        main(arguments)
    assert caught.value.code == 2
    assert message in capsys.readouterr().err


def test_benchmark_output_is_checked_before_any_work(tmp_path, capsys, monkeypatch):
    import benchmarks.bench_counting as counting
    from benchmarks.__main__ import main

    monkeypatch.setattr(counting, "run", lambda sizes, repeats: pytest.fail("benchmark ran"))
    for out in (tmp_path, tmp_path / "absent" / "bench.json"):
        with pytest.raises(SystemExit) as caught:
            main(["counting", "--out", str(out)])
        assert caught.value.code == 2
        assert f"argument --out: {str(out)!r} cannot be written" in capsys.readouterr().err


def test_benchmarks_report_progress_while_they_run(tmp_path, capsys, monkeypatch):
    import benchmarks.__main__ as runner
    import benchmarks.bench_counting as counting
    from benchmarks._harness import Row

    def slow(sizes, repeats):
        time.sleep(0.5)
        return [Row("counting", "sum", sizes[0], 8, 0.1, 0.01)]

    monkeypatch.setattr(counting, "run", slow)
    monkeypatch.setattr(runner, "_HEARTBEAT_S", 0.1)
    out = tmp_path / "bench.json"
    assert runner.main(["counting", "--sizes", "100", "--repeats", "1", "--out", str(out)]) == 0
    captured = capsys.readouterr()
    lines = captured.err.splitlines()
    assert lines[0] == "counting: running 1e+02 features x 1 repeats"
    assert lines[1:-1] and all(re.fullmatch(r"counting: still running \(\d+ s\)", line)
                               for line in lines[1:-1])
    assert re.fullmatch(r"counting: done in \d+\.\d s", lines[-1])
    assert "sum" in captured.out and f"wrote {out}" in captured.out
    assert out.is_file()


# -- warnings for times that make the temporal models meaningless --------------------------------

def test_equal_and_millisecond_times_warn_and_ordinary_times_do_not():
    with pytest.warns(TimeScaleWarning, match="every valid time of times is 0.0 s"):
        tj.History.from_events(np.zeros((2, 3)), np.ones((2, 3)))
    with pytest.warns(TimeScaleWarning, match="look like milliseconds"):
        tj.History.from_maps([[1.7e12, 1.7e12 + 3.0e10]], [[1, 0]], [0])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        tj.History.from_events([[1.7e9, 1.7e9 + 3.0e7]], [[1, 0]])
        tj.History.from_events([[5.0]], [[1]])  # one step: nothing to tell apart


def test_loading_a_history_of_equal_times_warns(tmp_path):
    with pytest.warns(TimeScaleWarning):
        history = tj.History.from_events(np.zeros((1, 2)), np.ones((1, 2)))
    history.save(tmp_path / "zero.npz")
    with pytest.warns(TimeScaleWarning):
        tj.History.load(tmp_path / "zero.npz")


# -- stale staging folders are removed by the next run ------------------------------------------

def test_stale_staging_folders_are_removed_and_live_ones_kept(tmp_path):
    out = tmp_path / "report"
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    stale = tmp_path / f".report.partial-{dead.pid}-0123456789ab"
    live = tmp_path / f".report.partial-{os.getpid()}-0123456789ab"
    old_unnamed = tmp_path / ".report.partial-0123456789ab"
    new_unnamed = tmp_path / ".report.previous-abcdef012345"
    other = tmp_path / ".other.partial-1-0123456789ab"
    for folder in (stale, live, old_unnamed, new_unnamed, other):
        folder.mkdir()
        (folder / "part.csv").write_text("x")
    day_ago = time.time() - 2 * 86400
    os.utime(old_unnamed, (day_ago, day_ago))
    with _staging.staged_folder(out, "MARKER") as folder:
        (folder / "MARKER").write_text("done")
    assert (out / "MARKER").is_file()
    assert not stale.exists() and not old_unnamed.exists()
    assert live.exists() and new_unnamed.exists() and other.exists()


# -- the native kernels: only the package's own, a damaged one falls back ----------------------

def _fresh(code, **environment):
    env = {**os.environ, "JAX_PLATFORMS": "cpu", "TEMPJAX_NATIVE": "", **environment}
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env,
                          cwd=environment.get("PYTHONPATH", Path(tj.__file__).parents[1]),
                          timeout=300)


_SELECT = ("import warnings, numpy as np, tempjax as tj\n"
           "from tempjax import _native\n"
           "with warnings.catch_warnings(record=True) as caught:\n"
           "    warnings.simplefilter('always')\n"
           "    keep = tj.strategies.n_best(np.array([3.0, 1.0, 2.0, 5.0]), 1, groups=[0, 0, 1, 1])\n"
           "assert keep.tolist() == [True, False, False, True], keep\n"
           "print('available', _native.available(), tj.__file__)\n"
           "print('\\n'.join(str(w.message) for w in caught))\n")


def _plant_library(native: Path, marker: Path) -> None:
    """Libraries under the names a cache of kernels could have used, whose constructor writes
    `marker` when loaded."""
    native.mkdir(parents=True)
    source = native.parent / "planted.cc"
    source.write_text('#include <cstdio>\n__attribute__((constructor)) static void planted() {\n'
                      f'  std::FILE* f = std::fopen("{marker}", "w"); if (f) std::fclose(f);\n}}\n')
    names = ["kernels.so", "kernels-x86-64.so", "_kernels.so",
             "_kernels.cpython-311-x86_64-linux-gnu.so"]
    subprocess.run(["c++", "-shared", "-fPIC", "-o", str(native / names[0]), str(source)],
                   check=True, capture_output=True, timeout=120)
    for name in names[1:]:
        shutil.copy(native / names[0], native / name)
    os.chmod(native, 0o777)


@pytest.mark.skipif(shutil.which("c++") is None, reason="no C++ compiler to build the planted library")
def test_a_library_planted_in_the_cache_folder_is_never_loaded(tmp_path):
    cache, marker = tmp_path / "cache", tmp_path / "constructor-ran"
    _plant_library(cache / "native", marker)
    # Loading the kernels is where a library would be loaded.
    code = "from tempjax import _native\nprint('available', _native.available())\n"
    result = _fresh(code, TEMPJAX_CACHE=str(cache), XDG_CACHE_HOME=str(cache))
    assert result.returncode == 0, result.stderr
    assert not marker.exists()


def test_a_truncated_package_library_warns_and_falls_back_to_pure_jax(tmp_path):
    package = Path(tj.__file__).parent
    copy = tmp_path / "site" / "tempjax"
    shutil.copytree(package, copy, ignore=shutil.ignore_patterns("__pycache__"))
    libraries = sorted((copy / "_native").glob("_kernels*.so"))
    if not libraries:
        pytest.skip("tempjax was installed without its C++ kernels")
    for library in libraries:
        with open(library, "r+b") as file:
            file.truncate(library.stat().st_size // 2)
    result = _fresh(_SELECT, PYTHONPATH=str(copy.parent))
    assert result.returncode == 0, result.stderr  # no SIGBUS, the pure-JAX kernels selected
    assert f"available False {copy / '__init__.py'}" in result.stdout
    assert "C++ kernels are not built" in result.stdout and "is damaged" in result.stdout


# -- bounded fuzzing of the readers ----------------------------------------------------------------

TOKENS = st.sampled_from(["a", "b7", "0", "1", "-1", "+1", "2", "0.5", "1e300", "nan", "inf",
                          "-3", "1700000000", "x", "\t", "é", "\ufeff", "1e-320"])


def history_lines():
    line = st.lists(TOKENS, min_size=0, max_size=14).map(" ".join)
    return st.lists(line, min_size=0, max_size=6).map("\n".join)


def only_value_errors_naming(path, call):
    """`call()` either returns or raises a ValueError naming `path`; anything else fails."""
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", TimeScaleWarning)
            return call()
    except ValueError as error:
        assert str(path) in str(error), error
        return None


@FUZZ
@given(text=history_lines(), noise=st.binary(max_size=12))
def test_fuzz_read_history(tmp_path, text, noise):
    path = tmp_path / "fuzz.txt"
    path.write_bytes(text.encode("utf-8") + noise)
    history = only_value_errors_naming(path, lambda: read_history(path))
    if history is not None:  # what was read is written and read back unchanged
        write_history(history, tmp_path / "again.txt")
        assert read_history(tmp_path / "again.txt") == history


@pytest.fixture(scope="module")
def saved_history(tmp_path_factory):
    path = tmp_path_factory.mktemp("saved") / "good.npz"
    small_history("maps").save(path)
    return path.read_bytes()


@FUZZ
@given(data=st.data())
def test_fuzz_history_load(tmp_path, saved_history, data):
    content = bytearray(saved_history)
    for _ in range(data.draw(st.integers(1, 4))):
        where = data.draw(st.integers(0, len(content) - 1))
        action = data.draw(st.sampled_from(["flip", "truncate", "zero", "insert"]))
        if action == "flip":
            content[where] ^= data.draw(st.integers(1, 255))
        elif action == "truncate":
            del content[where:]
            if not content:
                break
        elif action == "zero":
            content[where:where + 8] = bytes(len(content[where:where + 8]))
        else:
            content[where:where] = data.draw(st.binary(min_size=1, max_size=8))
    path = tmp_path / "fuzz.npz"
    path.write_bytes(bytes(content))
    only_value_errors_naming(path, lambda: tj.History.load(path))


@FUZZ
@given(arrays=st.dictionaries(
    st.sampled_from(["format_version", "origin", "states", "offsets", "mask", "feature_map",
                     "keypoints", "ids"]),
    st.sampled_from([np.int64(1), np.int64(-3), np.array([[1, 0]], np.int8), np.array([[0.5]]),
                     np.array([[True, False]]), np.array([0], np.int32), np.array([7]),
                     np.ones((1, 6)), np.array(["a"]), np.zeros((2, 2), np.float32),
                     np.array([[np.nan, 1.0]], np.float32), np.zeros((1, 2, 2), np.int8)]),
    min_size=4, max_size=8))
def test_fuzz_history_load_arrays(tmp_path, arrays):
    path = tmp_path / "fuzz.npz"
    with open(path, "wb") as file:
        np.savez(file, **arrays)
    only_value_errors_naming(path, lambda: tj.History.load(path))


def table_text():
    row = st.lists(st.sampled_from(["0", "1.5", "-20", "x", "nan", "1e308", "3"]), min_size=0,
                   max_size=4).map(" ".join)
    return st.lists(row, min_size=0, max_size=4).map("\n".join)


@pytest.fixture(scope="module")
def tiny_image(tmp_path_factory):
    path = tmp_path_factory.mktemp("image") / "0101.png"
    cv2.imwrite(str(path), np.zeros((4, 4), np.uint8))
    return path.read_bytes()


@FUZZ
@given(names=st.sets(st.sampled_from(["0101.png", "0201.png", "0102.png", "0202.png", "1.png",
                                      "0101.ppm"]), max_size=4),
       angles=table_text() | st.none(), pairwise=table_text() | st.none(),
       times=table_text() | st.none(), noise=st.binary(max_size=4))
def test_fuzz_load_grief(tmp_path_factory, tiny_image, names, angles, pairwise, times, noise):
    root = tmp_path_factory.mktemp("grief")
    (root / "images").mkdir()
    (root / "ground_truth").mkdir()
    for name in names:
        (root / "images" / name).write_bytes(tiny_image)
    for text, relative in ((angles, "ground_truth/angles.txt"),
                           (pairwise, "ground_truth/location_1.txt"),
                           (times, "session_times.txt")):
        if text is not None:  # the bytes after the text: a BOM, damage, another encoding
            (root / relative).write_bytes(noise + text.encode() if noise[:1] == b"\xef"
                                          else text.encode() + noise)
    dataset = only_value_errors_naming(root, lambda: load_grief(root))
    if dataset is not None:
        assert dataset.images.shape == (len(dataset.places), len(dataset.sessions))


def grief_folder(root, tiny_image, angles=b"0\n"):
    (root / "images").mkdir()
    (root / "images" / "0101.png").write_bytes(tiny_image)
    (root / "ground_truth").mkdir()
    (root / "ground_truth" / "angles.txt").write_bytes(angles)
    return root


@pytest.mark.parametrize("table", ["ground_truth/angles.txt", "ground_truth/location_1.txt",
                                   "session_times.txt"])
def test_grief_tables_with_non_utf8_bytes_name_the_file(tmp_path, tiny_image, table):
    root = grief_folder(tmp_path, tiny_image)
    (root / table).write_bytes(b"0 \xff\n")
    refused_naming(root / table, lambda: load_grief(root), match=r"line 1: byte 0xff .* not UTF-8")


def test_grief_tables_may_start_with_a_byte_order_mark(tmp_path, tiny_image):
    root = grief_folder(tmp_path, tiny_image, angles=b"\xef\xbb\xbf12.5\n")
    (root / "session_times.txt").write_bytes(b"\xef\xbb\xbf1700000000\n")
    dataset = load_grief(root)
    assert dataset.angles.tolist() == [[12.5]] and dataset.session_times.tolist() == [1700000000]


def test_grief_session_times_beyond_the_supported_range_are_refused(tmp_path, tiny_image):
    root = grief_folder(tmp_path, tiny_image)
    with pytest.raises(ValueError, match=r"session_times\[0\] = 18446744073709551615 s is beyond"):
        load_grief(root, session_times=np.array([2**64 - 1], np.uint64))
    with pytest.raises(ValueError, match=r"spacing = 1e\+300 s puts session 1 at 1e\+300 s"):
        load_grief(root, spacing=1e300)  # int64 seconds would wrap
    (root / "session_times.txt").write_text("1e300\n")
    refused_naming(root / "session_times.txt", lambda: load_grief(root),
                   match=r"session_times\[0\] = 1e\+300 s is beyond")


MAP_LINES = st.sampled_from([
    "Keypoints: [ [ 1., 2., 3., 4., 5., 0, -1 ] ]", "Keypoints: [ 1., 2., 3., 4., 5., 0, -1 ]",
    "Keypoints: [ [ 1., 2. ] ]", "Keypoints: [ [ .nan, 2., 3., 4., 5., 0, -1 ] ]", "Keypoints: 3",
    "Descriptors: !!opencv-matrix\n   rows: 1\n   cols: 2\n   dt: u\n   data: [ 1, 2 ]",
    "Descriptors: !!opencv-matrix\n   rows: 100000000\n   cols: 100000000\n   dt: u\n"
    "   data: [ 1 ]",
    "Descriptors: !!opencv-matrix\n   rows: 1\n   cols: 2\n   dt: 3f\n   data: [ 1, 2, 3, 4, 5, 6 ]",
    "Descriptors: [ 1, 2 ]", "Ratings: [ 0.5 ]", "Ratings: [ a ]", "Image: 7", "x: [", "- 1",
])


@FUZZ
@given(lines=st.lists(MAP_LINES, max_size=5, unique=True), header=st.booleans(),
       noise=st.binary(max_size=6))
def test_fuzz_read_local_map(tmp_path, lines, header, noise):
    path = tmp_path / "route_1.5.yaml"
    path.write_bytes((("%YAML:1.0\n---\n" if header else "") + "\n".join(lines) + "\n").encode()
                     + noise)
    local_map = only_value_errors_naming(path, lambda: read_local_map(path))
    if local_map is not None:
        assert len(local_map.keypoints) == len(local_map.descriptors) and local_map.distance == 1.5
        write_local_map(tmp_path / "again_1.5.yaml", ImageFeatures(
            np.c_[local_map.keypoints], local_map.descriptors))


PRESENCE_VALUES = st.sampled_from([np.array([1.0, 0.0]), np.array([0.0, 0.5]), np.array([1]),
                                   np.array([0.0, np.nan]), np.array([0.0, 1e300]),
                                   np.array([[0.0, 1.0]]), np.array(["a", "b"]),
                                   np.array([True, False]), np.zeros(0), np.array(7)])


@FUZZ
@given(arrays=st.dictionaries(st.sampled_from(["l0_obs", "l0_obs_t", "l0_gt_obs", "l0_gt_t",
                                               "l12_obs", "l12_obs_t", "l12_gt_obs", "l12_gt_t",
                                               "lx_obs", "other"]),
                              PRESENCE_VALUES, max_size=8),
       cut=st.none() | st.integers(0, 2000))
def test_fuzz_read_presence_sequence(tmp_path, arrays, cut):
    path = tmp_path / "fuzz.npz"
    np.savez(path, **arrays)
    if cut is not None:
        path.write_bytes(path.read_bytes()[:cut])
    sequence = only_value_errors_naming(path, lambda: tj.datasets.read_presence_sequence(path))
    if sequence is not None:
        assert sequence.detections.num_features == sequence.truth.num_features == len(
            sequence.landmarks)


# -- helpers for caches: a damaged or inconsistent entry is recognised, never a raw error ----------

def test_read_npz_names_a_damaged_file_and_feature_arrays_problem_names_the_inconsistency(tmp_path):
    from tempjax.history import read_npz
    path = tmp_path / "entry.npz"
    np.savez(path, keypoints=np.zeros((3, 7)), descriptors=np.zeros((3, 32), np.uint8))
    arrays = read_npz(path, ("keypoints", "descriptors"), what="a feature cache entry")
    assert _checks.feature_arrays_problem(arrays["keypoints"], arrays["descriptors"]) is None
    path.write_bytes(path.read_bytes()[:1000 // 4])
    refused_naming(path, lambda: read_npz(path, ("keypoints",), what="a feature cache entry"),
                   match="not a feature cache entry")
    problems = {
        "2 keypoints but 3 descriptors": (np.zeros((2, 7)), np.zeros((3, 32), np.uint8)),
        "not all finite": (np.full((3, 7), np.nan), np.zeros((3, 32), np.uint8)),
        "descriptors are int64": (np.zeros((3, 7)), np.zeros((3, 32), np.int64)),
        "keypoints are int64": (np.zeros((3, 7), np.int64), np.zeros((3, 32), np.uint8)),
    }
    for expected, (keypoints, descriptors) in problems.items():
        assert expected in _checks.feature_arrays_problem(keypoints, descriptors)
    assert "columns, not 7" in _checks.feature_arrays_problem(np.zeros((3, 6)),
                                                              np.zeros((3, 32), np.uint8),
                                                              keypoint_width=7)


def test_a_history_file_of_equal_times_warns_naming_the_file(tmp_path):
    path = tmp_path / "zero.txt"
    path.write_text("a 1 2 3 4 5 0 0 1 0 -1\nb 1 2 3 4 5 0 0 1 0 1\n")
    with pytest.warns(TimeScaleWarning, match=f"{re.escape(str(path))}: every valid time"):
        read_history(path)


def test_code_folders_in_the_cache_must_be_private(tmp_path, monkeypatch):
    from tempjax._cache import check_private
    monkeypatch.setenv("TEMPJAX_CACHE", str(tmp_path / "cache"))
    entry = tmp_path / "cache" / "ros_messages" / "entry"
    entry.mkdir(parents=True)
    for folder in (tmp_path / "cache", entry.parent, entry):
        folder.chmod(0o700)
    assert check_private(entry) == entry
    entry.parent.chmod(0o777)
    with pytest.raises(ValueError, match="ros_messages can be written by other users"):
        check_private(entry)
