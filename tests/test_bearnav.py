import filecmp

import numpy as np
import pytest

import tempjax as tj


@pytest.fixture
def hostibejk(data):
    return data / "hostibejk_history" / "stats.txt"


def test_reads_the_real_file_completely(hostibejk):
    history = tj.read_history(hostibejk)
    assert (history.num_features, history.num_steps) == (353, 79)
    assert history.num_observations == 353 * 79
    assert history.ids[0] == "0_/home/gestom/stroll/test_hostibejk_0_surf_surf_0.000.yaml"
    np.testing.assert_allclose(history.keypoints[0], [522.376, 38.6598, 21, 294.925, 28449.9, 0])
    assert set(np.unique(history.states)) == {-1, 1}
    first = hostibejk.read_text().splitlines()[0].split()
    np.testing.assert_array_equal(history.states[0], [int(s) for s in first[8::2]])


def test_round_trip_is_byte_exact(hostibejk, tmp_path):
    history = tj.read_history(hostibejk)
    tj.write_history(history, tmp_path / "copy.txt")
    assert filecmp.cmp(tmp_path / "copy.txt", hostibejk, shallow=False)
    again = tj.read_history(tmp_path / "copy.txt")
    assert again == history


@pytest.mark.parametrize("corrupt, message", [
    (lambda fields: fields[:5], r"line 3: expected an id and 6 keypoint fields"),
    (lambda fields: fields[:-1], r"line 3: 164 fields; .* the last pair is incomplete"),
    (lambda fields: fields[:8] + ["2"] + fields[9:], r"line 3, field 9 \(state of observation 1\): '2'"),
    (lambda fields: fields[:9] + ["noon"] + fields[10:], r"line 3, field 10 \(time of observation 2\): 'noon' is not a number"),
    (lambda fields: fields[:2] + ["x"] + fields[3:], r"line 3, field 3 \(y\): 'x' is not a number"),
    (lambda fields: fields[:7] + ["nan"] + fields[8:], r"line 3, field 8 \(time of observation 1\): 'nan' is not finite"),
])
def test_corrupted_copies_fail_with_the_line_number(hostibejk, tmp_path, corrupt, message):
    lines = hostibejk.read_text().splitlines()
    lines[2] = " ".join(corrupt(lines[2].split()))
    broken = tmp_path / "broken.txt"
    broken.write_text("\n".join(lines) + "\n")
    with pytest.raises(ValueError, match=message):
        tj.read_history(broken)


def test_synthetic_round_trip_with_ragged_lines(tmp_path):
    text = ("a 1.5 2 3 45.25 100 1 1700000000 1 1700000060.5 -1\n"
            "b 0 0 0 0 0 0 1700000030 0\n")
    (tmp_path / "h.txt").write_text(text)
    history = tj.read_history(tmp_path / "h.txt")
    np.testing.assert_array_equal(history.mask, [[True, True], [True, False]])
    np.testing.assert_array_equal(history.times[0], [1700000000, 1700000060.5])
    tj.write_history(history, tmp_path / "out.txt")
    assert (tmp_path / "out.txt").read_text() == text


def test_writer_defaults_and_rejects_bad_ids(tmp_path):
    history = tj.History.from_events([[0.0, 1.0]], [[1, -1]])
    tj.write_history(history, tmp_path / "h.txt")
    assert (tmp_path / "h.txt").read_text() == "0 0 0 0 0 0 0 0 1 1 -1\n"
    named = tj.History.from_events([[0.0]], [[1]], ids=["has space"])
    with pytest.raises(ValueError, match=r"history.ids\[0\] = 'has space'"):
        tj.write_history(named, tmp_path / "bad.txt")
    assert not (tmp_path / "bad.txt").exists()
