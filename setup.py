"""ament_python package deepforge_ros: the DeepForge nodes, libraries and the plant."""

import os
import runpy
import sys
from glob import glob
from pathlib import Path

from setuptools import find_packages, setup

PACKAGE = "deepforge_ros"

# Executables installed to lib/deepforge_ros, so `ros2 run deepforge_ros <name>` finds them; the
# table lives in the package (read without importing it) so the doctor and the tests share it.
EXECUTABLES = runpy.run_path(str(Path(__file__).parent / PACKAGE / "executables.py"))[
    "EXECUTABLES"
]

# deepforge_ros needs the interface package deepforge_msgs (msg_schemas/, nested in this
# repository). colcon's crawl stops at the package at the repository root, so a plain
# `colcon build` builds deepforge_ros alone and every node fails later with "cannot load
# deepforge_msgs": refuse to build or install without it. DEEPFORGE_SKIP_MSGS_CHECK=1 skips the
# check (a Python-only use of the libraries, without the nodes).
MSGS_PACKAGE = "deepforge_msgs"
BUILD_COMMANDS = {"build", "build_py", "install", "develop", "bdist_wheel"}


def msgs_prefix() -> str | None:
    """The AMENT_PREFIX_PATH entry that has deepforge_msgs registered, if any."""
    for prefix in filter(None, os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep)):
        marker = Path(prefix) / "share" / "ament_index" / "resource_index" / "packages"
        if (marker / MSGS_PACKAGE).is_file():
            return prefix
    return None


if (BUILD_COMMANDS & set(sys.argv[1:]) and os.environ.get("DEEPFORGE_SKIP_MSGS_CHECK") != "1"
        and msgs_prefix() is None):
    here = Path(__file__).resolve().parent
    sys.exit(
        f"error: {PACKAGE} needs {MSGS_PACKAGE}, which is in no AMENT_PREFIX_PATH prefix.\n"
        f"  colcon stops at the package at the repository root and does not find "
        f"{here / 'msg_schemas'}; build both packages:\n"
        f"    colcon build --paths {here / 'msg_schemas'} {here} --symlink-install\n"
        f"  (or, in this checkout without ROS installed: make setup)")

setup(
    name=PACKAGE,
    version="0.1.0",
    packages=find_packages(
        include=["deepforge_ros", "deepforge_ros.*", "sim_plant", "sim_plant.*"]
    ),
    package_data={PACKAGE: ["config/*.yaml", "config/*.xml", "config/*.json", "models/*.pt",
                            "models/*.onnx", "models/*.md"],
                  "sim_plant": ["data/*.npz"]},
    data_files=[
        ("share/ament_index/resource_index/packages", [f"resource/{PACKAGE}"]),
        (f"share/{PACKAGE}", ["package.xml"]),
        (f"share/{PACKAGE}/config", glob("deepforge_ros/config/*.yaml")
         + glob("deepforge_ros/config/*.xml") + glob("deepforge_ros/config/*.json")),
        (f"share/{PACKAGE}/launch", glob("deepforge_ros/launch/*.launch.py")),
        (f"share/{PACKAGE}/models", glob("deepforge_ros/models/*")),
    ],
    install_requires=["setuptools"],
    zip_safe=True,
    maintainer="DeepForge ROS developers",
    maintainer_email="dev@deepforge.invalid",
    description="Online microstructure control of hot forging with a soft sensor and MPC.",
    license="Apache-2.0",
    entry_points={
        "console_scripts": [f"{name} = {target}" for name, target in EXECUTABLES.items()],
    },
)
