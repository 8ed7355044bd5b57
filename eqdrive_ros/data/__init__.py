"""ROS-free readers for Argoverse scenes and maps (numpy only)."""
