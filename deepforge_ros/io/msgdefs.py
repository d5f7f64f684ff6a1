"""Complete message definitions in rosbag2's ``ros2msg`` schema encoding.

rosbag2 stores, per recorded type, the type's ``.msg`` text followed by the text of every type it
depends on (recursively), each introduced by a line of 80 ``=`` and a line ``MSG: pkg/Type``:
the name as a field spells the type (``std_msgs/Header``, not ``std_msgs/msg/Header``), which
is what rosbag2 writes and what Foxglove's ``@foxglove/rosmsg`` looks a field's type up by.
Independent readers (rosbags, mcap-ros2-support, Foxglove) build their decoders from this text,
so it must be complete. The ``.msg`` files are found through the ament index
(``share/<pkg>/msg/<Type>.msg``).
"""

from __future__ import annotations

import os
import re
from collections.abc import Callable
from pathlib import Path

DELIMITER = "=" * 80
PRIMITIVE_TYPES = frozenset({
    "bool", "byte", "char", "float32", "float64", "int8", "uint8", "int16", "uint16", "int32",
    "uint32", "int64", "uint64", "string", "wstring",
})
_FIELD = re.compile(r"^\s*([A-Za-z][\w/]*)(?:<=\d+)?(?:\[[^\]]*\])?\s+([A-Za-z]\w*)(\s*=)?")


class MessageDefinitionError(LookupError):
    """A type or one of its dependencies has no .msg file in the ament index."""


def _ament_prefixes() -> list[Path]:
    paths = os.environ.get("AMENT_PREFIX_PATH", "")
    return [Path(p) for p in paths.split(os.pathsep) if p]


def find_msg_file(type_name: str) -> Path:
    """Path of the ``.msg`` file of ``pkg/msg/Type`` (or ``pkg/Type``) in the ament index."""
    package, name = normalize_type_name(type_name).split("/msg/")
    for prefix in _ament_prefixes():
        candidate = prefix / "share" / package / "msg" / f"{name}.msg"
        if candidate.is_file():
            return candidate
    raise MessageDefinitionError(
        f"no definition of {type_name}: share/{package}/msg/{name}.msg is in none of the "
        "AMENT_PREFIX_PATH prefixes (source env.sh or the ROS setup script)")


def normalize_type_name(type_name: str) -> str:
    """``pkg/Type`` or ``pkg/msg/Type`` -> ``pkg/msg/Type``."""
    parts = type_name.split("/")
    if len(parts) == 2:
        return f"{parts[0]}/msg/{parts[1]}"
    if len(parts) == 3 and parts[1] == "msg":
        return type_name
    raise ValueError(f"not a message type name: {type_name!r} (expected pkg/msg/Type)")


def field_types(text: str, package: str) -> list[str]:
    """The non-primitive field types of a ``.msg`` text, as ``pkg/msg/Type``, in order."""
    types = []
    for line in text.splitlines():
        line = line.split("#", 1)[0]
        match = _FIELD.match(line)
        if not match or match.group(3):  # not a field, or a constant
            continue
        base = match.group(1)
        if base in PRIMITIVE_TYPES:
            continue
        if base == "Header":  # legacy shorthand kept by some .msg files
            base = "std_msgs/Header"
        types.append(normalize_type_name(base if "/" in base else f"{package}/{base}"))
    return types


def field_spelling(type_name: str) -> str:
    """``pkg/msg/Type`` (or ``pkg/Type``) -> ``pkg/Type``, the name a ``MSG:`` header carries."""
    package, name = normalize_type_name(type_name).split("/msg/")
    return f"{package}/{name}"


def full_definition(
    type_name: str, read: Callable[[str], str] = lambda t: find_msg_file(t).read_text()
) -> str:
    """The complete ``ros2msg`` definition of a type, as MCAP schemas hold it.

    Its text comes first, then every dependency once, each after a ``MSG: pkg/Type`` header
    (``field_spelling``).
    """
    root = normalize_type_name(type_name)
    texts: dict[str, str] = {}
    pending = [root]
    while pending:
        current = pending.pop(0)
        if current in texts:
            continue
        texts[current] = read(current)
        pending.extend(field_types(texts[current], current.split("/")[0]))
    parts = [texts[root].rstrip("\n")]
    for name, text in texts.items():
        if name != root:
            parts.append(f"{DELIMITER}\nMSG: {field_spelling(name)}\n{text.rstrip(chr(10))}")
    return "\n".join(parts) + "\n"
