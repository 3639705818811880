"""Every figure of the table in ../shared/data/README.md (evo 1.38.1 output), through the
Python API and through the ``mambavo eval`` command; and, where evo is installed, all the
statistics against evo itself at full precision."""

import argparse
import json

import pytest

from conftest_data import shared_path
from mambavo.eval import ate, read_trajectory, rpe
from mambavo.eval import cli

# (evo command, metric, format, reference, estimate, options, pairs, printed RMSE)
TABLE = [
    ("evo_ape kitti KITTI_00_gt.txt KITTI_00_ORB.txt -a", "ate", "kitti",
     "KITTI_00_gt.txt", "KITTI_00_ORB.txt", dict(align="se3"), 4541, 1.303450),
    ("evo_ape kitti KITTI_00_gt.txt KITTI_00_SPTAM.txt -a", "ate", "kitti",
     "KITTI_00_gt.txt", "KITTI_00_SPTAM.txt", dict(align="se3"), 4541, 3.738488),
    ("evo_ape kitti KITTI_00_gt.txt KITTI_00_ORB.txt -as", "ate", "kitti",
     "KITTI_00_gt.txt", "KITTI_00_ORB.txt", dict(align="sim3"), 4541, 0.937709),
    ("evo_ape kitti KITTI_00_gt.txt KITTI_00_ORB.txt", "ate", "kitti",
     "KITTI_00_gt.txt", "KITTI_00_ORB.txt", dict(align="none"), 4541, 7.790289),
    ("evo_ape kitti KITTI_00_gt.txt KITTI_00_ORB.txt -a -r angle_deg", "ate", "kitti",
     "KITTI_00_gt.txt", "KITTI_00_ORB.txt", dict(align="se3", relation="angle_deg"), 4541,
     0.756301),
    ("evo_rpe kitti KITTI_00_gt.txt KITTI_00_ORB.txt", "rpe", "kitti",
     "KITTI_00_gt.txt", "KITTI_00_ORB.txt", dict(), 4540, 0.028120),
    ("evo_rpe kitti KITTI_00_gt.txt KITTI_00_ORB.txt -d 10 -u m", "rpe", "kitti",
     "KITTI_00_gt.txt", "KITTI_00_ORB.txt", dict(delta=10, delta_unit="m"), 354, 0.236763),
    ("evo_ape tum freiburg1_xyz-groundtruth.txt freiburg1_xyz-rgbdslam.txt -a", "ate", "tum",
     "freiburg1_xyz-groundtruth.txt", "freiburg1_xyz-rgbdslam.txt", dict(align="se3"), 785,
     0.013470),
    ("evo_ape tum freiburg1_xyz-groundtruth.txt freiburg1_xyz-rgbdslam.txt -as", "ate", "tum",
     "freiburg1_xyz-groundtruth.txt", "freiburg1_xyz-rgbdslam.txt", dict(align="sim3"), 785,
     0.013389),
    ("evo_rpe tum freiburg1_xyz-groundtruth.txt freiburg1_xyz-rgbdslam.txt", "rpe", "tum",
     "freiburg1_xyz-groundtruth.txt", "freiburg1_xyz-rgbdslam.txt", dict(), 784, 0.005764),
    ("evo_ape tum freiburg1_xyz-groundtruth.txt freiburg1_xyz-ORB_kf_mono.txt -as", "ate",
     "tum", "freiburg1_xyz-groundtruth.txt", "freiburg1_xyz-ORB_kf_mono.txt",
     dict(align="sim3"), 32, 0.009755),
    ("evo_ape tum fr2_desk_groundtruth.txt fr2_desk_ORB.txt -a", "ate", "tum",
     "fr2_desk_groundtruth.txt", "fr2_desk_ORB.txt", dict(align="se3"), 2174, 0.008119),
    ("evo_ape tum fr2_desk_groundtruth.txt fr2_desk_ORB_kf_mono.txt -as", "ate", "tum",
     "fr2_desk_groundtruth.txt", "fr2_desk_ORB_kf_mono.txt", dict(align="sim3"), 118,
     0.007729),
    ("evo_ape euroc V102_groundtruth.csv V102.txt -a", "ate", "euroc",
     "V102_groundtruth.csv", "V102.txt", dict(align="se3"), 798, 0.091727),
    ("evo_ape tum pr746_V101/V101_gt.txt pr746_V101/V101_openvins.txt -a", "ate", "tum",
     "pr746_V101/V101_gt.txt", "pr746_V101/V101_openvins.txt", dict(align="se3"), 2760,
     0.052102),
]
IDS = [row[0] for row in TABLE]


