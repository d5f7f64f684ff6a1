"""Hostile or mistyped inputs at the edges of the graph: part specs (every entry point that
reads one refuses a bad value with one line naming the key, exit status 2) and malformed ROS
arguments of every node executable (one line naming the argument, exit status 2, never rcl's
traceback)."""

from __future__ import annotations

import math
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest
import yaml

from deepforge_ros.executables import EXECUTABLES
from deepforge_ros.launching import executable
from deepforge_ros.nodes.common import describe_rcl_argument_error
from deepforge_ros.spec import DEFAULT_SPEC_FILE, PartSpec, SpecError, load_spec

ROOT = Path(__file__).resolve().parents[1]
NODES = sorted(name for name in EXECUTABLES if name.endswith("_node"))


def shipped() -> dict[str, Any]:
    return yaml.safe_load(DEFAULT_SPEC_FILE.read_text())


def spec_text(**changes: Any) -> str:
    """The shipped spec with top-level keys changed (None: removed); ``rows``/``cols`` change
    field A."""
    raw = shipped()
    for key, value in changes.items():
        target = raw["field_a"] if key in ("rows", "cols") else raw
        if value is None:
            del target[key]
        else:
            target[key] = value
    return yaml.safe_dump(raw)


BAD_SPECS = {
    "nan-weight": (spec_text(wait_cost_weight=math.nan), "wait_cost_weight = nan"),
    "inf-weight": (spec_text(wait_cost_weight=math.inf), "wait_cost_weight = inf"),
    "negative-weight": (spec_text(wait_cost_weight=-0.3), "wait_cost_weight = -0.3"),
    "negative-limit": (spec_text(grain_size_limit_um=-35.0), "grain_size_limit_um = -35"),
    "nan-limit": (spec_text(grain_size_limit_um=math.nan), "grain_size_limit_um = nan"),
    "margin-above-limit": (spec_text(safety_margin_um=40.0), "safety_margin_um = 40"),
    "string-margin": (spec_text(safety_margin_um="two"), "safety_margin_um must be a number"),
    "fractional-rows": (spec_text(rows=[1.9, 19.7]), "field_a.rows must hold integer"),
    "rows-outside-grid": (spec_text(rows=[1, 21]), "field_a.rows = [1, 21]"),
    "cols-reversed": (spec_text(cols=[8, 2]), "field_a.cols = [8, 2]"),
    "three-cols": (spec_text(cols=[0, 5, 10]), "field_a.cols must be a pair"),
    "bool-row": (spec_text(rows=[True, 19]), "field_a.rows must hold integer"),
    "missing-key": (spec_text(wait_cost_weight=None), "missing key wait_cost_weight"),
    "missing-rows": (spec_text(rows=None), "field_a: missing key rows"),
    "unknown-key": (spec_text(wait_cost_weigth=0.3), "unknown key wait_cost_weigth"),
    "not-a-mapping": ("- 1\n- 2\n", "must be a mapping"),
    "not-yaml": ("field_a: [1, 2\n", "not YAML"),
}


@pytest.mark.parametrize("case", sorted(BAD_SPECS))
def test_a_bad_spec_is_refused_with_one_line_naming_the_key(tmp_path: Path, case: str) -> None:
    text, expected = BAD_SPECS[case]
    path = tmp_path / "spec.yaml"
    path.write_text(text)
    with pytest.raises(SpecError) as caught:
        load_spec(path)
    message = str(caught.value)
    assert expected in message and str(path) in message
    assert "\n" not in message


def test_partspec_checks_values_made_in_code_and_keeps_good_ones() -> None:
    good = load_spec()
    assert (good.rows, good.cols, good.wait_cost_weight) == ((1, 19), (0, 10), 0.3)
    with pytest.raises(SpecError, match="wait_cost_weight = nan is not finite"):
        PartSpec((1, 19), (0, 10), 35.0, 2.0, math.nan)
    with pytest.raises(SpecError, match=r"field_a\.rows must hold integer"):
        PartSpec((1.9, 19), (0, 10), 35.0, 2.0, 0.3)  # type: ignore[arg-type]
    with pytest.raises(SpecError, match="grain_size_limit_um = inf"):
        PartSpec((1, 19), (0, 10), math.inf, 2.0, 0.3)


