import numpy as np
import pytest

from mambavo.eval import (Trajectory, detect_trajectory_format, read_euroc, read_kitti,
                          read_table, read_trajectory, read_tum, write_euroc, write_kitti,
                          write_trajectory, write_tum)


def make_traj(n=30, seed=0, stamps=True):
    rng = np.random.default_rng(seed)
    poses = np.concatenate([rng.normal(size=(n, 3)), rng.normal(size=(n, 4))], 1)
    ts = 1000.0 + np.cumsum(rng.uniform(0.02, 0.05, n)) if stamps else None
    return Trajectory.from_poses(poses, ts)


@pytest.mark.parametrize("fmt", ["tum", "kitti", "euroc"])
def test_write_read_round_trip(tmp_path, fmt):
    traj = make_traj()
    path = tmp_path / f"traj.{fmt}"
    write_trajectory(path, traj, fmt)
    assert detect_trajectory_format(path) == fmt
    back = read_trajectory(path)
    assert np.allclose(back.matrices, traj.matrices, atol=1e-12)
    if fmt == "tum":
        assert np.array_equal(back.timestamps, traj.timestamps)
    elif fmt == "euroc":  # nanosecond integers
        assert np.allclose(back.timestamps, traj.timestamps, atol=1e-6)
    else:
        assert back.timestamps is None


def test_tum_comments_blank_lines_and_bom(tmp_path):
    p = tmp_path / "t.txt"
    p.write_bytes("\ufeff# header\n\n1.0 1 2 3 0 0 0 1\n# mid comment\n2.0 4 5 6 0 0 1 0\n"
                  .encode("utf-8"))
    t = read_tum(p)
    assert len(t) == 2 and np.allclose(t.positions[1], [4, 5, 6])
    assert np.allclose(t.rotations[1], np.diag([-1, -1, 1]))


def test_tum_malformed_line_names_file_and_line(tmp_path):
    p = tmp_path / "bad.txt"
    p.write_text("# c\n1.0 0 0 0 0 0 0 1\n2.0 0 0 0 0 0 1\n")
    with pytest.raises(ValueError, match=r"bad\.txt:3: malformed TUM pose line"):
        read_tum(p)
    p.write_text("1.0 0 0 0 0 0 0 1\n2.0 0 0 x 0 0 0 1\n")
    with pytest.raises(ValueError, match=r"bad\.txt:2: .*non-numeric"):
        read_tum(p)
    p.write_text("1.0 0 0 0 0 0 0 1\n2.0 0 0 0 0 0 0 0\n")
    with pytest.raises(ValueError, match=r"bad\.txt:2: .*zero quaternion"):
        read_tum(p)
    p.write_text("1.0 0 0 0 0 0 0 1\n2.0 0 0 nan 0 0 0 1\n")
    with pytest.raises(ValueError, match=r"bad\.txt:2: .*non-finite"):
        read_tum(p)
    p.write_text("# only comments\n")
    with pytest.raises(ValueError, match="no data rows"):
        read_tum(p)


def test_timestamp_order(tmp_path):
    p = tmp_path / "t.txt"
    # Duplicates occur in real TUM/EuRoC files and are accepted, as evo does.
    p.write_text("1.0 0 0 0 0 0 0 1\n1.0 0 0 0 0 0 0 1\n2.0 0 0 0 0 0 0 1\n")
    assert len(read_tum(p)) == 3
    p.write_text("1.0 0 0 0 0 0 0 1\n3.0 0 0 0 0 0 0 1\n2.0 0 0 0 0 0 0 1\n")
    with pytest.raises(ValueError, match=r"t\.txt:3: timestamps not increasing"):
        read_tum(p)
    assert len(read_tum(p, allow_unsorted=True)) == 3


def test_kitti_keeps_matrices_as_stored(tmp_path):
    p = tmp_path / "k.txt"
    p.write_text("1 0 0 1  0 0.9999999 0 2  0 0 1 3\n")
    t = read_kitti(p)
    assert t.matrices[0, 1, 1] == 0.9999999 and np.allclose(t.positions, [[1, 2, 3]])
    p.write_text("1 0 0 1 0 1 0 2 0 0 1\n")
    with pytest.raises(ValueError, match=r"k\.txt:1: malformed KITTI pose line: expected 12"):
        read_kitti(p)


def test_euroc_columns_and_nanoseconds(tmp_path):
    p = tmp_path / "gt.csv"
    p.write_text("#timestamp, p_x, p_y, p_z, q_w, q_x, q_y, q_z, v_x\n"
                 "1403715524907143168,1,2,3,0,0,0,1,9\n"
                 "1403715524912143104,1,2,3,1,0,0,0,9\n")
    t = read_euroc(p)
    assert t.timestamps[0] == 1403715524907143168 / 1e9
    assert np.allclose(t.rotations[0], np.diag([-1, -1, 1]))  # q = (w=0, z=1)
    assert np.allclose(t.rotations[1], np.eye(3))
    p.write_text("1,2,3\n")
    with pytest.raises(ValueError, match=r"gt\.csv:1: .*at least 8"):
        read_euroc(p)


def test_missing_file_and_unknown_format(tmp_path):
    with pytest.raises(FileNotFoundError, match="nope.txt"):
        read_tum(tmp_path / "nope.txt")
    p = tmp_path / "w.txt"
    p.write_text("1 2 3\n")
    with pytest.raises(ValueError, match=r"w\.txt:1: cannot tell"):
        read_trajectory(p)
    with pytest.raises(ValueError, match="unknown trajectory format"):
        read_trajectory(p, "g2o")


def test_writers_need_timestamps(tmp_path):
    t = make_traj(stamps=False)
    with pytest.raises(ValueError):
        write_tum(tmp_path / "a.txt", t)
    with pytest.raises(ValueError):
        write_euroc(tmp_path / "a.csv", t)
    write_kitti(tmp_path / "a.kitti", t)
    assert len(read_kitti(tmp_path / "a.kitti")) == len(t)


def test_read_table_line_numbers(tmp_path):
    p = tmp_path / "x.txt"
    p.write_text("# c\n1 2\n\n3 4\n")
    vals, lines = read_table(p)
    assert vals.tolist() == [[1, 2], [3, 4]] and lines.tolist() == [2, 4]
    p.write_text("1 2\n3 4 5\n")
    with pytest.raises(ValueError, match=r"x\.txt:2:"):
        read_table(p)


def test_trajectory_validation_and_helpers():
    t = make_traj(5)
    assert len(t[1:3]) == 2 and len(t[0]) == 1
    assert t.distances[0] == 0 and t.path_length == pytest.approx(t.distances[-1])
    assert "5 poses" in repr(t)
    with pytest.raises(ValueError):
        Trajectory(np.zeros((0, 4, 4)))
    with pytest.raises(ValueError):
        Trajectory(np.tile(np.eye(4), (3, 1, 1)), timestamps=[1, 2])
    with pytest.raises(ValueError):
        t.matrices[0, 0, 0] = 2.0  # read-only
