"""The DeepForge ROS 2 graph as plain Python: the topic contract and the per-node logic.

Nothing here imports rclpy: the nodes in ``deepforge_ros.nodes`` (and ``sim_plant.plant_node``)
are thin adapters over these classes, and offline tools (replay --rerun, tests) drive the same
classes with recorded messages.
"""
