"""Thin rclpy adapters shared by the nodes: QoS profiles, message conversions, parameters."""
