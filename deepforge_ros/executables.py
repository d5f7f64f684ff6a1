"""The executables of package deepforge_ros, in the single table everything reads.

setup.py reads it (console scripts installed to lib/deepforge_ros, where `ros2 run deepforge_ros
<name>` looks), and so do the doctor and the tests. Plain data, importable without ROS.
"""

EXECUTABLES: dict[str, str] = {
    "deepforge": "deepforge_ros.cli:main",
    "plant_node": "sim_plant.plant_node:main",
    "soft_sensor_node": "deepforge_ros.nodes.soft_sensor_node:main",
    "mpc_node": "deepforge_ros.nodes.mpc_node:main",
    "recorder_node": "deepforge_ros.nodes.recorder_node:main",
}
