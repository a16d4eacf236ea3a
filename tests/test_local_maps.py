import cv2
import numpy as np
import pytest

from imaging import texture
from tempjax import vision
from tempjax.datasets.local_maps import (read_local_map, read_path_profile, read_route,
                                         write_local_map, write_path_profile)


def keypoint_rows(count, seed=0):
    rng = np.random.default_rng(seed)
    rows = np.zeros((count, 7))
    rows[:, :2] = rng.uniform(0, 300, (count, 2))
    rows[:, 2] = rng.uniform(5, 30, count)
    rows[:, 3] = rng.uniform(0, 360, count)
    rows[:, 4] = rng.uniform(0, 1, count)
    rows[:, 5] = rng.integers(0, 4, count)
    rows[:, 6] = -1
    return rows


def write_map_by_hand(path, rows, descriptors, image=None, ratings=None, flat=False):
    """A local map written with cv2.FileStorage the way BearNav's C++ writes it."""
    storage = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    if image is not None:
        storage.write("Image", image)
    if flat:  # OpenCV 2.4: one flow sequence of 7 numbers per keypoint
        storage.startWriteStruct("Keypoints", cv2.FILE_NODE_SEQ | cv2.FILE_NODE_FLOW)
        for value in rows.reshape(-1):
            storage.write("", float(value))
        storage.endWriteStruct()
    else:
        storage.startWriteStruct("Keypoints", cv2.FILE_NODE_SEQ)
        for row in rows:
            storage.startWriteStruct("", cv2.FILE_NODE_SEQ | cv2.FILE_NODE_FLOW)
            for value in row[:5]:
                storage.write("", float(value))
            storage.write("", int(row[5]))
            storage.write("", int(row[6]))
            storage.endWriteStruct()
        storage.endWriteStruct()
    storage.write("Descriptors", descriptors)
    if ratings is not None:
        storage.startWriteStruct("Ratings", cv2.FILE_NODE_SEQ | cv2.FILE_NODE_FLOW)
        for value in ratings:
            storage.write("", float(value))
        storage.endWriteStruct()
    storage.release()


@pytest.mark.parametrize("flat", [False, True])
def test_reads_a_map_file(tmp_path, flat):
    rows = keypoint_rows(25)
    descriptors = np.random.default_rng(1).integers(0, 256, (25, 32)).astype(np.uint8)
    image = texture(2, 60, 80)
    ratings = np.arange(25) - 3.5
    path = tmp_path / "route_12.500.yaml"
    write_map_by_hand(path, rows, descriptors, image, ratings, flat=flat)
    local = read_local_map(path)
    np.testing.assert_allclose(local.keypoints, rows[:, :6], rtol=1e-6)
    np.testing.assert_array_equal(local.class_id, -1)
    np.testing.assert_array_equal(local.descriptors, descriptors)
    np.testing.assert_array_equal(local.image, image)
    np.testing.assert_array_equal(local.ratings, ratings)
    assert local.distance == 12.5
    assert local.features.binary


def test_float_descriptors_and_optional_entries(tmp_path):
    rows = keypoint_rows(4)
    descriptors = np.random.default_rng(3).normal(size=(4, 64)).astype(np.float32)
    write_map_by_hand(tmp_path / "plain.yaml", rows, descriptors)
    local = read_local_map(tmp_path / "plain.yaml")
    assert local.image is None and local.ratings is None and local.distance is None
    np.testing.assert_array_equal(local.descriptors, descriptors)
    assert not local.features.binary


def test_written_map_matches_like_the_original(tmp_path):
    image = texture(4)
    features = vision.detect(image, vision.FeatureSettings(num_features=120))
    write_local_map(tmp_path / "m_0.000.yaml", features, image=image,
                    ratings=np.ones(features.num_features))
    local = read_local_map(tmp_path / "m_0.000.yaml")
    np.testing.assert_allclose(local.keypoints, features.keypoints, rtol=1e-6)
    np.testing.assert_array_equal(local.descriptors, features.descriptors)
    found = vision.match(local.features, features)
    assert found.matched.all()
    np.testing.assert_array_equal(found.view_index, np.arange(features.num_features))


def test_route_sorted_by_distance_with_profile(tmp_path):
    rows = keypoint_rows(3)
    descriptors = np.zeros((3, 32), np.uint8)
    for distance in ("10.000", "2.500", "0.000"):
        write_map_by_hand(tmp_path / f"park_{distance}.yaml", rows, descriptors)
    write_map_by_hand(tmp_path / "parking_1.000.yaml", rows, descriptors)  # another route
    profile = np.array([[0, 0.2, 0, 0], [2.5, 0.3, 0.05, 0], [9.9, 0, 0, 0]])
    write_path_profile(tmp_path / "park.yaml", profile)
    route = read_route(tmp_path / "park")
    np.testing.assert_array_equal(route.distances, [0.0, 2.5, 10.0])
    assert [m.distance for m in route.maps] == [0.0, 2.5, 10.0]
    np.testing.assert_allclose(route.profile, profile)
    np.testing.assert_allclose(read_path_profile(tmp_path / "park.yaml"), profile)


def test_unreadable_map_file_names_the_file(tmp_path):
    path = tmp_path / "broken_1.000.yaml"
    path.write_text("%YAML:1.0\nKeypoints: [ 1, 2\n  Descriptors: {\n")
    with pytest.raises(ValueError, match=r"broken_1\.000\.yaml: not a readable OpenCV FileStorage"):
        read_local_map(path)
    with pytest.raises(ValueError, match=r"absent\.yaml: file not found"):
        read_local_map(tmp_path / "absent.yaml")


def test_incomplete_map_files_name_file_and_key(tmp_path):
    rows = keypoint_rows(5)
    storage = cv2.FileStorage(str(tmp_path / "a.yaml"), cv2.FILE_STORAGE_WRITE)
    storage.write("Descriptors", np.zeros((5, 32), np.uint8))
    storage.release()
    with pytest.raises(ValueError, match=r"a\.yaml: no 'Keypoints' entry"):
        read_local_map(tmp_path / "a.yaml")
    write_map_by_hand(tmp_path / "b.yaml", rows, np.zeros((4, 32), np.uint8))
    with pytest.raises(ValueError, match=r"b\.yaml: 5 keypoints but 4 descriptor rows"):
        read_local_map(tmp_path / "b.yaml")
    write_map_by_hand(tmp_path / "c.yaml", rows[:, :6], np.zeros((5, 32), np.uint8), flat=True)
    with pytest.raises(ValueError, match=r"c\.yaml: 'Keypoints' has 30 numbers, not a multiple of 7"):
        read_local_map(tmp_path / "c.yaml")
    write_map_by_hand(tmp_path / "d.yaml", rows, np.zeros((5, 32), np.uint8), ratings=[1, 2])
    with pytest.raises(ValueError, match=r"d\.yaml: 5 keypoints but 2 ratings"):
        read_local_map(tmp_path / "d.yaml")


def test_bad_path_profile(tmp_path):
    storage = cv2.FileStorage(str(tmp_path / "p.yaml"), cv2.FILE_STORAGE_WRITE)
    storage.startWriteStruct("Path", cv2.FILE_NODE_SEQ | cv2.FILE_NODE_FLOW)
    for value in range(6):
        storage.write("", float(value))
    storage.endWriteStruct()
    storage.release()
    with pytest.raises(ValueError, match=r"p\.yaml: 'Path' has 6 numbers, not a multiple of 4"):
        read_path_profile(tmp_path / "p.yaml")
    with pytest.raises(ValueError, match=r"no local maps named q_<distance>\.yaml"):
        read_route(tmp_path / "q")
