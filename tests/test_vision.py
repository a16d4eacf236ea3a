import warnings

import cv2
import numpy as np
import pytest

from imaging import shifted_pair, texture
from tempjax import vision
from tempjax.vision import FeatureCache, FeatureSettings


@pytest.mark.parametrize("detector, dtype, width", [("orb", np.uint8, 32), ("sift", np.float32, 128)])
def test_detect_gives_keypoints_and_descriptors(detector, dtype, width):
    features = vision.detect(texture(1), FeatureSettings(detector, num_features=150))
    assert 50 <= features.num_features <= 150 + 5  # SIFT may keep ties at the cut
    assert features.keypoints.shape == (features.num_features, 6)
    assert features.descriptors.shape == (features.num_features, width)
    assert features.descriptors.dtype == dtype
    assert features.binary == (detector == "orb")


def test_upper_crop_keeps_full_image_coordinates():
    image = texture(2, height=200)
    whole = vision.detect(image, FeatureSettings(num_features=500))
    upper = vision.detect(image, FeatureSettings(num_features=500, upper=0.5))
    assert whole.keypoints[:, 1].max() > 110
    assert upper.keypoints[:, 1].max() < 100
    # The crop is the top rows of the image: the same features as those of the cropped image.
    top = vision.detect(image[:100], FeatureSettings(num_features=500))
    np.testing.assert_array_equal(upper.keypoints, top.keypoints)
    np.testing.assert_array_equal(upper.descriptors, top.descriptors)


@pytest.mark.parametrize("detector", ["orb", "sift"])
def test_matches_of_a_shifted_view_have_the_shift(detector):
    map_image, view_image = shifted_pair(3, shift=23)
    settings = FeatureSettings(detector, num_features=400)
    found = vision.match(vision.detect(map_image, settings), vision.detect(view_image, settings))
    dx = found.dx[found.matched]
    assert len(dx) > 40
    assert np.mean(np.abs(dx - 23) < 2) > 0.9


@pytest.mark.parametrize("detector, norm", [("orb", cv2.NORM_HAMMING), ("sift", cv2.NORM_L2)])
def test_matching_agrees_with_opencv_bfmatcher(detector, norm):
    map_image, view_image = shifted_pair(4, shift=-11)
    settings = FeatureSettings(detector, num_features=300)
    map_features, view_features = vision.detect(map_image, settings), vision.detect(view_image, settings)
    found = vision.match(map_features, view_features, ratio=0.75, max_dy=1e9)
    expected = np.full(map_features.num_features, -1)
    for first, second in cv2.BFMatcher(norm).knnMatch(map_features.descriptors,
                                                      view_features.descriptors, k=2):
        if first.distance < 0.75 * second.distance:
            expected[first.queryIdx] = first.trainIdx
    np.testing.assert_array_equal(found.view_index, expected)
    matched = found.matched
    np.testing.assert_allclose(
        found.dx[matched],
        map_features.keypoints[matched, 0] - view_features.keypoints[found.view_index[matched], 0],
        atol=1e-3)


def test_vertical_difference_limit_drops_matches():
    map_image, view_image = shifted_pair(5, shift=0, vertical=60, height=300)
    settings = FeatureSettings(num_features=400)
    map_features, view_features = vision.detect(map_image, settings), vision.detect(view_image, settings)
    loose = vision.match(map_features, view_features, max_dy=100)
    strict = vision.match(map_features, view_features, max_dy=50)
    assert loose.matched.sum() > 30
    assert np.all(np.abs(loose.dy[loose.matched]) <= 100)
    assert np.all(np.abs(strict.dy[strict.matched]) <= 50)
    assert strict.matched.sum() < 0.2 * loose.matched.sum()


def test_ratio_test_is_applied():
    map_image, view_image = shifted_pair(6, shift=5)
    settings = FeatureSettings(num_features=300)
    map_features, view_features = vision.detect(map_image, settings), vision.detect(view_image, settings)
    counts = [vision.match(map_features, view_features, ratio=r).matched.sum() for r in (0.5, 0.8, 1.0)]
    assert counts[0] < counts[1] < counts[2]


def test_too_few_view_features_match_nothing():
    features = vision.detect(texture(7), FeatureSettings(num_features=50))
    empty = vision.detect(np.zeros((50, 50), np.uint8))
    assert empty.num_features == 0
    found = vision.match(features, empty)
    assert found.view_index.shape == (features.num_features,)
    assert not found.matched.any()


def test_descriptor_kinds_must_agree():
    image = texture(8)
    with pytest.raises(ValueError, match="different descriptors"):
        vision.match(vision.detect(image, FeatureSettings("orb", 100)),
                     vision.detect(image, FeatureSettings("sift", 100)))


def test_match_pairs_pads_to_the_largest_map():
    pairs = [shifted_pair(9, shift=s) for s in (4, 9)]
    small, large = FeatureSettings(num_features=100), FeatureSettings(num_features=300)
    maps = [vision.detect(pairs[0][0], small), vision.detect(pairs[1][0], large)]
    views = [vision.detect(pairs[0][1], large), vision.detect(pairs[1][1], large)]
    result = vision.match_pairs(maps, views, show_progress=False)
    assert result.dx.shape == (2, maps[1].num_features)
    assert result.valid[0].sum() == maps[0].num_features and result.valid[1].all()
    assert not (result.matched & ~result.valid).any()
    single = vision.match(maps[1], views[1])
    np.testing.assert_array_equal(result.view_index[1], single.view_index)
    np.testing.assert_array_equal(result.dx[1], single.dx)


