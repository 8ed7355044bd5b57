# Parameters of the eqdrive_predictor node (ros2 run eqdrive_ros predictor --ros-args
# --params-file config/predictor.yaml). Filled in by the node issue (#4).
eqdrive_predictor:
  ros__parameters:
    frame_id: map
