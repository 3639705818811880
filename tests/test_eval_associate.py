import numpy as np
import pytest

from mambavo.eval import Trajectory, associate, match_timestamps


def evo_reference(s1, s2, max_diff):
    """evo 1.38's matching_time_indices loop, transcribed for comparison."""
    i1, i2 = [], []
    if not np.all(np.diff(s2) >= 0):
        for a, t in enumerate(s1):
            d = np.abs(s2 - t)
            b = int(np.argmin(d))
            if d[b] <= max_diff:
                i1.append(a)
                i2.append(b)
        return i1, i2
    for a, t in enumerate(s1):
        if t < s2[0] - max_diff or t > s2[-1] + max_diff:
            continue
        b = min(int(np.searchsorted(s2, t, side="right")), len(s2) - 1)
        ub = s2[b] - t
        lb = t - s2[b - 1] if b > 0 else float("inf")
        if ub <= max_diff and ub < lb:
            best = b
        elif lb <= max_diff and lb <= ub:
            best = b - 1
        else:
            continue
        i1.append(a)
        i2.append(best)
    return i1, i2


@pytest.mark.parametrize("seed", range(20))
def test_matches_evo_loop(seed):
    rng = np.random.default_rng(seed)
    s2 = np.sort(rng.uniform(0, 10, rng.integers(5, 300)))
    if seed % 4 == 0:
        s2 = np.round(s2, 2)  # duplicates and exact ties
    s1 = rng.uniform(-0.5, 10.5, rng.integers(5, 300))
    if seed % 3 == 0:
        s1 = np.round(s1, 2)
    if seed % 5 == 0:
        rng.shuffle(s2)  # unsorted: evo's linear fallback
    md = [0.01, 0.02, 0.05][seed % 3]
    got = match_timestamps(s1, s2, md)
    want = evo_reference(s1, s2, md)
    assert got[0].tolist() == want[0] and got[1].tolist() == want[1]


def test_tie_prefers_the_earlier_stamp():
    i1, i2 = match_timestamps(np.array([1.5]), np.array([1.0, 2.0]), max_diff=0.5)
    assert i1.tolist() == [0] and i2.tolist() == [0]
    assert len(match_timestamps(np.array([]), np.array([1.0]))[0]) == 0


def traj(ts):
    ts = np.asarray(ts, float)
    m = np.tile(np.eye(4), (len(ts), 1, 1))
    m[:, 0, 3] = ts
    return Trajectory(m, ts)


def test_associate_matches_shorter_into_longer():
    gt = traj(np.arange(0, 1, 0.01))
    est = traj([0.101, 0.2, 0.3049, 0.9])
    g, e = associate(gt, est, max_diff=0.004)
    assert e.timestamps.tolist() == [0.101, 0.2, 0.9]
    assert np.allclose(g.timestamps, [0.10, 0.20, 0.90])
    # The offset is added to the estimate's stamps for the matching only.
    g2, e2 = associate(gt, traj([1.1005, 1.2]), max_diff=0.001, offset=-1.0)
    assert np.allclose(g2.timestamps, [0.10, 0.20]) and e2.timestamps.tolist() == [1.1005, 1.2]
    with pytest.raises(ValueError, match="no matching timestamps"):
        associate(gt, traj([5.0]))


def test_associate_without_timestamps():
    a = Trajectory(np.tile(np.eye(4), (3, 1, 1)))
    b = Trajectory(np.tile(np.eye(4), (4, 1, 1)))
    assert associate(a, a)[0] is a
    with pytest.raises(ValueError, match="different lengths"):
        associate(a, b)
