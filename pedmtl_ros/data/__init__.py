"""Datasets: PIE and JAAD readers, the synthetic mini-PIE world, and rosbag2 bags (no ROS)."""
