"""Numpy front of the Rust solvers: bundle adjustment, PnP-RANSAC, two-view geometry."""

from mambavo.solvers.bundle import BundleAdjustmentResult, EdgeJacobians, bundle_adjust

__all__ = ["BundleAdjustmentResult", "EdgeJacobians", "bundle_adjust"]
