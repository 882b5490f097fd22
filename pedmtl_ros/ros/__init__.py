"""The ROS 2 side: message conversions and the detector node (the only rclpy importers)."""
