"""ROS conventions of the package: the launch file's parameters for a simulated and a real cell,
a colcon build of deepforge_ros without deepforge_msgs refused with the command to run, the
doctor's advice when deepforge_msgs cannot be loaded, and its ROS_DOMAIN_ID ranges.

PyPI has no wheels of ``launch`` / ``launch_ros`` (``pip index versions ros-jazzy-launch``: no
distribution), so where they cannot be imported the launch file's ``generate_launch_description``
runs against minimal stand-ins of the few classes it uses, which record their arguments and
resolve substitutions as launch does (launch configurations from the command line, else the
declared defaults in order; ``ParameterValue`` parsed as YAML; ``IfCondition`` true for
"true"/"1")."""

from __future__ import annotations

import importlib.util
import os
import shutil
import subprocess
import sys
import types
from pathlib import Path
from typing import Any

import pytest
import yaml

from deepforge_ros.doctor import domain_id_problem

ROOT = Path(__file__).resolve().parents[1]
LAUNCH_FILE = ROOT / "deepforge_ros" / "launch" / "deepforge_sim.launch.py"


class _Subst:
    def __init__(self, resolve: Any) -> None:
        self.resolve = resolve


def _resolve(value: Any, ctx: dict[str, str]) -> Any:
    if isinstance(value, _Subst):
        return value.resolve(ctx)
    if isinstance(value, list):
        return "".join(str(_resolve(v, ctx)) for v in value)
    return value


def _stand_ins() -> dict[str, types.ModuleType]:
    """launch / launch_ros modules with the classes the launch file uses."""
    launch = types.ModuleType("launch")
    actions = types.ModuleType("launch.actions")
    conditions = types.ModuleType("launch.conditions")
    substitutions = types.ModuleType("launch.substitutions")
    ros = types.ModuleType("launch_ros")
    ros_actions = types.ModuleType("launch_ros.actions")
    descriptions = types.ModuleType("launch_ros.parameter_descriptions")

    class LaunchDescription:
        def __init__(self, entities: list[Any]) -> None:
            self.entities = entities

    class DeclareLaunchArgument:
        def __init__(self, name: str, default_value: Any = None, description: str = "") -> None:
            self.name, self.default_value, self.description = name, default_value, description

    def launch_configuration(name: str) -> _Subst:
        return _Subst(lambda ctx: ctx[name])

    def python_expression(parts: list[Any]) -> _Subst:
        return _Subst(lambda ctx: eval(_resolve(parts, ctx)))  # as PythonExpression

    class IfCondition:
        def __init__(self, expression: Any) -> None:
            self.expression = expression

        def evaluate(self, ctx: dict[str, str]) -> bool:
            return str(_resolve(self.expression, ctx)).lower() in ("true", "1")

    class ParameterValue(_Subst):
        def __init__(self, value: Any, value_type: type) -> None:
            def parse(ctx: dict[str, str]) -> Any:
                parsed = yaml.safe_load(str(_resolve(value, ctx)))
                assert isinstance(parsed, value_type), (parsed, value_type)
                return parsed
            super().__init__(parse)

    class Node:
        def __init__(self, **kwargs: Any) -> None:
            self.kwargs = kwargs

    launch.LaunchDescription = LaunchDescription  # type: ignore[attr-defined]
    actions.DeclareLaunchArgument = DeclareLaunchArgument  # type: ignore[attr-defined]
    conditions.IfCondition = IfCondition  # type: ignore[attr-defined]
    substitutions.LaunchConfiguration = launch_configuration  # type: ignore[attr-defined]
    substitutions.PythonExpression = python_expression  # type: ignore[attr-defined]
    ros_actions.Node = Node  # type: ignore[attr-defined]
    descriptions.ParameterValue = ParameterValue  # type: ignore[attr-defined]
    return {"launch": launch, "launch.actions": actions, "launch.conditions": conditions,
            "launch.substitutions": substitutions, "launch_ros": ros,
            "launch_ros.actions": ros_actions, "launch_ros.parameter_descriptions": descriptions}


def evaluate_launch(**arguments: str) -> dict[str, dict[str, Any]]:
    """node name -> {"parameters": merged dict entries, "remappings": {...}} of the nodes the
    launch file starts with these launch arguments (the stand-ins, see the module docstring)."""
    if importlib.util.find_spec("launch") is not None:
        pytest.skip("launch is installed: this evaluation is for machines without it")
    saved = {name: sys.modules.get(name) for name in _stand_ins()}
    sys.modules.update(_stand_ins())
    try:
        spec = importlib.util.spec_from_file_location("deepforge_sim_launch", LAUNCH_FILE)
        assert spec is not None and spec.loader is not None
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
        description = module.generate_launch_description()
    finally:
        for name, previous in saved.items():
            if previous is None:
                sys.modules.pop(name, None)
            else:
                sys.modules[name] = previous
    ctx: dict[str, str] = {}
    nodes = {}
    for entity in description.entities:
        if hasattr(entity, "default_value"):  # a declared argument, in order
            ctx[entity.name] = arguments.get(entity.name, _resolve(entity.default_value, ctx))
            continue
        kwargs = entity.kwargs
        condition = kwargs.get("condition")
        if condition is not None and not condition.evaluate(ctx):
            continue
        params: dict[str, Any] = {}
        for item in kwargs.get("parameters", []):
            if isinstance(item, dict):
                params.update({k: _resolve(v, ctx) for k, v in item.items()})
        remaps = {_resolve(a, ctx): _resolve(b, ctx) for a, b in kwargs.get("remappings", [])}
        nodes[kwargs["name"]] = {"parameters": params, "remappings": remaps}
    unknown = set(arguments) - set(ctx)
    assert not unknown, f"not launch arguments: {unknown}"
    return nodes


