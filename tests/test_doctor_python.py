"""deepforge doctor's Python check: 3.11 for the PyPI wheels, a system Jazzy's own Python
(3.12 on Ubuntu 24.04) when its rclpy comes from outside this environment."""

from __future__ import annotations

import sys

from deepforge_ros.doctor import FAIL, OK, check_python


def test_python_311_is_what_the_wheels_need() -> None:
    assert check_python((3, 11, 7)).status == OK


def test_another_python_passes_only_with_a_system_ros_rclpy() -> None:
    system = check_python((3, 12, 3), "/opt/ros/jazzy/lib/python3.12/site-packages/rclpy/"
                          "__init__.py")
    assert system.status == OK and "system ROS 2's rclpy" in system.detail
    wheels = check_python((3, 12, 3), f"{sys.prefix}/lib/python3.12/site-packages/rclpy/"
                          "__init__.py")
    assert wheels.status == FAIL and "need Python 3.11" in wheels.fix
    assert check_python((3, 12, 3), "").status == FAIL  # no rclpy at all
