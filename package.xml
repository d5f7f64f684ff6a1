<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>deepforge_ros</name>
  <version>0.1.0</version>
  <description>
    DeepForge: an online microstructure controller for three-stroke hot upsetting. A
    finite-element press-cell plant with an IR camera, a 1D-CNN + GRU soft sensor that predicts
    the workpiece's temperature, displacement, strain, recrystallization and grain-size fields
    from surface temperatures, and a model-predictive controller of the wait times, as ROS 2 nodes.
  </description>
  <maintainer email="dev@deepforge.invalid">DeepForge ROS developers</maintainer>
  <license>Apache-2.0</license>

  <depend>rclpy</depend>
  <depend>deepforge_msgs</depend>
  <depend>std_msgs</depend>
  <depend>sensor_msgs</depend>
  <depend>diagnostic_msgs</depend>
  <depend>rosgraph_msgs</depend>
  <depend>builtin_interfaces</depend>

  <exec_depend>ament_index_python</exec_depend>
  <exec_depend>rmw_implementation</exec_depend>
  <exec_depend>launch</exec_depend>
  <exec_depend>launch_ros</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-scipy</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <exec_depend>python3-matplotlib</exec_depend>
  <exec_depend>python3-tqdm</exec_depend>
  <exec_depend>python3-cryptography</exec_depend>
  <!-- Only keys that rosdep's rosdistro/rosdep/python.yaml defines are declared (checked against
       ros/rosdistro). It defines none for torch (python3-pytorch-pip survives only as an
       end-of-life migration alias), mcap, mcap-ros2-support or rosbags: those come from
       requirements-base.txt (pip install -r requirements-base.txt), pinned there. -->

  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
