"""`deepforge doctor`: checks that this machine can run the DeepForge graph.

It says what is missing. Each check is a small function returning a ``Check``; none of them
needs a running graph. Exit status is non-zero when any check fails.
"""

from __future__ import annotations

import importlib
import json
import os
import sys
from collections.abc import Callable
from dataclasses import asdict, dataclass
from importlib.metadata import PackageNotFoundError as DistributionNotFound
from importlib.metadata import version as distribution_version
from pathlib import Path

from deepforge_ros.executables import EXECUTABLES

PACKAGE = "deepforge_ros"
MESSAGE_TYPES = ("PressEvent", "SurfaceTemperature", "MicrostructureField", "WaitTimeCommand",
                 "PartMeasurement", "GrainCorrection")
OK, WARN, FAIL = "ok", "warn", "fail"
# ROS_DOMAIN_ID on Linux (the ROS 2 "domain ID" concept page): a domain's DDS participants use
# UDP ports 7400 + 250 x id + offsets. Ids 0-101 stay below the kernel's ephemeral port range
# (32768-60999 by default), 215-232 lie above it; 102-214 overlap it (a port the kernel hands to
# some other socket blocks a participant), and above 232 the ports would exceed 65535.
SAFE_DOMAIN_IDS = ((0, 101), (215, 232))
DOMAIN_ID_LIMIT = 232
DISCOVERY_RANGES = ("SUBNET", "LOCALHOST", "OFF", "SYSTEM_DEFAULT")


@dataclass(frozen=True)
class Check:
    """Outcome of one check: a name, ok/warn/fail, what was found, and what to do about it."""

    name: str
    status: str
    detail: str
    fix: str = ""


def check_python(version_info: tuple[int, ...] | None = None,
                 rclpy_file: str | None = None) -> Check:
    """The interpreter fits the ROS 2 it runs with.

    Python 3.11 for the ROS 2 Jazzy wheels from PyPI (cp311); with a system Jazzy install
    (rclpy from outside this environment, e.g. /opt/ros/jazzy), that install's own Python
    (3.12 on Ubuntu 24.04), which is whatever imports its rclpy. The arguments stand in for
    ``sys.version_info`` and the file rclpy imports from (tests).
    """
    info = tuple(version_info or sys.version_info)
    version = ".".join(map(str, info[:3]))
    if info[:2] == (3, 11):
        return Check("python", OK, f"Python {version} at {sys.executable}")
    if rclpy_file is None:
        try:
            import rclpy
        except ImportError:
            rclpy_file = ""
        else:
            rclpy_file = str(getattr(rclpy, "__file__", "") or "")
    if rclpy_file and not rclpy_file.startswith(sys.prefix):
        return Check("python", OK, f"Python {version} at {sys.executable}, with the system "
                     f"ROS 2's rclpy ({rclpy_file})")
    return Check("python", FAIL, f"Python {version}", "the ROS 2 Jazzy wheels from PyPI need "
                 "Python 3.11 (a system Jazzy install brings its own: source it first)")


def check_rclpy() -> Check:
    """Rclpy imports and its RMW implementation loads."""
    try:
        import rclpy  # noqa: F401
        from rclpy.utilities import get_rmw_implementation_identifier
    except ImportError as error:
        return Check("rclpy", FAIL, f"cannot import rclpy: {error}",
                     "run `make setup` and `source env.sh`, or source /opt/ros/jazzy/setup.bash")
    try:
        rmw = get_rmw_implementation_identifier()
    except Exception as error:  # noqa: BLE001 - any failure to load the RMW is the finding
        return Check("rclpy", FAIL, f"rclpy imports but its RMW does not load: {error}",
                     "install ros-jazzy-rmw-fastrtps-cpp (requirements.txt)")
    distro = os.environ.get("ROS_DISTRO", "unset (PyPI wheels)")
    return Check("rclpy", OK, f"rclpy with RMW {rmw}; ROS_DISTRO {distro}")


