"""The ``sbip`` command line: its commands, shared flags and the ROS 2-like bus tools."""
