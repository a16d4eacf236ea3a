import numpy as np
import pytest

from imaging import grief_folder
from tempjax import vision
from tempjax.datasets.grief import DAY, load_grief


def test_loads_the_layout(tmp_path):
    shifts = grief_folder(tmp_path, num_places=2, num_sessions=3, height=40, width=60)
    dataset = load_grief(tmp_path)
    assert dataset.images.shape == (2, 3)
    assert dataset.images[1, 2].name == "0302.png"
    np.testing.assert_array_equal(dataset.places, [1, 2])
    np.testing.assert_array_equal(dataset.sessions, [1, 2, 3])
    np.testing.assert_array_equal(dataset.session_times, [30 * DAY, 60 * DAY, 90 * DAY])
    np.testing.assert_array_equal(dataset.angles, shifts)
    # offsets[p, a, b] = offset of session b relative to session a
    np.testing.assert_array_equal(dataset.offsets[1, 1, 2], shifts[1, 2] - shifts[1, 1])
    np.testing.assert_array_equal(dataset.offsets[0, 2, 0], -shifts[0, 2])
    assert dataset.session_index(3) == 2


def test_session_times_are_configurable(tmp_path):
    grief_folder(tmp_path, num_places=1, num_sessions=3, height=40, width=60)
    assert list(load_grief(tmp_path, spacing=7 * DAY).session_times) == [7 * DAY, 14 * DAY, 21 * DAY]
    times = [1.6e9, 1.6e9 + 3600, 1.6e9 + 7200]
    np.testing.assert_array_equal(load_grief(tmp_path, session_times=times).session_times, times)
    with pytest.raises(ValueError, match=r"session_times\[2\] = 1600000000.0 is not after"):
        load_grief(tmp_path, session_times=[1.6e9, 1.7e9, 1.6e9])
    with pytest.raises(ValueError, match="len\\(session_times\\) is 2 but number of sessions is 3"):
        load_grief(tmp_path, session_times=[1, 2])


def test_ppm_images_and_no_ground_truth(tmp_path):
    grief_folder(tmp_path, num_places=2, num_sessions=2, suffix=".ppm", height=40, width=60)
    (tmp_path / "ground_truth" / "angles.txt").unlink()
    dataset = load_grief(tmp_path)
    assert dataset.images[0, 1].suffix == ".ppm"
    assert dataset.angles is None and dataset.offsets is None
    assert vision.read_image(dataset.images[0, 1]).shape == (40, 60)


def test_pairwise_table_gives_the_offsets(tmp_path):
    shifts = grief_folder(tmp_path, num_places=2, num_sessions=3, height=40, width=60)
    table = np.arange(9).reshape(3, 3) - 4
    np.savetxt(tmp_path / "ground_truth" / "location_2.txt", table, fmt="%d", delimiter="\t")
    dataset = load_grief(tmp_path)
    np.testing.assert_array_equal(dataset.offsets[1], table)
    np.testing.assert_array_equal(dataset.offsets[0], shifts[0][None, :] - shifts[0][:, None])


def test_missing_image_names_the_file(tmp_path):
    grief_folder(tmp_path, num_places=2, num_sessions=3, height=40, width=60)
    (tmp_path / "images" / "0202.png").unlink()
    with pytest.raises(ValueError, match=r"0202\.png: missing image \(session 2, place 2"):
        load_grief(tmp_path)


@pytest.mark.parametrize("text, message", [
    ("0 1 2\n0 x 2\n", r"angles\.txt, line 2, column 2: 'x' is not a number"),
    ("0 1 2\n0 1\n", r"angles\.txt, line 2: 2 values, but the first row has 3"),
    ("0 1 nan\n0 1 2\n", r"angles\.txt, line 1, column 3: 'nan' is not finite"),
    ("\n\n", r"angles\.txt: the table is empty"),
])
def test_malformed_angles_file(tmp_path, text, message):
    grief_folder(tmp_path, num_places=2, num_sessions=3, height=40, width=60)
    (tmp_path / "ground_truth" / "angles.txt").write_text(text)
    with pytest.raises(ValueError, match=message):
        load_grief(tmp_path)


def test_angles_must_cover_the_images(tmp_path):
    grief_folder(tmp_path, num_places=2, num_sessions=3, height=40, width=60)
    (tmp_path / "ground_truth" / "angles.txt").write_text("0 1\n0 2\n")
    with pytest.raises(ValueError, match=r"0301\.png: session 3, place 1 is outside .*angles\.txt "
                                         r"\(2 places x 2 sessions\)"):
        load_grief(tmp_path)


