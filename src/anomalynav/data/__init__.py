"""On-disk formats: ANNA patch folders (and, later, sorties and ROS bags)."""
