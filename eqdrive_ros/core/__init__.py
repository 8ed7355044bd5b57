"""The ROS-free core shared by training, evaluation and the node (numpy only)."""