def test_cache_computes_each_image_once(tmp_path, monkeypatch):
    image = texture(10)
    cache = FeatureCache(tmp_path / "cache")
    settings = FeatureSettings(num_features=100)
    first = cache.features(image, settings)
    cv2.imwrite(str(tmp_path / "copy.png"), image)

    def fail(*args):
        raise AssertionError("features were computed again")

    monkeypatch.setattr(vision, "_detect", fail)
    again = cache.features(tmp_path / "copy.png", settings)  # same pixels, other name
    np.testing.assert_array_equal(again.keypoints, first.keypoints)
    np.testing.assert_array_equal(again.descriptors, first.descriptors)
    with pytest.raises(AssertionError, match="computed again"):
        cache.features(image, FeatureSettings(num_features=101))  # other settings: a new entry
    with pytest.raises(AssertionError, match="computed again"):
        cache.features(image[:, :-1], settings)  # other pixels


def _inconsistent(first, **fields):
    def write(entry):
        arrays = {"keypoints": first.keypoints, "descriptors": first.descriptors, **fields}
        with open(entry, "wb") as file:
            np.savez(file, **arrays)
    return write


def _damages(first):
    nan_keypoints = first.keypoints.copy()
    nan_keypoints[3, 0] = np.nan
    return {
        "not an npz": lambda entry: entry.write_bytes(b"not an npz file"),
        "empty": lambda entry: entry.write_bytes(b""),
        "truncated": lambda entry: entry.write_bytes(entry.read_bytes()[:1000]),
        "flipped byte": lambda entry: entry.write_bytes(
            (lambda data: data[:600] + bytes([data[600] ^ 0x40]) + data[601:])(entry.read_bytes())),
        "lengths differ": _inconsistent(first, descriptors=first.descriptors[:-1]),
        "NaN keypoints": _inconsistent(first, keypoints=nan_keypoints),
        "descriptor dtype": _inconsistent(first, descriptors=first.descriptors.astype(np.float64)),
        "keypoint width": _inconsistent(first, keypoints=first.keypoints[:, :4]),
    }


@pytest.mark.parametrize("damage", ["not an npz", "empty", "truncated", "flipped byte",
                                    "lengths differ", "NaN keypoints", "descriptor dtype",
                                    "keypoint width"])
def test_damaged_cache_entry_is_recomputed_with_a_warning(tmp_path, damage):
    image = texture(11)
    cache = FeatureCache(tmp_path)
    settings = FeatureSettings(num_features=80)
    first = cache.features(image, settings)
    entry = cache.path(image, settings)
    _damages(first)[damage](entry)
    with pytest.warns(RuntimeWarning, match=f"{entry.name}.*damaged"):
        again = cache.features(image, settings)
    np.testing.assert_array_equal(again.keypoints, first.keypoints)
    np.testing.assert_array_equal(again.descriptors, first.descriptors)
    with np.load(entry) as replaced:  # the entry was replaced by a whole one
        np.testing.assert_array_equal(replaced["descriptors"], first.descriptors)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        cache.features(image, settings)  # read back without a warning


def test_detect_all_keeps_order_and_uses_the_cache(tmp_path):
    images = [texture(seed) for seed in (12, 13, 14)]
    settings = FeatureSettings(num_features=90)
    features = vision.detect_all(images, settings, cache=tmp_path, show_progress=False)
    for image, found in zip(images, features):
        np.testing.assert_array_equal(found.descriptors, vision.detect(image, settings).descriptors)
    assert len(list((tmp_path / "features").glob("*.npz"))) == 3
    uncached = vision.detect_all(images[:1], settings, cache=False, show_progress=False)
    np.testing.assert_array_equal(uncached[0].keypoints, features[0].keypoints)


def test_unreadable_images_name_the_file(tmp_path):
    with pytest.raises(ValueError, match="missing.png: image file not found"):
        vision.read_image(tmp_path / "missing.png")
    (tmp_path / "broken.png").write_text("no image here")
    with pytest.raises(ValueError, match="broken.png: not an image"):
        vision.detect(tmp_path / "broken.png")


@pytest.mark.parametrize("settings, message", [
    (FeatureSettings("surf"), "detector must be one of"),
    (FeatureSettings(num_features=0), "num_features must be > 0"),
    (FeatureSettings(upper=1.5), r"upper must be in \(0, 1\]"),
])
def test_bad_settings(settings, message):
    with pytest.raises(ValueError, match=message):
        vision.detect(texture(15), settings)


def test_draw_matches_marks_selected_and_rejected():
    map_image, view_image = shifted_pair(16, shift=8)
    settings = FeatureSettings(num_features=200)
    map_features, view_features = vision.detect(map_image, settings), vision.detect(view_image, settings)
    found = vision.match(map_features, view_features)
    selected = np.arange(map_features.num_features) % 2 == 0
    canvas = vision.draw_matches(map_image, view_image, map_features, view_features, found, selected)
    assert canvas.shape == (2 * map_image.shape[0], map_image.shape[1], 3)
    channels = canvas.astype(int)
    green = (channels[:, :, 1] > channels[:, :, 2] + 60).sum()
    red = (channels[:, :, 2] > channels[:, :, 1] + 60).sum()
    assert green > 200 and red > 200
    every = vision.draw_matches(map_image, view_image, map_features, view_features, found).astype(int)
    assert (every[:, :, 2] > every[:, :, 1] + 60).sum() == 0
