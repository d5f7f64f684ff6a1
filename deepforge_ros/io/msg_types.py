"""The generated Python class of a message type named ``pkg/msg/Type``.

rclpy needs the class for a publisher or subscription, even one that moves raw CDR bytes.
"""

from __future__ import annotations

import importlib
from typing import Any

from deepforge_ros.io.msgdefs import normalize_type_name


def message_class(type_name: str) -> Any:
    """``sensor_msgs/msg/Image`` -> ``sensor_msgs.msg.Image``; LookupError if not installed."""
    package, name = normalize_type_name(type_name).split("/msg/")
    try:
        return getattr(importlib.import_module(f"{package}.msg"), name)
    except (ImportError, AttributeError):
        raise LookupError(f"message type {type_name} is not installed ({package}.msg.{name} "
                          "does not import; source env.sh or the workspace that builds it)"
                          ) from None
