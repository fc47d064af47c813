"""Live mode: robot topics as they arrive (ROS 2 over Zenoh), not from a finished bag."""
