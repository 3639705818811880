"""Trajectory evaluation: file formats, association, ATE/RPE as evo computes them, plots.

Example::

    from mambavo.eval import ate, rpe, read_trajectory
    r = ate("groundtruth.txt", "estimate.txt", align="sim3")
    print(r.rmse, r.num_pairs)
"""

from .associate import associate, match_timestamps
from .io import (FORMATS, detect_trajectory_format, read_euroc, read_kitti, read_table,
                 read_trajectory, read_tum, write_euroc, write_kitti, write_trajectory,
                 write_tum)
from .metrics import (ALIGNMENTS, RELATIONS, Alignment, APEResult, ErrorStats, RPEResult,
                      align_trajectory, ate, rpe)
from .trajectory import Trajectory
from .transforms import (matrices_to_poses, matrix_to_quat, orthonormalize, poses_to_matrices,
                         quat_to_matrix, rotation_angle, se3_inverse, umeyama)

__all__ = [
    "Trajectory", "read_trajectory", "read_tum", "read_kitti", "read_euroc", "read_table",
    "write_trajectory", "write_tum", "write_kitti", "write_euroc", "detect_trajectory_format",
    "FORMATS", "associate", "match_timestamps", "ate", "rpe", "align_trajectory",
    "APEResult", "RPEResult", "ErrorStats", "Alignment", "RELATIONS", "ALIGNMENTS",
    "quat_to_matrix", "matrix_to_quat", "poses_to_matrices", "matrices_to_poses",
    "se3_inverse", "orthonormalize", "rotation_angle", "umeyama",
]
