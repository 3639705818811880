"""The odometry on the real development sequences in ../shared/data/sequences (skipped
when absent): the default configuration places every frame, within the issue's ATE
bounds (Sim(3) alignment, all frames)."""

from __future__ import annotations

import numpy as np
import pytest

from conftest_data import shared_path
from mambavo.data import load_sequence
from mambavo.eval import ate
from mambavo.odometry import Odometry

# (folder, ATE bound in metres: 2 % / 1 % / 2 % of the path, as the issue asks)
SEQUENCES = [
    ("tartanair_189", 0.29),
    ("kitti06_0000-0050", 0.60),
    ("hololens_000", 0.61),
]


@pytest.mark.parametrize("name,bound", SEQUENCES)
def test_default_config_places_every_frame_within_the_ate_bound(name, bound):
    seq = load_sequence(shared_path("sequences", name))
    odo = Odometry(camera=seq.camera)
    for frame in seq:
        r = odo.track(frame.image, frame.timestamp)
        assert np.all(np.isfinite(r.pose))
    res = odo.finish()
    assert len(res.trajectory) == len(seq)
    assert res.placed.all(), [f"{f.index}: {f.reason}" for f in res.not_placed]
    a = ate(seq.ground_truth, res.trajectory, align="sim3")
    assert a.num_pairs == len(seq)
    assert a.rmse <= bound, f"{name}: ATE {a.rmse:.3f} m > {bound} m"
