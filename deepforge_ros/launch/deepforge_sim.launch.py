"""The press cell on Jazzy: `ros2 launch deepforge_ros deepforge_sim.launch.py`.

The same graph as `deepforge run` (one process per node, recorded), from the same parameter
file (share/deepforge_ros/config/deepforge.yaml). Arguments:
  namespace:=press1  scenario:=paper  cycles:=1  mode:=realtime  real_time_factor:=10.0
  record:=true  params_file:=<yaml overriding the defaults>
  simulate:=true     false: no plant node, a real press cell publishes the events and frames
  use_sim_time:=<simulate>   the soft sensor and the MPC follow /clock (the plant's sim time);
                     by default true with the simulated plant and false on a real cell (which
                     publishes no /clock: nodes on sim time would wait for it forever)
  camera_topic:=ir_camera/image   the IR camera's topic, for every node that uses it (the
                     soft sensor, the recorder, and the simulated camera of the plant), e.g.
                     camera_topic:=/thermal_camera/image_raw
"""

import os

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument
from launch.conditions import IfCondition
from launch.substitutions import LaunchConfiguration, PythonExpression
from launch_ros.actions import Node
from launch_ros.parameter_descriptions import ParameterValue


def generate_launch_description() -> LaunchDescription:
    """The simulated cell of one press: the plant, soft sensor, MPC and recorder nodes."""
    defaults = os.path.join(get_package_share_directory("deepforge_ros"), "config",
                            "deepforge.yaml")
    ns = LaunchConfiguration("namespace")
    params = [defaults, LaunchConfiguration("params_file")]
    sim_time = {"use_sim_time": ParameterValue(LaunchConfiguration("use_sim_time"),
                                               value_type=bool)}
    camera = [("ir_camera/image", LaunchConfiguration("camera_topic"))]
    arguments = [
        DeclareLaunchArgument("namespace", default_value="press1"),
        DeclareLaunchArgument("scenario", default_value="paper"),
        DeclareLaunchArgument("cycles", default_value="1"),
        DeclareLaunchArgument("mode", default_value="realtime"),
        DeclareLaunchArgument("real_time_factor", default_value="10.0"),
        DeclareLaunchArgument("record", default_value="true"),
        DeclareLaunchArgument("simulate", default_value="true",
                              description="false: no plant node (a real cell publishes)"),
        DeclareLaunchArgument("use_sim_time", default_value=LaunchConfiguration("simulate"),
                              description="soft sensor and MPC on /clock (default: simulate)"),
        DeclareLaunchArgument("camera_topic", default_value="ir_camera/image",
                              description="the IR camera's topic (plant, soft sensor, recorder)"),
        DeclareLaunchArgument("params_file", default_value=defaults),
    ]
    plant = Node(
        package="deepforge_ros", executable="plant_node", name="plant", namespace=ns,
        parameters=[*params, {"scenario": LaunchConfiguration("scenario"),
                              "cycles": PythonExpression(["int(", LaunchConfiguration("cycles"),
                                                          ")"]),
                              "mode": LaunchConfiguration("mode"),
                              "real_time_factor": PythonExpression(
                                  ["float(", LaunchConfiguration("real_time_factor"), ")"])}],
        remappings=camera,  # the simulated camera publishes where a real one would
        condition=IfCondition(LaunchConfiguration("simulate")), output="screen")
    soft_sensor = Node(
        package="deepforge_ros", executable="soft_sensor_node", name="soft_sensor",
        namespace=ns, parameters=[*params, sim_time],
        remappings=camera, output="screen")
    mpc = Node(package="deepforge_ros", executable="mpc_node", name="mpc", namespace=ns,
               parameters=[*params, sim_time], output="screen")
    recorder = Node(package="deepforge_ros", executable="recorder_node", name="recorder",
                    namespace=ns, parameters=params, remappings=camera, output="screen",
                    condition=IfCondition(LaunchConfiguration("record")))
    return LaunchDescription([*arguments, recorder, mpc, soft_sensor, plant])
