"""ROS 2 nodes: thin adapters around the plant, profiles and controllers (one node per file)."""
