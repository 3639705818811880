"""MambaVO: deep visual odometry and SLAM with a Rust-accelerated back-end."""

__version__ = "0.1.0"
