"""MambaVO: deep visual odometry and SLAM with a Rust-accelerated back-end."""

__version__ = "0.1.0"


def __getattr__(name):
    # `mambavo.Odometry` / `mambavo.Config` without importing the tracker with the package
    # (keeps `mambavo --help` fast).
    if name == "Odometry":
        from mambavo.odometry import Odometry

        return Odometry
    if name == "Config":
        from mambavo.config import Config

        return Config
    raise AttributeError(f"module 'mambavo' has no attribute {name!r}")
