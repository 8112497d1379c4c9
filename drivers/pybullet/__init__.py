"""pybullet."""
