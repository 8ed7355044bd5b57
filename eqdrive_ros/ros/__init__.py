"""Thin ROS 2 adapters (rclpy): the node, its message encoders, the client decoder."""
