"""ROS 2 nodes of DeepForge: thin rclpy adapters over the libraries.

The libraries are ``deepforge_ros.graph``, ``deepforge_ros.model``, ``deepforge_ros.control``
and ``sim_plant`` (the plant's node lives there).
"""
