"""QoS as rosbag2 records it, and the QoS to offer when playing a topic back.

rosbag2 records it as ``offered_qos_profiles`` (metadata version 9, and version 8's enums).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import yaml

from deepforge_ros.graph.topics import QosSpec
from deepforge_ros.io.bag.errors import BagError
from deepforge_ros.io.bag.format import INFINITE_DURATION


def _duration(seconds: float | None) -> dict[str, int]:
    if seconds is None:
        return dict(INFINITE_DURATION)
    nanoseconds = round(seconds * 1e9)
    return {"sec": nanoseconds // 1_000_000_000, "nsec": nanoseconds % 1_000_000_000}


def offered_qos_profile(spec: QosSpec) -> dict[str, Any]:
    """One entry of rosbag2's ``offered_qos_profiles`` for a publisher offering ``spec``.

    The entry is in metadata version 9's form: policies as strings, durations as
    ``{sec, nsec}``; ``spec`` is the contract QoS.

    rosbag2 records what discovery reports, where history and depth are unknown; the contract
    knows them, so they are written (``keep_last`` and the depth), which rosbag2 reads back.
    """
    return {
        "history": "keep_last",
        "depth": spec.depth,
        "reliability": spec.reliability,
        "durability": spec.durability,
        "deadline": _duration(spec.deadline_s),
        "lifespan": dict(INFINITE_DURATION),
        "liveliness": "automatic",
        "liveliness_lease_duration": dict(INFINITE_DURATION),
        "avoid_ros_namespace_conventions": False,
    }


# Metadata versions <= 8 stored the policies as rmw enum integers.
_V8_ENUMS = {
    "history": {0: "system_default", 1: "keep_last", 2: "keep_all", 3: "unknown"},
    "reliability": {0: "system_default", 1: "reliable", 2: "best_effort", 3: "unknown",
                    4: "best_available"},
    "durability": {0: "system_default", 1: "transient_local", 2: "volatile", 3: "unknown",
                   4: "best_available"},
    "liveliness": {0: "system_default", 1: "automatic", 3: "manual_by_topic", 4: "unknown",
                   5: "best_available"},
}


def parse_offered_qos_profiles(text: str | list[Any] | None) -> tuple[dict[str, Any], ...]:
    """The profiles of a channel's ``offered_qos_profiles`` (YAML text, or already parsed).

    The policies come out as version 9 strings whatever version wrote them.
    """
    if not text:
        return ()
    try:
        items = yaml.safe_load(text) if isinstance(text, str) else text
    except yaml.YAMLError as error:
        raise BagError(f"offered_qos_profiles is not YAML: {error}") from None
    if not isinstance(items, list):
        raise BagError(f"offered_qos_profiles is not a list: {text!r}")
    profiles = []
    for item in items:
        if not isinstance(item, dict):
            raise BagError(f"offered_qos_profiles entry is not a mapping: {item!r}")
        profile = dict(item)
        for key, names in _V8_ENUMS.items():
            if isinstance(profile.get(key), int):
                profile[key] = names.get(profile[key], "unknown")
        profiles.append(profile)
    return tuple(profiles)


def qos_spec_from_profiles(profiles: Sequence[Mapping[str, Any]],
                           default_depth: int = 10) -> QosSpec:
    """The QoS to offer when playing a topic back, from its recorded profiles.

    It is the first recorded profile (rosbag2 does the same when all publishers offered the
    same), with unknown history -> keep_last ``default_depth`` and unknown or system-default
    policies -> reliable / volatile.
    """
    if not profiles:
        return QosSpec("reliable", "volatile", default_depth)
    first = profiles[0]
    reliability = first.get("reliability")
    durability = first.get("durability")
    depth = first.get("depth")
    keep_last = first.get("history") == "keep_last"
    deadline = first.get("deadline") or INFINITE_DURATION
    deadline_s = None
    if deadline != INFINITE_DURATION and (deadline.get("sec") or deadline.get("nsec")):
        deadline_s = int(deadline.get("sec", 0)) + int(deadline.get("nsec", 0)) * 1e-9
    return QosSpec(
        reliability if reliability in ("reliable", "best_effort") else "reliable",
        durability if durability in ("volatile", "transient_local") else "volatile",
        int(depth) if keep_last and isinstance(depth, int) and depth > 0 else default_depth,
        deadline_s,
    )
