"""Learned monocular visual odometry with structure and semantics (struct2depth)."""

__version__ = "0.1.0"
