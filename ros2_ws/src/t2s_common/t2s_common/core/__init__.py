"""ROS-free core of the T2S-MPC stack. Nothing under this package imports rclpy."""
