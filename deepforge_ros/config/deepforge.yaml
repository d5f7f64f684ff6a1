# Default parameters of the DeepForge nodes (ROS 2 parameter file; the nodes read their
# defaults from here, and `--ros-args --params-file` with the same layout overrides them).
# `/**/<node>` matches the node in any namespace (one namespace per press).

/**/recorder:
  ros__parameters:
    output_dir: ""            # "" = bags/<run-id> below the working directory
    flush_period_s: 1.0       # a killed recorder loses at most this much (one chunk)
