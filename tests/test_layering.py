"""The import graph: every package imports only its own layer and the layers below it.

Layers, bottom to top (docs in README "Layout"):

0. the contracts: ``layout``, ``spec``, ``radiometry``, ``contour_sampling``, ``provenance``,
   ``dataset`` (the training-data contract);
1. physics, learning, IR: ``sim_plant`` (the FE plant, its camera and dataset generation),
   ``model`` (the soft sensor), ``ir`` (contour extraction); none imports another of them:
   the plant is one producer of the data contract, the soft sensor never sees it;
2. control: ``control.mpc`` (the controller, on the soft sensor);
3. evaluation: ``control.closed_loop`` and ``control.figures`` judge controllers on the plant,
   so they are the one place allowed to import both the plant and the controller;
4. the graph as plain Python (``graph``) and recorded runs (``io``);
5. adapters: the ROS nodes (``nodes``, ``sim_plant.plant_node``), the CLI (``cli``,
   ``commands``), launching, the doctor, plotting helpers.

No library module (layers 0-4) imports rclpy, a message package, a node, the CLI, the
benchmarks or the tests. Imports are read with ``ast`` from the sources, function-level
imports included.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

BASE = ("deepforge_ros.layout", "deepforge_ros.spec", "deepforge_ros.radiometry",
        "deepforge_ros.contour_sampling", "deepforge_ros.provenance", "deepforge_ros.dataset")
ADAPTERS = ("deepforge_ros.nodes", "deepforge_ros.commands", "deepforge_ros.cli",
            "deepforge_ros.launching", "deepforge_ros.launch", "deepforge_ros.doctor",
            "deepforge_ros.executables", "sim_plant.plant_node")
ROS = ("rclpy", "rosidl_runtime_py", "deepforge_msgs", "sensor_msgs", "builtin_interfaces",
       "diagnostic_msgs", "rosgraph_msgs", "std_msgs", "launch", "launch_ros")
OUTSIDE = ("benchmarks", "tests", "scripts")

# (module prefix, layer, may import these prefixes besides the layers below its own)
LAYERS: tuple[tuple[str, int], ...] = (
    *((m, 0) for m in BASE),
    ("sim_plant", 1), ("deepforge_ros.model", 1), ("deepforge_ros.ir", 1),
    ("deepforge_ros.control.mpc", 2), ("deepforge_ros.control", 3),
    ("deepforge_ros.graph", 4), ("deepforge_ros.io", 4),
    ("deepforge_ros.parallel", 0), ("deepforge_ros.isolation", 0),
    ("deepforge_ros.grain_map", 0), ("deepforge_ros.plots", 0),
)
# Same-layer imports that follow the design: io reads recorded graph data.
SAME_LAYER_ALLOWED = {("deepforge_ros.io", "deepforge_ros.graph")}
# Known, documented exceptions (each one names why).
EXCEPTIONS: set[tuple[str, str]] = set()


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def _imports(path: Path) -> set[str]:
    tree = ast.parse(path.read_text(), filename=str(path))
    package = _module_name(path).rsplit(".", 0 if path.name == "__init__.py" else 1)[0]
    out: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.rsplit(".", node.level - 1)[0] if node.level > 1 else package
                name = f"{base}.{node.module}" if node.module else base
            else:
                name = node.module or ""
            out.add(name)
            out.update(f"{name}.{alias.name}" for alias in node.names)
    return out


def _within(name: str, prefix: str) -> bool:
    return name == prefix or name.startswith(prefix + ".")


def _layer(name: str) -> tuple[str, int] | None:
    best = None
    for prefix, layer in LAYERS:
        if _within(name, prefix) and (best is None or len(prefix) > len(best[0])):
            best = (prefix, layer)
    return best


def _library_sources() -> list[Path]:
    files = sorted((ROOT / "deepforge_ros").rglob("*.py")) + sorted(
        (ROOT / "sim_plant").glob("*.py"))
    return [f for f in files if not any(_within(_module_name(f), a) for a in ADAPTERS)
            and _layer(_module_name(f)) is not None]


def violations(module: str, imports: set[str]) -> list[str]:
    """What ``module`` must not import, each with the rule it breaks."""
    own = _layer(module)
    assert own is not None
    out = []
    for name in sorted(imports):
        if (module, name.split(".")[0]) in EXCEPTIONS:
            continue
        if any(_within(name, r) for r in ROS):
            out.append(f"{module} imports {name} (ROS: libraries are plain Python)")
        elif any(_within(name, a) for a in ADAPTERS):
            out.append(f"{module} imports {name} (a node or the CLI)")
        elif any(_within(name, o) for o in OUTSIDE):
            out.append(f"{module} imports {name} (outside the package)")
        elif _within(name, "sim_plant") and not (
                _within(module, "sim_plant") or _layer(module) == ("deepforge_ros.control", 3)):
            out.append(f"{module} imports {name} (only the plant and the evaluation layer "
                       "import the plant)")
        else:
            target = _layer(name)
            if target is None or target[0] == own[0] or _within(module, target[0]):
                continue
            if _within(target[0], own[0]):  # a sub-layer of the module's package
                continue
            same_ok = own[1] == 0 or (own[0], target[0]) in SAME_LAYER_ALLOWED
            if target[1] > own[1] or (target[1] == own[1] and not same_ok):
                out.append(f"{module} (layer {own[1]}) imports {name} (layer {target[1]})")
    return out


def test_sources_are_found() -> None:
    names = {_module_name(f) for f in _library_sources()}
    assert {"deepforge_ros.model.data", "sim_plant.camera", "deepforge_ros.ir.contour",
            "deepforge_ros.graph.rerun", "deepforge_ros.io.run_report",
            "deepforge_ros.dataset.schema"} <= names
    assert "sim_plant.plant_node" not in names and "deepforge_ros.nodes.convert" not in names


def test_no_library_module_imports_ros_a_node_the_cli_or_a_higher_layer() -> None:
    found = [v for f in _library_sources() for v in violations(_module_name(f), _imports(f))]
    assert not found, "\n".join(found)


def test_model_code_never_imports_the_plant() -> None:
    for f in (ROOT / "deepforge_ros" / "model").rglob("*.py"):
        assert not any(_within(n, "sim_plant") for n in _imports(f)), f


@pytest.mark.parametrize(("module", "imported", "broken"), [
    ("deepforge_ros.model.data", "sim_plant.dataset", "only the plant and the evaluation"),
    ("deepforge_ros.model.train", "deepforge_ros.ir.contour", "layer 1"),
    ("sim_plant.camera", "deepforge_ros.ir.contour", "layer 1"),
    ("deepforge_ros.graph.rerun", "deepforge_ros.nodes.convert", "a node or the CLI"),
    ("deepforge_ros.io.bag", "rclpy.serialization", "ROS"),
    ("deepforge_ros.control.mpc", "sim_plant.process", "only the plant and the evaluation"),
    ("deepforge_ros.graph.estimator", "sim_plant.camera", "only the plant and the evaluation"),
    ("deepforge_ros.dataset.schema", "deepforge_ros.model.data", "layer 1"),
    ("deepforge_ros.ir.geometry", "benchmarks.bench_contour", "outside the package"),
])
def test_the_rules_catch_each_kind_of_violation(module: str, imported: str,
                                                broken: str) -> None:
    assert any(broken in v for v in violations(module, {imported}))


def test_evaluation_may_judge_the_controller_on_the_plant() -> None:
    assert violations("deepforge_ros.control.closed_loop",
                      {"sim_plant.process", "deepforge_ros.control.mpc"}) == []


def test_no_test_imports_the_benchmarks() -> None:
    offenders = [f.name for f in sorted((ROOT / "tests").rglob("*.py"))
                 if any(_within(n, "benchmarks") for n in _imports(f))]
    assert not offenders, offenders
