"""The message types the DeepForge graph publishes and therefore records."""

RECORDED_TYPES: tuple[str, ...] = (
    "deepforge_msgs/msg/PressEvent",
    "deepforge_msgs/msg/SurfaceTemperature",
    "deepforge_msgs/msg/MicrostructureField",
    "deepforge_msgs/msg/WaitTimeCommand",
    "deepforge_msgs/msg/PartMeasurement",
    "deepforge_msgs/msg/GrainCorrection",
    "sensor_msgs/msg/Image",
    "sensor_msgs/msg/Temperature",
    "diagnostic_msgs/msg/DiagnosticArray",
    "rosgraph_msgs/msg/Clock",
)
