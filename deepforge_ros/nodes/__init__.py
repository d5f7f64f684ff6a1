"""ROS 2 nodes of DeepForge: thin rclpy adapters over the libraries in ``deepforge_ros.graph``,
``deepforge_ros.model``, ``deepforge_ros.control`` and ``sim_plant`` (its node lives there)."""
