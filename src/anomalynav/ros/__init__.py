"""ROS logs without ROS: bags in (ingest) and results out (export); messages is the one converter."""
