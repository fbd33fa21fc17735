"""ROS logs without ROS: bags in (ingest), results out (export); messages is the one converter."""