def load(fmt, ref, est):
    d = shared_path("trajectories")
    gt = read_trajectory(d / ref, fmt)
    # As evo's "euroc" sub-command: the reference is the EuRoC csv, the estimate TUM.
    est_t = read_trajectory(d / est, "tum" if fmt == "euroc" else fmt)
    return gt, est_t


def compute(metric, fmt, ref, est, opts):
    gt, est_t = load(fmt, ref, est)
    return (ate if metric == "ate" else rpe)(gt, est_t, **opts)


def agrees(value, printed):
    # The table prints 6 decimals: agreement to that precision and 1e-6 relative to it,
    # whichever is looser for the number at hand.
    return abs(value - printed) <= max(5e-7 + 1e-12, 1e-6 * abs(printed))


@pytest.mark.parametrize("row", TABLE, ids=IDS)
def test_python_api_reproduces_table(row):
    _, metric, fmt, ref, est, opts, pairs, printed = row
    r = compute(metric, fmt, ref, est, opts)
    assert r.num_pairs == pairs
    assert agrees(r.rmse, printed), f"{r.rmse!r} vs {printed}"


def cli_report(fmt, ref, est, align, delta=1, unit="frames", capsys=None):
    d = shared_path("trajectories")
    parser = argparse.ArgumentParser()
    cli.add_arguments(parser)
    args = parser.parse_args([str(d / ref), str(d / est), "--format", fmt, "--align", align,
                              "--rpe-delta", str(delta), "--rpe-unit", unit, "--json"])
    assert cli.run(args) == 0
    return json.loads(capsys.readouterr().out)


@pytest.mark.parametrize("row", TABLE, ids=IDS)
def test_cli_reproduces_table(row, capsys):
    _, metric, fmt, ref, est, opts, pairs, printed = row
    rep = cli_report(fmt, ref, est, opts.get("align", "none"), opts.get("delta", 1),
                     opts.get("delta_unit", "frames"), capsys)
    if metric == "ate":
        key = "rotation" if opts.get("relation") == "angle_deg" else "translation"
        stats, n = rep["ate"][key], rep["pairs"]
    else:
        stats, n = rep["rpe"]["translation"], rep["rpe"]["pairs"]
    assert n == pairs and stats["count"] == pairs
    assert agrees(stats["rmse"], printed)


@pytest.mark.parametrize("row", TABLE, ids=IDS)
def test_all_statistics_match_evo(row):
    """Cross-check against evo itself (a dev dependency; our code never imports it)."""
    evo = pytest.importorskip("evo")
    from evo.core import sync
    from evo.core.metrics import PoseRelation, Unit
    from evo.core.trajectory import PoseTrajectory3D
    from evo.main_ape import ape as evo_ape
    from evo.main_rpe import rpe as evo_rpe
    from evo.tools import file_interface as fi

    assert evo.__version__.lstrip("v").startswith("1.")
    _, metric, fmt, ref, est, opts, pairs, _ = row
    d = shared_path("trajectories")
    readers = {"tum": fi.read_tum_trajectory_file, "kitti": fi.read_kitti_poses_file,
               "euroc": fi.read_euroc_csv_trajectory}
    g = readers[fmt](str(d / ref))
    e = (fi.read_tum_trajectory_file if fmt == "euroc" else readers[fmt])(str(d / est))
    if isinstance(g, PoseTrajectory3D):
        g, e = sync.associate_trajectories(g, e, max_diff=0.01)
    align = opts.get("align", "none")
    rel = (PoseRelation.rotation_angle_deg if opts.get("relation") == "angle_deg"
           else PoseRelation.translation_part)
    kw = dict(align=align != "none", correct_scale=align == "sim3")
    if metric == "ate":
        res = evo_ape(g, e, rel, **kw)
    else:
        res = evo_rpe(g, e, rel, delta=opts.get("delta", 1),
                      delta_unit=Unit.meters if opts.get("delta_unit") == "m" else Unit.frames,
                      **kw)
    ours = compute(metric, fmt, ref, est, opts)
    assert len(res.np_arrays["error_array"]) == ours.num_pairs
    for key in ("rmse", "mean", "median", "std", "max"):
        assert getattr(ours, key) == pytest.approx(res.stats[key], rel=1e-9), key
