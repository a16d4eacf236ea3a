import sys

import cv2
import numpy as np
import pytest

from conftest import ROOT
from imaging import grief_folder, shifted_pair, texture
from tempjax import features, vision
from tempjax.cli import main
from tempjax.datasets.grief import load_grief
from tempjax.features import evolve as evolution
from tempjax.features.pairs import PairTable
from tempjax.vision import FeatureSettings

sys.path.insert(0, str(ROOT))
from benchmarks.bench_brief import numpy_describe  # noqa: E402


def border_keypoints(rng, count, height, width, border):
    """Uniform keypoints plus ones exactly on, and one pixel inside, the describable border."""
    edges = [(border - 0.5, border), (border - 0.51, border), (width - 1 - border + 0.49, border),
             (width - 1 - border + 0.5, height / 2), (border, height - 1 - border),
             (border, height - border), (-3.0, 5.0), (width + 2.0, height + 7.0)]
    uniform = rng.uniform(0, [width, height], (count - len(edges), 2))
    return np.concatenate([np.array(edges), uniform])


@pytest.mark.parametrize("bits, patch_size, kernel_size", [(256, 48, 9), (512, 48, 9),
                                                           (64, 20, 5), (256, 30, 13)])
def test_kernel_equals_numpy_bit_for_bit(bits, patch_size, kernel_size):
    rng = np.random.default_rng(bits + patch_size)
    images = np.stack([texture(seed, 90, 130) for seed in range(3)])
    table = features.random_table(bits, patch_size, kernel_size, seed=bits)
    points = np.stack([border_keypoints(rng, 70, 90, 130, table.border) for _ in range(3)])
    found = features.describe(images, points, table)
    expected, inside = numpy_describe(images, points, table)
    assert found.descriptors.shape == (3, 70, bits // 8) and found.descriptors.dtype == np.uint8
    np.testing.assert_array_equal(found.inside, inside)
    np.testing.assert_array_equal(found.descriptors, expected)
    # The edge cases decide as documented: rounded (floor(x + 0.5)) at least `border` inside.
    np.testing.assert_array_equal(found.inside[0, :8], [True, False, True, False, True, False,
                                                        False, False])
    assert not found.descriptors[~found.inside].any()
    single = features.describe(images[1], points[1], table)
    np.testing.assert_array_equal(single.descriptors, expected[1])


def test_valid_mask_and_padding_of_a_batch():
    images = np.stack([texture(4, 80, 120), texture(5, 80, 120)])
    points = np.random.default_rng(0).uniform(30, [90, 50], (2, 300, 2))
    valid = np.ones((2, 300), bool)
    valid[1, 200:] = False
    found = features.describe(images, points, valid=valid)
    assert not found.inside[1, 200:].any() and found.inside[0].all()
    alone = features.describe(images[1], points[1, :200])
    np.testing.assert_array_equal(found.descriptors[1, :200], alone.descriptors)


def test_bad_tables_and_inputs_are_refused(tmp_path):
    with pytest.raises(ValueError, match=r"offsets\[0, 2\] = 25 is outside the patch"):
        PairTable(np.array([[0, 0, 25, 0]] * 8)).checked()
    with pytest.raises(ValueError, match="multiple of 8"):
        PairTable(np.zeros((7, 4), int)).checked()
    with pytest.raises(ValueError, match="kernel_size must be odd"):
        PairTable(np.zeros((8, 4), int), 48, 8).checked()
    with pytest.raises(TypeError, match="images must be 8-bit"):
        features.describe(np.zeros((60, 60)), np.zeros((1, 2)))
    with pytest.raises(ValueError, match=r"keypoints\[0, 1\] = \[nan, 3.0\] is not finite"):
        features.describe(np.zeros((60, 60), np.uint8), [[1.0, 2.0], [np.nan, 3.0]])
    (tmp_path / "bad.npz").write_bytes(b"not a zip")
    with pytest.raises(ValueError, match="bad.npz: not a pairs table"):
        features.load_table(tmp_path / "bad.npz")


def test_table_round_trip_and_the_shipped_grief_table(tmp_path):
    table = features.random_table(512, seed=3)
    table.save(tmp_path / "t.npz")
    loaded = features.load_table(tmp_path / "t.npz")
    np.testing.assert_array_equal(loaded.offsets, table.offsets)
    assert loaded.digest() == table.digest() != features.brief_table().digest()
    grief = features.grief_table()
    assert grief.bits == 256 and grief.digest() != features.brief_table().digest()


@pytest.mark.parametrize("descriptor", ["brief", "grief"])
def test_binary_descriptors_match_a_shifted_view(descriptor):
    map_image, view_image = shifted_pair(3, shift=23, height=140, width=360)
    settings = FeatureSettings("fast", 300, descriptor=descriptor)
    map_side, view_side = vision.detect(map_image, settings), vision.detect(view_image, settings)
    assert map_side.binary and map_side.descriptors.shape[1] == 32
    border = features.brief_table().border
    assert (map_side.keypoints[:, :2] >= border - 0.5).all()
    found = vision.match(map_side, view_side)
    assert found.matched.sum() > 30
    assert np.median(found.dx[found.matched]) == pytest.approx(23, abs=1)


def test_upright_and_root_sift():
    image = texture(11, 160, 320)
    upright = vision.detect(image, FeatureSettings("sift", 200, upright=True))
    assert (upright.keypoints[:, 3] == 0).all()
    # One keypoint per place: SIFT's extra orientations coincide once upright.
    assert len(np.unique(upright.keypoints[:, [0, 1, 2]], axis=0)) == upright.num_features
    turned = vision.detect(image, FeatureSettings("sift", 200))
    assert len(np.unique(turned.keypoints[:, 3])) > 10
    root = vision.detect(image, FeatureSettings("sift", 200, descriptor="root-sift", upright=True))
    assert not root.binary and (root.descriptors >= 0).all()
    np.testing.assert_allclose(np.linalg.norm(root.descriptors, axis=1), 1.0, atol=1e-5)
    np.testing.assert_allclose(root.descriptors ** 2 * upright.descriptors.sum(1, keepdims=True),
                               upright.descriptors, rtol=1e-4, atol=1e-3)
    orb = vision.detect(image, FeatureSettings("gftt", 150, descriptor="orb", upright=True))
    assert (orb.keypoints[:, 3] == 0).all() and orb.descriptors.shape[1] == 32


def test_cache_keys_tell_front_ends_apart(tmp_path):
    keys = {FeatureSettings(*options).key() for options in [
        ("sift", 100), ("sift", 100, None, None, True), ("sift", 100, None, "root-sift"),
        ("fast", 100), ("fast", 100, None, "grief")]}
    assert len(keys) == 5
    table = features.random_table(256, seed=9)
    table.save(tmp_path / "p.npz")
    custom = FeatureSettings("fast", 100, descriptor="grief", pairs=str(tmp_path / "p.npz"))
    assert custom.key() not in keys
    with pytest.raises(ValueError, match="pairs is a table of the 'brief' and 'grief'"):
        FeatureSettings("sift", 100, pairs=str(tmp_path / "p.npz")).checked()
    with pytest.raises(ValueError, match="descriptor must be one of"):
        FeatureSettings("sift", 100, descriptor="surf").checked()


@pytest.mark.parametrize("detector, descriptor", [("sift", None), ("orb", None), ("fast", "brief"),
                                                  ("gftt", "sift"), ("sift", "orb")])
def test_never_more_than_num_features(detector, descriptor):
    # A tiled texture: every tile's keypoints tie with the same keypoints of the other tiles.
    tiled = np.tile(texture(2, 40, 40), (4, 8))
    for limit in (5, 17, 50, 101):
        found = vision.detect(tiled, FeatureSettings(detector, limit, descriptor=descriptor))
        assert 0 < found.num_features <= limit


def test_sift_ties_at_the_limit_are_cut():
    tiled = np.tile(texture(2, 40, 40), (4, 8))
    responses = np.array([k.response for k in cv2.SIFT_create().detect(tiled, None)])
    strongest = np.sort(responses)[::-1]
    # A limit inside a group of tied responses, where SIFT itself keeps the whole group.
    limit = next(n for n in range(1, len(strongest)) if strongest[n - 1] == strongest[n])
    assert len(cv2.SIFT_create(nfeatures=limit).detect(tiled, None)) > limit
    found = vision.detect(tiled, FeatureSettings("sift", limit))
    assert found.num_features == limit
    assert found.keypoints[:, 4].min() == strongest[limit - 1]


def test_benchmark_cli_counts_every_ordered_pair(tmp_path, capsys):
    grief_folder(tmp_path / "set", num_places=2, num_sessions=3, height=120, width=320)
    code = main(["features", "benchmark", str(tmp_path / "set"), "--detector", "orb",
                 "--upright", "both", "--features", "60,200", "--out", str(tmp_path / "out"),
                 "--no-cache", "--quiet"])
    printed = capsys.readouterr().out
    assert code == 0
    assert "12 cases (2 places x 3 x 2 ordered session pairs)" in printed
    rows = (tmp_path / "out" / "benchmark.csv").read_text().splitlines()
    assert rows[0] == "front_end,features,place,cases,errors,error_rate"
    assert len(rows) == 1 + 2 * 2 * 3
    total = [row.split(",") for row in rows[1:] if row.split(",")[2] == "all"]
    assert {(row[0], row[1], row[3]) for row in total} == {
        ("ORB", "60", "12"), ("ORB", "200", "12"), ("upright ORB", "60", "12"),
        ("upright ORB", "200", "12")}
    # The synthetic views are shifted copies: at 200 features every heading is right.
    assert all(float(row[5]) == 0.0 for row in total if row[1] == "200")
    assert (tmp_path / "out" / "benchmark.png").stat().st_size > 0


def test_benchmark_counts_a_wrong_heading(tmp_path):
    grief_folder(tmp_path / "set", num_places=1, num_sessions=3, height=120, width=320)
    dataset = load_grief(tmp_path / "set")
    lying = dataset._replace(offsets=dataset.offsets + 100 * (1 - np.eye(3)))
    result = features.benchmark.benchmark(lying, [FeatureSettings("orb")], (200,), cache=False,
                                          show_progress=False)
    assert result.errors[0, 0, 0] == 6 == result.cases[0]


def test_cli_reports_bad_options_in_one_line(tmp_path, capsys):
    grief_folder(tmp_path / "set", num_places=1, num_sessions=2, height=80, width=160)
    assert main(["features", "benchmark", str(tmp_path / "set"), "--detector", "surf"]) == 2
    assert "--detector: 'surf' is not one of" in capsys.readouterr().err
    assert main(["features", "benchmark", str(tmp_path / "set"), "--features", "10,x"]) == 2
    assert "--features: expected whole numbers" in capsys.readouterr().err


def test_evolution_improves_the_training_error(data):
    dataset = load_grief(data / "stromovka").subset(places=[2], sessions=[1, 4, 7, 10])
    training = evolution.training_set(dataset, FeatureSettings("fast", 300, descriptor="brief"),
                                      cache=False, show_progress=False)
    result = evolution.evolve(training, 6, replace=20, seed=0, show_progress=False)
    first, last = result.fitness[0], result.fitness[-1]
    assert first.cases == 12 and len(result.fitness) == 7
    assert last.better_than(first) and last.rating > first.rating and result.accepted.any()
    assert all(a.rating <= b.rating for a, b in zip(result.fitness, result.fitness[1:]))
    assert last.errors <= first.errors
    # The kept table is the one whose fitness is reported.
    again = evolution.fitness(training, result.table)
    assert (again.errors, again.rating) == (last.errors, last.rating)


def test_evolve_cli_writes_the_table_and_the_plot(tmp_path, capsys):
    grief_folder(tmp_path / "set", num_places=1, num_sessions=3, height=120, width=320)
    out = tmp_path / "pairs.npz"
    assert main(["features", "evolve", str(tmp_path / "set"), "--generations", "2",
                 "--features", "150", "--out", str(out), "--no-cache", "--quiet"]) == 0
    assert "2 generations on 6 cases" in capsys.readouterr().out
    assert features.load_table(out).bits == 256 and out.with_suffix(".png").stat().st_size > 0
