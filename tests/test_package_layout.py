"""The package as ROS tools see it: `ros2 run` resolution, installed files, and the doctor."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from ament_index_python.packages import get_package_prefix, get_package_share_directory

from deepforge_ros.executables import EXECUTABLES

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = "deepforge_ros"


def ros2_run_path(package: str, executable: str) -> Path:
    """What `ros2 run PKG EXE` executes: <ament prefix of PKG>/lib/PKG/EXE (ros2run's rule)."""
    return Path(get_package_prefix(package)) / "lib" / package / executable


@pytest.mark.parametrize("executable", sorted(EXECUTABLES))
def test_ros2_run_resolves_and_runs(executable: str) -> None:
    path = ros2_run_path(PACKAGE, executable)
    assert path.is_file() and os.access(path, os.X_OK), f"{path} is not an executable"
    result = subprocess.run([str(path), "--help"], capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, result.stderr
    assert "usage" in result.stdout.lower()


def test_share_holds_package_xml_and_marker() -> None:
    share = Path(get_package_share_directory(PACKAGE))
    assert (share / "package.xml").is_file()
    marker = Path(get_package_prefix(PACKAGE)) / "share/ament_index/resource_index/packages"
    assert (marker / PACKAGE).exists()


def test_package_xml_is_format_3_with_real_dependencies() -> None:
    import xml.etree.ElementTree as ET

    root = ET.parse(ROOT / "package.xml").getroot()
    assert root.get("format") == "3"
    assert root.findtext("name") == PACKAGE
    depends = {e.text for e in root.findall("depend")}
    assert {"rclpy", "deepforge_msgs", "sensor_msgs", "diagnostic_msgs"} <= depends
    assert root.findtext("export/build_type") == "ament_python"
    msgs = ET.parse(ROOT / "msg_schemas" / "package.xml").getroot()
    assert msgs.findtext("name") == "deepforge_msgs"
    assert msgs.findtext("member_of_group") == "rosidl_interface_packages"


def test_doctor_reports_all_checks_ok() -> None:
    path = ros2_run_path(PACKAGE, "deepforge")
    result = subprocess.run([str(path), "doctor", "--json"], capture_output=True, text=True,
                            timeout=120)
    report = json.loads(result.stdout)
    failed = [c for c in report["checks"] if c["status"] == "fail"]
    assert result.returncode == 0 and report["ok"], failed
    names = {c["name"] for c in report["checks"]}
    assert {"rclpy", "ament_index", "deepforge_msgs", "torch", "ros_environment"} <= names
    env = next(c for c in report["checks"] if c["name"] == "ros_environment")
    assert env["status"] == "ok"  # the test run is isolated: domain id and LOCALHOST are set


def test_doctor_fails_clearly_without_the_ament_index() -> None:
    path = ros2_run_path(PACKAGE, "deepforge")
    env = dict(os.environ, AMENT_PREFIX_PATH="", ROS_DOMAIN_ID="999")
    result = subprocess.run([str(path), "doctor", "--json"], capture_output=True, text=True,
                            env=env, timeout=120)
    assert result.returncode == 1
    report = json.loads(result.stdout)
    status = {c["name"]: c for c in report["checks"]}
    assert status["ament_index"]["status"] == "fail"
    assert "AMENT_PREFIX_PATH" in status["ament_index"]["detail"]
    assert status["ros_environment"]["status"] == "fail"
    assert status["ament_index"]["fix"]


def test_doctor_imports_no_subcommand_module() -> None:
    """`deepforge doctor` must report, not crash, when a heavy dependency is broken: building
    its parser imports none of the other subcommands (scipy, torch, the plant)."""
    code = ("import sys; from deepforge_ros import cli; cli.build_parser(only='doctor'); "
            "print(sorted(m for m in sys.modules if m.startswith('deepforge_ros.commands.') "
            "or m in ('scipy', 'torch', 'sim_plant')))")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                            timeout=60, check=True)
    assert result.stdout.strip() == "[]"
    listing = subprocess.run([str(ros2_run_path(PACKAGE, "deepforge")), "--help"],
                             capture_output=True, text=True, timeout=60, check=True).stdout
    for name in ("doctor", "simulate", "dataset", "train", "evaluate", "closed-loop"):
        assert name in listing


def test_launch_file_names_the_installed_executables_and_nodes() -> None:
    """The launch packages are not on PyPI, so the launch file cannot run here: check that it
    compiles and names exactly the package's node executables and contract node names."""
    import ast

    from deepforge_ros.executables import EXECUTABLES
    from deepforge_ros.graph import topics

    path = ROOT / "deepforge_ros" / "launch" / "deepforge_sim.launch.py"
    tree = ast.parse(path.read_text(), filename=str(path))
    compile(tree, str(path), "exec")
    calls = [node for node in ast.walk(tree) if isinstance(node, ast.Call)
             and getattr(node.func, "id", "") == "Node"]
    found = {}
    for call in calls:
        kwargs = {k.arg: k.value for k in call.keywords}
        assert ast.literal_eval(kwargs["package"]) == PACKAGE
        found[ast.literal_eval(kwargs["executable"])] = ast.literal_eval(kwargs["name"])
    nodes = {topics.PLANT_NODE, topics.SOFT_SENSOR_NODE, topics.MPC_NODE, topics.RECORDER_NODE}
    assert set(found) == {f"{n}_node" for n in nodes} and set(found) <= set(EXECUTABLES)
    assert all(found[f"{n}_node"] == n for n in nodes)