def check_ament_index() -> Check:
    """The ament index finds both packages and this package's node executables."""
    if not os.environ.get("AMENT_PREFIX_PATH"):
        return Check("ament_index", FAIL, "AMENT_PREFIX_PATH is not set",
                     "source env.sh (it registers the venv and install/ prefixes)")
    try:
        from ament_index_python.packages import PackageNotFoundError, get_package_prefix
    except ImportError as error:
        return Check("ament_index", FAIL, f"cannot import ament_index_python: {error}",
                     "run `make setup`")
    missing = []
    prefixes = {}
    for package in (PACKAGE, "deepforge_msgs"):
        try:
            prefixes[package] = get_package_prefix(package)
        except PackageNotFoundError:
            missing.append(package)
    if missing:
        return Check("ament_index", FAIL, f"not in the ament index: {', '.join(missing)}",
                     build_messages_fix() if missing == ["deepforge_msgs"]
                     else "build with `make setup` (colcon) and source env.sh")
    lib = Path(prefixes[PACKAGE]) / "lib" / PACKAGE
    absent = [name for name in EXECUTABLES if not os.access(lib / name, os.X_OK)]
    if absent:
        return Check("ament_index", FAIL, f"executables missing in {lib}: {', '.join(absent)}",
                     "rebuild with `make setup`")
    return Check("ament_index", OK, f"{PACKAGE} at {prefixes[PACKAGE]}, "
                 f"{len(EXECUTABLES)} executable(s) in lib/{PACKAGE}")


def build_messages_fix() -> str:
    """Exactly what to run to build deepforge_msgs next to deepforge_ros."""
    root = Path(__file__).resolve().parents[1]  # the source tree (colcon --symlink-install)
    if (root / "msg_schemas" / "package.xml").is_file():
        schemas, package = root / "msg_schemas", root
    else:  # an installed copy: name the paths in the source checkout
        schemas, package = Path("<deepforge_ros source>/msg_schemas"), Path("<deepforge_ros "
                                                                              "source>")
    fix = (f"colcon stops at the package at the repository root, so build both packages: "
           f"`colcon build --paths {schemas} {package} --symlink-install` in your workspace, "
           f"then `source install/setup.bash`")
    if (root / "scripts" / "setup.sh").is_file():
        fix += f"; in this checkout without ROS installed: `make -C {root} setup` and " \
               f"`source {root / 'env.sh'}`"
    return fix


def check_messages() -> Check:
    """deepforge_msgs imports, has every message type, and its type support loads."""
    try:
        module = importlib.import_module("deepforge_msgs.msg")
    except ImportError as error:
        return Check("deepforge_msgs", FAIL, f"cannot load deepforge_msgs: {error}",
                     build_messages_fix())
    missing = [name for name in MESSAGE_TYPES if not hasattr(module, name)]
    if missing:
        return Check("deepforge_msgs", FAIL, f"deepforge_msgs has no {', '.join(missing)} "
                     f"(built from older msg files)", build_messages_fix())
    try:
        for name in MESSAGE_TYPES:
            getattr(module, name)()
    except Exception as error:  # noqa: BLE001 - a C type support that does not load
        return Check("deepforge_msgs", FAIL, f"deepforge_msgs imports but its type support "
                     f"does not load: {type(error).__name__}: {error}", build_messages_fix())
    return Check("deepforge_msgs", OK, f"{len(MESSAGE_TYPES)} message types import")


def domain_id_problem(domain: str) -> str | None:
    """Why a ROS_DOMAIN_ID value is not safe on Linux (None when it is)."""
    ranges = " or ".join(f"{low}-{high}" for low, high in SAFE_DOMAIN_IDS)
    if not domain.isdigit():
        return f"ROS_DOMAIN_ID={domain!r} is not a number (safe on Linux: {ranges})"
    value = int(domain)
    if any(low <= value <= high for low, high in SAFE_DOMAIN_IDS):
        return None
    if value > DOMAIN_ID_LIMIT:
        return (f"ROS_DOMAIN_ID={value} is above {DOMAIN_ID_LIMIT}: its DDS ports (7400 + 250 x "
                f"id + offsets) would exceed 65535 (safe on Linux: {ranges})")
    return (f"ROS_DOMAIN_ID={value} maps to UDP ports {7400 + 250 * value}-"
            f"{7400 + 250 * value + 249}, inside Linux's ephemeral port range (32768-60999 by "
            f"default), where the kernel may give a participant's port to another socket "
            f"(safe on Linux: {ranges})")


