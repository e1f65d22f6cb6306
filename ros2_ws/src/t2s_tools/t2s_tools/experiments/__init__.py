"""The paper's experiments: tables as data, the ROS-free reference loop, re-flying a log."""