def test_bad_pairwise_table_and_bad_names(tmp_path):
    grief_folder(tmp_path, num_places=2, num_sessions=3, height=40, width=60)
    (tmp_path / "ground_truth" / "location_1.txt").write_text("0 1\n1 0\n")
    with pytest.raises(ValueError, match=r"location_1\.txt: expected 3 x 3 offsets"):
        load_grief(tmp_path)
    (tmp_path / "ground_truth" / "location_1.txt").unlink()
    (tmp_path / "images" / "session1.png").write_bytes(b"")
    with pytest.raises(ValueError, match=r"session1\.png: image name is not SSLL"):
        load_grief(tmp_path)


def test_missing_images_folder(tmp_path):
    with pytest.raises(ValueError, match="no images folder"):
        load_grief(tmp_path)


def test_stromovka_ground_truth_sign(data, tmp_path):
    """On the real images, correct matches have x_map - x_view = -(true offset)."""
    dataset = load_grief(data / "stromovka")
    assert dataset.images.shape == (5, 12)
    settings = vision.FeatureSettings(num_features=1000)
    map_features, view_features = vision.detect_all(
        [dataset.images[0, 0], dataset.images[0, 5]], settings, cache=tmp_path, show_progress=False)
    found = vision.match(map_features, view_features)
    offset = dataset.offsets[0, 0, 5]
    assert offset == dataset.angles[0, 5] - dataset.angles[0, 0] == -64
    agreeing = np.abs(found.dx[found.matched] + offset) < 15
    assert agreeing.sum() > 30 and agreeing.mean() > 0.5


def test_subset(tmp_path):
    shifts = grief_folder(tmp_path, num_places=3, num_sessions=4, height=40, width=60)
    dataset = load_grief(tmp_path)
    part = dataset.subset(places=[3, 1], sessions=[2, 4])
    np.testing.assert_array_equal(part.places, [3, 1])
    np.testing.assert_array_equal(part.sessions, [2, 4])
    np.testing.assert_array_equal(part.session_times, [60 * DAY, 120 * DAY])
    assert part.images[0, 1].name == "0403.png"
    np.testing.assert_array_equal(part.angles, shifts[[2, 0]][:, [1, 3]])
    np.testing.assert_array_equal(part.offsets[0, 0, 1], shifts[2, 3] - shifts[2, 1])
    with pytest.raises(ValueError, match="place 7 is not in"):
        dataset.subset(places=[7])


@pytest.mark.parametrize("damage, problem", [
    (lambda path: path.write_text("0 1 2\n0 x 2\n"), "is malformed"),
    (lambda path: path.unlink(), "is missing")])
def test_complete_pairwise_tables_stand_in_for_angles(tmp_path, damage, problem):
    shifts = grief_folder(tmp_path, num_places=2, num_sessions=3, height=40, width=60)
    tables = shifts[:, None, :] - shifts[:, :, None] + np.array([[[0, 1, 0]]])  # not angles'
    for place in (1, 2):
        np.savetxt(tmp_path / "ground_truth" / f"location_{place}.txt", tables[place - 1],
                   fmt="%d")
    damage(tmp_path / "ground_truth" / "angles.txt")
    with pytest.warns(UserWarning, match=rf"angles\.txt {problem}.*location_1\.\.2\.txt"):
        dataset = load_grief(tmp_path)
    np.testing.assert_array_equal(dataset.offsets, tables)
    np.testing.assert_array_equal(dataset.angles, tables[:, 0])


def test_incomplete_pairwise_tables_do_not_stand_in_for_angles(tmp_path):
    grief_folder(tmp_path, num_places=2, num_sessions=3, height=40, width=60)
    np.savetxt(tmp_path / "ground_truth" / "location_1.txt", np.zeros((3, 3)), fmt="%d")
    (tmp_path / "ground_truth" / "angles.txt").write_text("0 1 2\n0 x 2\n")
    with pytest.raises(ValueError, match=r"angles\.txt, line 2, column 2: 'x' is not a number"):
        load_grief(tmp_path)
    (tmp_path / "ground_truth" / "angles.txt").unlink()
    assert load_grief(tmp_path).offsets is None
