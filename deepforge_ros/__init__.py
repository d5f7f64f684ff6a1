"""DeepForge ROS: online microstructure control of three-stroke hot upsetting on ROS 2."""