def test_simulated_cell_runs_on_sim_time() -> None:
    nodes = evaluate_launch()
    assert set(nodes) == {"plant", "soft_sensor", "mpc", "recorder"}
    assert nodes["soft_sensor"]["parameters"]["use_sim_time"] is True
    assert nodes["mpc"]["parameters"]["use_sim_time"] is True
    assert nodes["plant"]["parameters"]["cycles"] == 1


def test_real_cell_without_clock_runs_on_system_time() -> None:
    nodes = evaluate_launch(simulate="false")
    assert "plant" not in nodes
    assert nodes["soft_sensor"]["parameters"]["use_sim_time"] is False
    assert nodes["mpc"]["parameters"]["use_sim_time"] is False
    # ... unless the real cell publishes a /clock and says so
    nodes = evaluate_launch(simulate="false", use_sim_time="true")
    assert nodes["mpc"]["parameters"]["use_sim_time"] is True


def test_camera_topic_reaches_every_node_that_uses_the_camera() -> None:
    nodes = evaluate_launch(camera_topic="/thermal_camera/image_raw")
    for name in ("plant", "soft_sensor", "recorder"):
        assert nodes[name]["remappings"] == {"ir_camera/image": "/thermal_camera/image_raw"}
    assert nodes["mpc"]["remappings"] == {}
    default = evaluate_launch()
    assert default["recorder"]["remappings"] == {"ir_camera/image": "ir_camera/image"}


def test_colcon_build_of_deepforge_ros_alone_fails_with_the_command_to_run(
        tmp_path: Path) -> None:
    colcon = shutil.which("colcon")
    if colcon is None:
        pytest.skip("colcon is not installed")
    package = tmp_path / "ws" / "src" / "deepforge_ros"
    package.mkdir(parents=True)
    for name in ("setup.py", "setup.cfg", "package.xml", "resource"):
        source = ROOT / name
        (shutil.copytree if source.is_dir() else shutil.copy)(source, package / name)
    (package / "deepforge_ros").mkdir()
    shutil.copy(ROOT / "deepforge_ros" / "executables.py", package / "deepforge_ros")
    shutil.copytree(ROOT / "msg_schemas", package / "msg_schemas")  # nested: colcon skips it
    venv = str(Path(sys.executable).parent.parent)
    env = {k: v for k, v in os.environ.items() if k not in ("COLCON_PREFIX_PATH", "PYTHONPATH")}
    env.update(AMENT_PREFIX_PATH=venv, CMAKE_PREFIX_PATH=venv)
    result = subprocess.run([colcon, "build", "--event-handlers", "console_direct+"],
                            cwd=tmp_path / "ws", env=env, capture_output=True, text=True,
                            timeout=300, check=False)
    output = result.stdout + result.stderr
    assert result.returncode != 0, output
    assert "deepforge_ros needs deepforge_msgs" in output
    assert f"colcon build --paths {package / 'msg_schemas'} {package}" in output


def test_doctor_says_what_to_run_when_deepforge_msgs_cannot_be_loaded() -> None:
    def without_msgs(value: str) -> str:
        return os.pathsep.join(p for p in value.split(os.pathsep) if "deepforge_msgs" not in p)

    env = dict(os.environ)
    for key in ("PYTHONPATH", "AMENT_PREFIX_PATH", "LD_LIBRARY_PATH", "CMAKE_PREFIX_PATH"):
        env[key] = without_msgs(env.get(key, ""))
    code = ("import json; from deepforge_ros import doctor; "
            "print(json.dumps([doctor.check_messages().__dict__, "
            "doctor.check_ament_index().__dict__]))")
    result = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True,
                            text=True, timeout=120, check=True, cwd=ROOT)
    import json

    for check in json.loads(result.stdout):
        assert check["status"] == "fail", check
        assert f"colcon build --paths {ROOT / 'msg_schemas'} {ROOT}" in check["fix"], check


@pytest.mark.parametrize("domain", ["0", "42", "101", "215", "232"])
def test_doctor_accepts_the_safe_domain_ids(domain: str) -> None:
    assert domain_id_problem(domain) is None


@pytest.mark.parametrize(("domain", "reason"), [
    ("102", "ephemeral port range"), ("214", "ephemeral port range"),
    ("233", "would exceed 65535"), ("1000", "would exceed 65535"), ("x", "not a number")])
def test_doctor_explains_unsafe_domain_ids(domain: str, reason: str) -> None:
    problem = domain_id_problem(domain)
    assert problem is not None and reason in problem and "0-101 or 215-232" in problem
