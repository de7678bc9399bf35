"""ROS 2 nodes of preterm-lung-sim."""
