"""rosbag2-layout MCAP I/O (ROS-free): writing, reading, message definitions, the recording session."""