def test_a_non_utf8_or_missing_spec_file_is_one_line(tmp_path: Path) -> None:
    path = tmp_path / "spec.yaml"
    path.write_bytes(b"grain_size_limit_um: 35\xff\xfe\n")
    with pytest.raises(SpecError, match="not YAML"):
        load_spec(path)
    with pytest.raises(SpecError, match="cannot read part specification"):
        load_spec(tmp_path / "missing.yaml")


def one_line_error(result: subprocess.CompletedProcess[str]) -> str:
    """The single stderr line of a refused start (no traceback, nothing else)."""
    assert result.returncode == 2, (result.returncode, result.stdout, result.stderr)
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1, result.stderr
    assert "Traceback" not in result.stderr
    return lines[0]


@pytest.mark.parametrize("command", ["simulate", "closed-loop"])
@pytest.mark.parametrize("case", ["negative-limit", "missing-key", "nan-weight"])
def test_cli_commands_refuse_a_bad_spec_with_exit_2(tmp_path: Path, command: str,
                                                    case: str) -> None:
    text, expected = BAD_SPECS[case]
    path = tmp_path / "spec.yaml"
    path.write_text(text)
    result = subprocess.run([sys.executable, "-m", "deepforge_ros.cli", command, "--spec",
                             str(path)], cwd=ROOT, capture_output=True, text=True, timeout=120)
    line = one_line_error(result)
    assert line.startswith(f"deepforge {command}: invalid part specification {path}")
    assert expected in line


@pytest.mark.ros
@pytest.mark.parametrize("value", [".nan", ".inf", "-.inf"])
def test_mpc_node_refuses_a_non_finite_wait_weight(tmp_path: Path, value: str) -> None:
    path = tmp_path / "spec.yaml"
    path.write_text(shipped_text().replace("wait_cost_weight: 0.3",
                                           f"wait_cost_weight: {value}"))
    assert f"wait_cost_weight: {value}" in path.read_text()
    result = subprocess.run([str(executable("mpc_node")), "--ros-args", "-p",
                             f"spec_file:={path}"], capture_output=True, text=True,
                            timeout=180, env=dict(os.environ))
    line = one_line_error(result)
    assert "wait_cost_weight" in line and "not finite" in line and str(path) in line


def shipped_text() -> str:
    return "\n".join(line.split("#")[0].rstrip() for line in
                     DEFAULT_SPEC_FILE.read_text().splitlines()) + "\n"


MALFORMED = {
    "-p min_wait_s": ("'-p min_wait_s'", "expected -p NAME:=VALUE"),
    "-r ::=": ("'-r ::='", "expected -r FROM:=TO"),
    "--params-file /nonexistent/params.yaml": ("'--params-file /nonexistent/params.yaml'",
                                               "no such file"),
    "--params-file": ("'--params-file' at the end", "No file path provided"),
    "-p a:=[1,": ("'-p a:=[1,'", "parameter override rule"),
    "--log-level loud": ("'--log-level loud'", "expected --log-level"),
}


def run_with(node: str, words: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([str(executable(node)), "--ros-args", *words.split()],
                          capture_output=True, text=True, timeout=180, env=dict(os.environ))


@pytest.mark.ros
@pytest.mark.parametrize("words", sorted(MALFORMED))
def test_malformed_ros_arguments_are_one_line_with_exit_2(words: str) -> None:
    names, form = MALFORMED[words]
    line = one_line_error(run_with("recorder_node", words))
    assert line.startswith("recorder_node: bad ROS argument ") and names in line
    assert form in line


@pytest.mark.ros
@pytest.mark.parametrize("node", NODES)
def test_every_node_executable_names_a_malformed_argument(node: str) -> None:
    line = one_line_error(run_with(node, "-p min_wait_s"))
    assert line == (f"{node}: bad ROS argument '-p min_wait_s': not a valid parameter "
                    "override rule; expected -p NAME:=VALUE (VALUE in YAML)")


def test_rcl_messages_are_reduced_to_the_argument_and_its_form() -> None:
    text = ("failed to initialize rcl: Couldn't parse remap rule: '-r __ns:=bad//ns'. Error: "
            "Expected lexeme type 19, got 18 at index 6, at /project/src/rcl/lexer_lookahead.c:"
            "244, at /project/src/rcl/arguments.c:380")
    assert describe_rcl_argument_error(text) == (
        "bad ROS argument '-r __ns:=bad//ns': not a valid remap rule; expected -r FROM:=TO "
        "(e.g. -r __ns:=/press1, -r __node:=name, -r topic:=other)")
