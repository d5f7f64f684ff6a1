"""ament_python package deepforge_ros: the DeepForge nodes, libraries and the plant."""

import runpy
from glob import glob
from pathlib import Path

from setuptools import find_packages, setup

PACKAGE = "deepforge_ros"

# Executables installed to lib/deepforge_ros, so `ros2 run deepforge_ros <name>` finds them; the
# table lives in the package (read without importing it) so the doctor and the tests share it.
EXECUTABLES = runpy.run_path(str(Path(__file__).parent / PACKAGE / "executables.py"))[
    "EXECUTABLES"
]

setup(
    name=PACKAGE,
    version="0.1.0",
    packages=find_packages(
        include=["deepforge_ros", "deepforge_ros.*", "sim_plant", "sim_plant.*"]
    ),
    package_data={PACKAGE: ["config/*.yaml", "config/*.xml", "models/*.pt", "models/*.md"]},
    data_files=[
        ("share/ament_index/resource_index/packages", [f"resource/{PACKAGE}"]),
        (f"share/{PACKAGE}", ["package.xml"]),
        (f"share/{PACKAGE}/config", glob("deepforge_ros/config/*.yaml")
         + glob("deepforge_ros/config/*.xml")),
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