def check_torch() -> Check:
    """Torch imports; reports its version and thread count."""
    try:
        import torch
    except ImportError as error:
        return Check("torch", FAIL, f"cannot import torch: {error}", "pip install torch==2.13.0")
    threads = torch.get_num_threads()
    detail = f"torch {torch.__version__}, {threads} intra-op thread(s), {os.cpu_count()} CPU(s)"
    if threads > 1:
        return Check("torch", OK, detail + "; the nodes run inference single-threaded")
    return Check("torch", OK, detail)


def check_ros_environment() -> Check:
    """ROS_DOMAIN_ID is a safe id and the discovery range a valid one (warns on an unset id)."""
    domain = os.environ.get("ROS_DOMAIN_ID")
    discovery = os.environ.get("ROS_AUTOMATIC_DISCOVERY_RANGE")
    notes = []
    status = OK
    if domain is None:
        notes.append("ROS_DOMAIN_ID unset (domain 0, shared with every other ROS graph on the "
                     "network)")
        status = WARN
    elif (problem := domain_id_problem(domain)) is not None:
        return Check("ros_environment", FAIL, problem,
                     "export ROS_DOMAIN_ID=<0-101 or 215-232>, one per press cell")
    else:
        notes.append(f"ROS_DOMAIN_ID={domain}")
    if discovery is None:
        notes.append("ROS_AUTOMATIC_DISCOVERY_RANGE unset (SUBNET)")
    elif discovery not in DISCOVERY_RANGES:
        return Check("ros_environment", FAIL,
                     f"ROS_AUTOMATIC_DISCOVERY_RANGE={discovery!r} is not one of "
                     f"{', '.join(DISCOVERY_RANGES)}", "use LOCALHOST for a single-host cell")
    else:
        notes.append(f"ROS_AUTOMATIC_DISCOVERY_RANGE={discovery}")
    if os.environ.get("ROS_LOCALHOST_ONLY"):
        notes.append("ROS_LOCALHOST_ONLY is deprecated in Jazzy: use "
                     "ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST")
        status = WARN
    notes.append("nodes take use_sim_time:=true when the simulated press publishes /clock")
    fix = "" if status == OK else (
        "export ROS_DOMAIN_ID=<id> and ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST for a simulation")
    return Check("ros_environment", status, "; ".join(notes), fix)


def check_numerics() -> Check:
    """The numerical, recording, plotting and inference packages import; their versions."""
    missing = []
    versions = []
    for module, distribution in (("numpy", "numpy"), ("scipy", "scipy"), ("mcap", "mcap"),
                                 ("rosbags", "rosbags"), ("yaml", "PyYAML"),
                                 ("matplotlib", "matplotlib"),
                                 ("onnxruntime", "onnxruntime")):
        try:
            importlib.import_module(module)
            versions.append(f"{distribution} {distribution_version(distribution)}")
        except (ImportError, DistributionNotFound):
            missing.append(distribution)
    if missing:
        return Check("python_packages", FAIL, f"missing: {', '.join(missing)}",
                     "run `make setup` (requirements-base.txt)")
    return Check("python_packages", OK, ", ".join(versions))


CHECKS: tuple[Callable[[], Check], ...] = (
    check_python,
    check_rclpy,
    check_ament_index,
    check_messages,
    check_torch,
    check_numerics,
    check_ros_environment,
)


def run_checks() -> list[Check]:
    """Run every check; a check that raises is reported as failed, never propagated."""
    results = []
    for check in CHECKS:
        try:
            results.append(check())
        except Exception as error:  # noqa: BLE001 - a doctor reports, it does not crash
            name = check.__name__.removeprefix("check_")
            results.append(Check(name, FAIL, f"check raised {type(error).__name__}: {error}"))
    return results


def main(as_json: bool = False) -> int:
    """Print the report; return 0 when nothing failed."""
    results = run_checks()
    failed = [c for c in results if c.status == FAIL]
    if as_json:
        print(json.dumps({"ok": not failed, "checks": [asdict(c) for c in results]}, indent=2))
    else:
        for c in results:
            print(f"[{c.status:>4}] {c.name:<16} {c.detail}")
            if c.fix:
                print(f"{'':23}-> {c.fix}")
        warned = [c for c in results if c.status == WARN]
        print(f"\n{len(results)} checks: {len(results) - len(failed) - len(warned)} ok, "
              f"{len(warned)} warning(s), {len(failed)} failed"
              + (f" ({', '.join(c.name for c in failed)})" if failed else ""))
    return 1 if failed else 0
