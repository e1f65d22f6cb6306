"""Running the stack: node processes on a private ROS domain."""
