"""Recording I/O: the stream contract, ROS2 bags, sessions, the recorder, device adapters, info."""
