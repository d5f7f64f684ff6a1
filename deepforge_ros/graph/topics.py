"""The topic contract of the DeepForge graph: names, types and QoS (one source of truth).

Names are relative (``press/events``), so every node of one press runs in a namespace
(``/press1/press/events``); ``/clock`` and ``/diagnostics`` are absolute, as in every ROS graph.
QoS is plain data here; ``deepforge_ros.nodes.qos`` turns it into rclpy profiles and the bag
writer into rosbag2's ``offered_qos_profiles``.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class QosSpec:
    """A QoS profile as data (history is always KEEP_LAST)."""

    reliability: str  # "reliable" or "best_effort"
    durability: str  # "volatile" or "transient_local"
    depth: int
    deadline_s: float | None = None  # publisher's promised period; None = infinite

    def __post_init__(self) -> None:
        if self.reliability not in ("reliable", "best_effort"):
            raise ValueError(f"reliability must be reliable or best_effort: {self.reliability}")
        if self.durability not in ("volatile", "transient_local"):
            raise ValueError(f"durability must be volatile or transient_local: {self.durability}")
        if self.depth < 1:
            raise ValueError(f"depth must be >= 1, got {self.depth}")


@dataclass(frozen=True)
class Topic:
    """One topic of the graph."""

    name: str  # relative unless it starts with "/"
    type: str  # "pkg/msg/Type"
    qos: QosSpec
    description: str
    # Publishers the contract has on it per press (0: any number). The recorder warns when it
    # is matched to more: another participant publishes on the topic.
    publishers: int = 1


SENSOR_DATA = QosSpec("best_effort", "volatile", 5)
RELIABLE = QosSpec("reliable", "volatile", 10)
LATCHED_EVENTS = QosSpec("reliable", "transient_local", 50)
# Per-stroke results are reliable *and* kept (transient local) by their publisher: a recorder
# or a restarted controller whose endpoints are matched a moment after a message was sent
# (discovery takes 60-250 ms, more on a loaded host) still receives it.
RESULTS = QosSpec("reliable", "transient_local", 10)
# The press expects a command per stroke; the deadline (wall time) lets it see a silent MPC.
COMMANDS = QosSpec("reliable", "transient_local", 10, deadline_s=30.0)
CLOCK_QOS = QosSpec("best_effort", "volatile", 1)  # rclpy's ClockQoS

IR_IMAGE = Topic("ir_camera/image", "sensor_msgs/msg/Image", SENSOR_DATA,
                 "IR frames: 32FC1 in C, or 16UC1/mono16 raw counts (raw_scale, raw_offset)")
PRESS_EVENTS = Topic("press/events", "deepforge_msgs/msg/PressEvent", LATCHED_EVENTS,
                     "transport, stroke start/end, wait end, quench, abort")
SURFACE_TEMPERATURE = Topic("deepforge/surface_temperature",
                            "deepforge_msgs/msg/SurfaceTemperature", RESULTS,
                            "the 32-point contour extracted at each stroke start")
FIELDS = Topic("deepforge/fields", "deepforge_msgs/msg/MicrostructureField", RESULTS,
               "the soft sensor's predicted six fields y_k")
WAIT_TIME_CMD = Topic("press/wait_time_cmd", "deepforge_msgs/msg/WaitTimeCommand", COMMANDS,
                      "the MPC's wait-time command wt_k with its plan")
GROUND_TRUTH = Topic("plant/ground_truth/fields", "deepforge_msgs/msg/MicrostructureField",
                     RESULTS, "the FE plant's true fields y_k (simulation only)")
# One picture per wait, kept like the other per-stroke results (reliable, transient local), one
# cycle deep: best effort with depth 1 lost a picture whenever the recorder matched the soft
# sensor a moment late or fell behind on a loaded host. Best-effort viewers still match it.
GRAIN_IMAGE_QOS = QosSpec("reliable", "transient_local", 3)
GRAIN_SIZE_IMAGE = Topic("deepforge/grain_size_image", "sensor_msgs/msg/Image", GRAIN_IMAGE_QOS,
                         "predicted grain size as an rgb8 colour map (for Foxglove)")
# The lower die's thermocouple, read at every recorded contour (s0..s3), four per part: kept
# like the per-stroke results, so that a recorder matched a moment late still has every reading.
DIE_TEMPERATURE = Topic("press/die_temperature", "sensor_msgs/msg/Temperature", RESULTS,
                        "the lower die's thermocouple (a point near the die face), C, at s0..s3")
# Measured parts (metallography, hours after the part was forged): kept by their publisher, so
# a controller that starts or is matched later still receives what the lab sent.
MEASUREMENTS_QOS = QosSpec("reliable", "transient_local", 50)
PART_MEASUREMENTS = Topic("quality/part_measurements", "deepforge_msgs/msg/PartMeasurement",
                          MEASUREMENTS_QOS,
                          "grain sizes measured on finished parts (the lab, `deepforge measure`)",
                          publishers=0)
# The controller's correction learned from them, kept like the per-stroke results: a recorder
# matched after the controller started still gets the state it started from.
GRAIN_CORRECTION = Topic("deepforge/grain_correction", "deepforge_msgs/msg/GrainCorrection",
                         RESULTS, "the MPC's learned grain-size bias and planning margin")
DIAGNOSTICS = Topic("/diagnostics", "diagnostic_msgs/msg/DiagnosticArray", RELIABLE,
                    "inference and solve times, model id, fallbacks, stale inputs", publishers=0)
# Absolute, one publisher: the plant in simulation, none on a real cell (several presses in one
# domain remap it to <ns>/clock, one each: launching.NodeGraph(private_clock=True)).
CLOCK = Topic("/clock", "rosgraph_msgs/msg/Clock", CLOCK_QOS,
              "sim time of the press cell (plant node)")

# What the soft sensor node publishes (the press waits for these publishers before a cycle).
SOFT_SENSOR_OUTPUTS: tuple[Topic, ...] = (SURFACE_TEMPERATURE, FIELDS, GRAIN_SIZE_IMAGE)
# What the controller publishes (besides /diagnostics).
MPC_OUTPUTS: tuple[Topic, ...] = (WAIT_TIME_CMD, GRAIN_CORRECTION)
TOPICS: tuple[Topic, ...] = (IR_IMAGE, PRESS_EVENTS, SURFACE_TEMPERATURE, FIELDS, WAIT_TIME_CMD,
                             GROUND_TRUTH, GRAIN_SIZE_IMAGE, DIE_TEMPERATURE, PART_MEASUREMENTS,
                             GRAIN_CORRECTION, DIAGNOSTICS, CLOCK)

# Node names (the executables are <name>_node; see deepforge_ros/executables.py).
PLANT_NODE = "plant"
SOFT_SENSOR_NODE = "soft_sensor"
MPC_NODE = "mpc"
RECORDER_NODE = "recorder"


def recorder_matched_line(topic: str, publishers: int) -> str:
    """The line the recorder prints when ``topic`` (absolute) has a new publisher count.

    ``deepforge run`` starts the press once the soft sensor's and the controller's topics are
    matched, so that no message of theirs reaches the bag late, from a publisher's history,
    with a later log time.
    """
    return f"recording {topic} from {publishers} publisher(s)"


def parse_recorder_matched_line(line: str) -> tuple[str, int] | None:
    """(topic, publishers) of a ``recorder_matched_line``; None for any other line."""
    words = line.split(" ")
    if (len(words) == 5 and words[0] == "recording" and words[2] == "from"
            and words[3].isdigit() and words[4] == "publisher(s)"):
        return words[1], int(words[3])
    return None


def topic_by_name(name: str) -> Topic:
    """The contract entry of a topic name (relative or absolute)."""
    for topic in TOPICS:
        if topic.name == name:
            return topic
    raise KeyError(f"{name!r} is not a topic of the DeepForge graph "
                   f"({', '.join(t.name for t in TOPICS)})")


def split_name(name: str) -> tuple[str, str] | None:
    """Split an absolute topic name into (namespace, contract name).

    For example ('/press1', 'press/events') or ('', '/clock'); None for a topic outside the
    contract. Longest names match first.
    """
    for topic in sorted(TOPICS, key=lambda t: len(t.name), reverse=True):
        if topic.name.startswith("/"):
            if name == topic.name:
                return "", topic.name
        elif name.endswith("/" + topic.name):
            return name[: -len(topic.name) - 1], topic.name
    return None


def resolve(name: str, namespace: str) -> str:
    """The absolute name of a topic in a namespace ("" or "/" = the root)."""
    if name.startswith("/"):
        return name
    ns = namespace.strip("/")
    return f"/{ns}/{name}" if ns else f"/{name}"
