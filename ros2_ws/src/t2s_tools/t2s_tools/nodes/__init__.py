"""The rclpy tools: recorder node, episode monitor, composed process."""
