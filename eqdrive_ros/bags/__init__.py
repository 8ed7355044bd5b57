"""rosbag2 MCAP bags of Argoverse scenes: convert, read, replay offline, score, plot.

ROS-free (``rosbags`` writes and reads the bags); the DDS player lives in
``eqdrive_ros.ros.player``. The command line is ``eqdrive-bag`` (``bags/cli.py``).
"""
