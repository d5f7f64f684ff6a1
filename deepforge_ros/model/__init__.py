"""The DeepForge soft sensor: surface contours + forging strategy -> the six 21 x 11 fields.

Plain Python + torch (no ROS): ``network`` (the paper's architecture), ``data`` (samples, split,
normalization, augmentation), ``checkpoint`` (one self-describing file), ``train``,
``evaluate`` and ``inference`` (``SoftSensor``, what the nodes and the MPC call), which predicts
with ``frozen`` (a float32 numpy copy of the trained network, for fast small batches).
"""
