"""Dive and estimate I/O: ROS 2 MCAP files and TUM trajectories."""
