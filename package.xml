<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>eqdrive_ros</name>
  <version>0.1.0</version>
  <description>
    EqDrive multi-agent motion forecasting for ROS 2 Jazzy: an rclpy node that buffers
    tracked agents and lane centerlines and publishes six probable 3 s trajectories per
    agent, plus tools to train and evaluate the model and to replay Argoverse scenes as
    MCAP bags.
  </description>
  <maintainer email="maintainers@eqdrive-ros.invalid">eqdrive_ros maintainers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
  <exec_depend>nav_msgs</exec_depend>
  <exec_depend>visualization_msgs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>rosgraph_msgs</exec_depend>
  <exec_depend>lifecycle_msgs</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <!-- map_server: Lanelet2 maps (a pip install gets the lanelet2 wheel from requirements.txt) -->
  <exec_depend>lanelet2_python</exec_depend>

  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
