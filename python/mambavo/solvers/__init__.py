"""Numpy front of the Rust solvers: bundle adjustment, PnP-RANSAC, two-view geometry."""

from mambavo.solvers.bundle import BundleAdjustmentResult, EdgeJacobians, bundle_adjust

__all__ = ["BundleAdjustmentResult", "EdgeJacobians", "bundle_adjust"]
from mambavo.solvers.geometric import (  # geometric solvers (issue 4)
    PnPResult,
    RelativePoseResult,
    TriangulationResult,
    pnp_ransac,
    relative_pose,
    triangulate,
)

__all__ += ["PnPResult", "RelativePoseResult", "TriangulationResult", "pnp_ransac", "relative_pose", "triangulate"]
from mambavo.solvers.posegraph import (  # pose-graph optimiser (issue 9)
    G2oGraph,
    PoseGraphResult,
    optimize_pose_graph,
    pose_graph_cost,
    read_g2o,
    write_g2o,
)

__all__ += ["G2oGraph", "PoseGraphResult", "optimize_pose_graph", "pose_graph_cost", "read_g2o", "write_g2o"]
