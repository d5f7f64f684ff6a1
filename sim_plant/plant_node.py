"""``plant_node``: the simulated press cell (FE plant + IR camera) as a ROS 2 node.

Runs forging cycles of a scenario on the FE plant and publishes what a real cell would: IR
frames (``ir_camera/image``), press events (``press/events``), the lower die's thermocouple
(``press/die_temperature``, ``sensor_msgs/Temperature`` in C, at every recorded contour s0..s3,
stamped with the sim time), the sim time (``/clock``), and, as a simulator only can, the true
fields (``plant/ground_truth/fields``). It applies the wait-time
commands it receives (``press/wait_time_cmd``) through ``CommandGate``: bounds, workpiece,
stroke and lateness checks; a rejected or missing command leaves the safe default in force,
with a warning on ``/diagnostics``.

Authentication: with ``command_public_keys`` (the controller's Ed25519 public key files) the
press applies only commands signed by one of them, each sequence number once (unsigned, forged,
changed or replayed commands are rejected with the reason, an ERROR on ``/diagnostics``). The
rejections are also recorded in the detail of the next ``WAIT_END`` (or ``QUENCH``) event.
Without keys it runs, and warns on every status that commands are not authenticated. Every
``diagnostics_period_s`` it checks the graph: a second publisher of ``press/wait_time_cmd`` or
a second node with the controller's name is an ERROR.

Time: the plant owns the sim clock. ``mode: realtime`` advances it at ``real_time_factor`` x
wall time (ticks at ``clock_rate_hz``); the FE computations themselves take no sim time.
``mode: lockstep`` (tests) jumps the clock and, before each wait, holds until the command for
that wait has arrived or ``command_timeout_s`` (wall) has passed: fast and deterministic.

Dies: the plant's dies conduct heat and are carried from part to part: part n + 1 starts from
the dies part n left, after the handling time (``DieSteel.handling_time_s``, which also passes on
the sim clock between two parts) and its transport. The first part's dies (``die_start``) are
those of steady production (``Plant.production_dies``), or soaked at ``die_preheat_c``
(``preheated``); ``scenario`` (the default) takes the production run's preheat for a
``production-N`` scenario and steady production for every other.

Lab: with ``lab_every_n`` = N > 0 a simulated metallography lab measures every N-th finished
part on the plant's true final grain-size field, at every node of field A, and publishes it on
``quality/part_measurements`` when ``lab_delay_parts`` more parts have finished (the lab takes
hours), or at the end of the run (``deepforge_ros.graph.learning.SimulatedLab``); every
pending measurement is published and acknowledged before the node exits. With
``lab_signing_key`` the lab signs its measurements (``graph.auth.MeasurementSigner``), as a
real lab client signs with ``deepforge measure --key``.

The cycle's state machine, its sim clock and its worker loop are plain Python
(``deepforge_ros.graph.press_cycle.PressCycle``, unit-tested in one process); this node adapts
them: it is the cycle's ports (clock, events, frames, true fields) and feeds it the commands.
"""

from __future__ import annotations

import threading
import time
from dataclasses import replace
from typing import Any

import numpy as np
from deepforge_msgs.msg import MicrostructureField, PartMeasurement, PressEvent, WaitTimeCommand
from rclpy.duration import Duration
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import Image, Temperature

from deepforge_ros import layout
from deepforge_ros.graph import auth, topics
from deepforge_ros.graph.data import GROUND_TRUTH_MODEL_ID, Event, Fields, Phase, Source
from deepforge_ros.graph.learning import DEFAULT_LAB_METHOD, SimulatedLab
from deepforge_ros.graph.press import (
    NOT_AUTHENTICATED_WARNING,
    CommandGate,
    PressLimits,
)
from deepforge_ros.graph.press_cycle import ClockSettings, CycleRecipe, PressCycle
from deepforge_ros.ir.image import ENCODINGS
from deepforge_ros.nodes import convert
from deepforge_ros.nodes.common import (
    ERROR,
    OK,
    WARN,
    DeepForgeNode,
    Param,
    one_of,
    publisher_names,
    qos_profile,
    run_node,
    usage,
)
from sim_plant.scenarios import PRODUCTION_RUNS, SUITES, Scenario
from sim_plant.variation import NOMINAL, VARIANTS

NS = 1_000_000_000
SCENARIOS = (*SUITES, *PRODUCTION_RUNS, "custom")
DIE_STARTS = ("scenario", "production", "preheated")
THERMOCOUPLE_FRAME = "lower_die_thermocouple"
# The simulated thermocouple reads the die model's temperature at its point exactly; 0 is
# sensor_msgs/Temperature's "variance unknown" (a real sheathed type K: about +-2.2 K, class 2).
THERMOCOUPLE_VARIANCE_K2 = 0.0
LAB_ACK_TIMEOUT_S = 10.0  # the end of a run: wait this long for the last measurements' acks

PARAMS = (
    Param("mode", "realtime (sim clock at real_time_factor) or lockstep (tests)",
          check=one_of("realtime", "lockstep")),
    Param("real_time_factor", "sim seconds per wall second (realtime mode)", 0.01, 1000.0),
    Param("clock_rate_hz", "/clock ticks per wall second (realtime mode)", 1.0, 1000.0),
    Param("command_timeout_s", "lockstep: wall time to wait for a command before the default",
          0.01, 600.0),
    Param("scenario", f"cycles to run: {', '.join(SCENARIOS)} (custom = the parameters below)",
          check=one_of(*SCENARIOS), read_only=True),
    Param("cycles", "number of workpieces (scenario cases are repeated in order)", 1, 1_000_000,
          read_only=True),
    Param("oven_temperature_c", "custom scenario: true billet temperature out of the oven",
          layout.OVEN_TEMPERATURE_C.low, layout.OVEN_TEMPERATURE_C.high),
    Param("nominal_oven_temperature_c", "oven set point reported in the events",
          layout.OVEN_TEMPERATURE_C.low, layout.OVEN_TEMPERATURE_C.high),
    Param("transport_time_s", "custom scenario: transport time", layout.TRANSPORT_TIME_S.low,
          layout.TRANSPORT_TIME_S.high),
    Param("forced_first_wait_s", "custom scenario: a stalled handler forces wait 1 (< 0: none)",
          -1.0, layout.WAIT_TIME_S.high),
    Param("ir_noise_k", "custom scenario: IR sensor noise sigma", 0.0, 20.0),
    Param("upsetting_time_s", "upsetting time of every stroke", layout.UPSETTING_TIME_S.low,
          layout.UPSETTING_TIME_S.high),
    Param("min_wait_s", "shortest wait the press accepts", 0.1, layout.WAIT_TIME_S.high),
    Param("max_wait_s", "longest wait the press accepts", 0.1, layout.WAIT_TIME_S.high),
    Param("default_wait_s", "safe default wait (nominal recipe) when no valid command",
          0.1, layout.WAIT_TIME_S.high),
    Param("image_encoding", "IR frames as 32FC1 (C) or 16UC1 / mono16 raw counts",
          check=one_of(*ENCODINGS)),
    Param("raw_scale", "raw frames: counts per kelvin", 1e-6, 1e6),
    Param("raw_offset", "raw frames: the count that reads 0 C", -1e6, 1e6),
    Param("publish_ground_truth", "publish the plant's true fields (simulation only)"),
    Param("expected_nodes", "node names to wait for before the first cycle"),
    Param("graph_wait_s", "longest wait for them (then the press runs on defaults)",
          0.0, 600.0),
    Param("exit_when_done", "shut the node down after the last cycle"),
    Param("diagnostics_period_s", "period of the /diagnostics status", 0.1, 60.0),
    Param("die_start", "the first part's dies: scenario (a production run's preheat, else "
          "steady production), production (steady production) or preheated (die_preheat_c)",
          check=one_of(*DIE_STARTS), read_only=True),
    Param("die_preheat_c", "preheated dies: their uniform temperature, C (< 0: the production "
          "run's, else the die steel's preheat)", -1.0, 600.0, read_only=True),
    Param("press", "the press simulated: nominal, or a press of the variant suite "
          f"({', '.join(VARIANTS)}): its plant, its dies in production and its camera's "
          "emissivities", check=one_of("nominal", *VARIANTS), read_only=True),
    Param("command_public_keys", "Ed25519 public key files of the controller(s) whose signed "
          "commands are applied, comma-separated; empty = commands are not authenticated",
          read_only=True),
    Param("lab_every_n", "simulated lab: measure every N-th finished part (parts N, 2N, ...) "
          "on the true final grain size at every node of field A; 0 = no lab", 0, 1_000_000,
          read_only=True),
    Param("lab_delay_parts", "simulated lab: the measurement of part i is published when part "
          "i + this has finished, or at the end of the run", 0, 1_000_000, read_only=True),
    Param("lab_method", f"simulated lab: the method its measurements name (default "
          f"{DEFAULT_LAB_METHOD!r})", read_only=True),
    Param("lab_signing_key", "simulated lab: Ed25519 private key file (mode 0600) its "
          "measurements are signed with; empty = unsigned", read_only=True),
)


class PlantNode(DeepForgeNode):
    """The press cell node: ``PressCycle`` on the FE plant, adapted to ROS (module docstring).

    The node is also the cycle's output: ``clock``, ``event``, ``frame``, ``truth`` and
    ``no_command`` publish what the cycle reports.
    """

    def __init__(self) -> None:
        super().__init__(topics.PLANT_NODE, PARAMS)
        from sim_plant.dataset import press_plant
        from sim_plant.material import DEFAULT_MATERIAL
        from sim_plant.process import Plant, PlantSettings

        name = str(self.param("press"))
        self.press_variant = None if name == "nominal" else VARIANTS[name]
        self.press_dies: Any = None
        if self.press_variant is None:
            self.plant = Plant()
        else:
            self.plant, self.press_dies = press_plant(self.press_variant, PlantSettings(),
                                                      DEFAULT_MATERIAL)
            self.get_logger().info(f"simulating press {name}: "
                                   f"{self.press_variant.vector().round(4).tolist()}")
        self.dies = CarriedDies(self.plant, self._first_dies)
        keys = auth.load_public_keys(auth.split_paths(str(self.param("command_public_keys"))))
        self.gate = CommandGate(self._limits(self.values()),
                                auth.CommandVerifier(keys) if keys else None)
        self.graph_problem = ""
        self.counts = {"cycles": 0, "commands": 0, "rejected": 0, "unauthenticated": 0,
                       "defaults": 0, "waits_without_command": 0}
        self.last_rejection = ""
        self.stop = threading.Event()
        self.done = threading.Event()
        self.cycle = PressCycle(self.dies, self, self.gate, self._clock_settings,
                                lambda: float(self.param("nominal_oven_temperature_c")),
                                stop=self.stop)
        self.clock_pub = self.publisher(topics.CLOCK, Clock)
        self.image_pub = self.publisher(topics.IR_IMAGE, Image)
        self.event_pub = self.publisher(topics.PRESS_EVENTS, PressEvent)
        self.truth_pub = self.publisher(topics.GROUND_TRUTH, MicrostructureField)
        self.die_pub = self.publisher(topics.DIE_TEMPERATURE, Temperature)
        self.measurement_pub = self.publisher(topics.PART_MEASUREMENTS, PartMeasurement)
        self.final_grain: dict[str, Any] = {}  # true final grain size, until the quench
        # Volatile: a restarted press must not act on commands kept from before its restart.
        self.command_sub = self.create_subscription(
            WaitTimeCommand, topics.WAIT_TIME_CMD.name, self.on_command,
            qos_profile(replace(topics.WAIT_TIME_CMD.qos, durability="volatile")))
        self.command_topic = self.command_sub.topic_name
        self.create_timer(float(self.param("diagnostics_period_s")), self.on_diagnostics)
        self.add_post_set_parameters_callback(lambda _c: self._reconfigure())
        press = self.get_namespace().strip("/").replace("/", "-") or "press"
        self.press = press
        from deepforge_ros.spec import load_spec

        lab_key = str(self.param("lab_signing_key"))
        lab_signer = auth.MeasurementSigner.from_file(lab_key) if lab_key else None
        self.lab = SimulatedLab(int(self.param("lab_every_n")),
                                int(self.param("lab_delay_parts")),
                                str(self.param("lab_method")) or DEFAULT_LAB_METHOD,
                                load_spec(), press, lab_signer)
        # Workpiece ids stay unique across restarts of the press: a controller that kept the
        # history of "press1-000001" must not take a new billet for that finished one.
        self.session = time.strftime("%Y%m%dT%H%M%S", time.gmtime())
        if keys:
            self.get_logger().info(f"commands are authenticated: trusted key id(s) "
                                   f"{', '.join(sorted(keys))}")
        else:
            self.get_logger().warning(f"{NOT_AUTHENTICATED_WARNING}: no command_public_keys "
                                      "configured, any participant on the domain can set a wait")
        self.worker = threading.Thread(target=self._run, name="press-cycles", daemon=True)
        self.worker.start()

    # ------------------------------------------------------------------ configuration
    @staticmethod
    def _limits(v: dict[str, Any]) -> PressLimits:
        return PressLimits(float(v["min_wait_s"]), float(v["max_wait_s"]),
                           float(v["default_wait_s"]))

    def check_config(self, values: dict[str, Any]) -> str | None:
        """Refuse invalid press limits and an ``expected_nodes`` that is not a list of names."""
        try:
            self._limits(values)
        except ValueError as error:
            return f"press limits refused: {error}"
        if not all(isinstance(n, str) for n in values["expected_nodes"]):
            return "expected_nodes must be a list of node names"
        return None

    def _reconfigure(self) -> None:
        self.cycle.set_limits(self._limits(self.values()))

    def _clock_settings(self) -> ClockSettings:
        return ClockSettings(str(self.param("mode")), float(self.param("real_time_factor")),
                             float(self.param("clock_rate_hz")),
                             float(self.param("command_timeout_s")))

    def scenarios(self) -> list[Scenario]:
        """The scenarios to run: a suite, a production run's parts, or the ``custom`` one."""
        name = self.param("scenario")
        if name in PRODUCTION_RUNS:
            return PRODUCTION_RUNS[name].scenarios(int(self.param("cycles")))
        if name != "custom":
            return list(SUITES[name]())
        forced = float(self.param("forced_first_wait_s"))
        return [Scenario("custom", float(self.param("oven_temperature_c")),
                         float(self.param("transport_time_s")), forced if forced >= 0 else None,
                         float(self.param("ir_noise_k")),
                         _three(float(self.param("upsetting_time_s"))))]

    def _first_dies(self) -> Any:
        """The first part's dies (``die_start``, ``die_preheat_c``); None: isothermal dies."""
        if self.plant.dies is None:
            return None
        start = str(self.param("die_start"))
        run = PRODUCTION_RUNS.get(str(self.param("scenario")))
        if start == "scenario":
            start = "preheated" if run is not None else "production"
        if start == "production":
            if self.press_dies is not None:  # a press of the variant suite: its own state
                return self.press_dies.copy()
            return self.plant.production_dies()
        preheat = float(self.param("die_preheat_c"))
        if preheat < 0.0:
            preheat = (self.plant.material.die.preheat_c
                       if run is None or run.die_preheat_c is None else run.die_preheat_c)
        return self.plant.preheated_dies(preheat)

    # ------------------------------------------------------------------ commands
    def on_command(self, msg: WaitTimeCommand) -> None:
        """A wait-time command: offer it to the cycle; a rejection is counted and reported."""
        command = convert.command_from_msg(msg)
        self.counts["commands"] += 1
        offer = self.cycle.offer(command)
        reason, forged = offer.reason, offer.forged
        if reason is not None:
            self.counts["rejected"] += 1
            self.counts["unauthenticated"] += forged
            self.last_rejection = reason
            self.report(ERROR if forged else WARN,
                        f"command rejected: {reason} (for {command.workpiece_id[:80]!r} wait "
                        f"{command.stroke_index})", self._values(), "commands")

    # ------------------------------------------------------------------ ports of the cycle
    def clock(self, stamp_ns: int) -> None:
        """Publish the sim time on /clock."""
        msg = Clock()
        msg.clock = convert.to_stamp(stamp_ns)
        self.clock_pub.publish(msg)

    def event(self, event: Event) -> None:
        """Publish a press event; at a quench, the lab's measurements that are due."""
        self.event_pub.publish(convert.event_to_msg(event, self.press))
        if event.phase == Phase.QUENCH:
            grain = self.final_grain.pop(event.workpiece_id, None)
            if grain is not None:
                try:
                    due = self.lab.part_finished(event.workpiece_id, grain, event.stamp_ns)
                except ValueError as error:  # a true field no lab could measure: say so
                    self.get_logger().warning(f"lab: {error}")
                    due = []
                self._publish_measurements(due)

    def _publish_measurements(self, measurements: list[Any]) -> None:
        for measurement in measurements:
            self.measurement_pub.publish(convert.measurement_to_msg(
                measurement, self.cycle.sim_ns, "lab"))
            self.get_logger().info(f"lab: {measurement.workpiece_id} measured at "
                                   f"{len(measurement.grain_size_um)} nodes of field A")

    def frame(self, camera: Any, state: Any, stamp_ns: int) -> None:
        """Render the workpiece's surface through the camera and publish the IR frame."""
        image = camera.render_plant(self.plant.mesh, state.coords, state.temperature_c)
        self.image_pub.publish(convert.temperature_image(
            image, stamp_ns, str(self.param("image_encoding")),
            float(self.param("raw_scale")), float(self.param("raw_offset"))))
        # A frame is taken at every recorded contour s0..s3: so is the die thermocouple.
        self.die_temperature(state, stamp_ns)

    def die_temperature(self, state: Any, stamp_ns: int) -> None:
        """Publish the die thermocouple's reading at the state's last recorded contour."""
        if not state.die_thermocouple_c:
            return
        msg = Temperature(temperature=float(state.die_thermocouple_c[-1]),
                          variance=THERMOCOUPLE_VARIANCE_K2)
        msg.header.stamp = convert.to_stamp(stamp_ns)
        msg.header.frame_id = THERMOCOUPLE_FRAME
        self.die_pub.publish(msg)

    def truth(self, workpiece_id: str, k: int, state: Any, stamp_ns: int) -> None:
        """Publish the true fields at the end of wait k (with ``publish_ground_truth``)."""
        if k == layout.N_STROKES and self.lab.enabled:  # the lab measures the final field
            self.final_grain[workpiece_id] = np.array(state.states[-1][layout.GRAIN_SIZE])
        if self.param("publish_ground_truth"):
            self.truth_pub.publish(convert.fields_to_msg(Fields(
                stamp_ns, workpiece_id, k, Source.GROUND_TRUTH, GROUND_TRUTH_MODEL_ID,
                np.asarray(state.states[-1], dtype=np.float32))))

    # ------------------------------------------------------------------ the cycles
    def _wait_for_graph(self) -> None:
        expected = [str(n) for n in self.param("expected_nodes")]
        deadline = time.monotonic() + float(self.param("graph_wait_s"))
        ns = self.get_namespace()
        while not self.stop.is_set() and time.monotonic() < deadline:
            present = {name for name, space in self.get_node_names_and_namespaces()
                       if space == ns}
            matched = all(pub.get_subscription_count() >= self.count_subscribers(pub.topic_name)
                          for pub in (self.image_pub, self.event_pub, self.truth_pub,
                                      self.measurement_pub))
            # The controller's and the soft sensor's endpoints exist (created before their
            # warm-up; a node's name is visible before, while it loads its model), so their
            # publishers are being matched to the recorder while they warm up: a best-effort
            # topic (the grain-size image) published before that match would not be recorded.
            controller = self.count_publishers(self.command_topic) >= ("mpc" in expected)
            sensor = all(self.count_publishers(self.resolve_topic_name(t.name))
                         >= ("soft_sensor" in expected) for t in topics.SOFT_SENSOR_OUTPUTS)
            if set(expected) <= present and matched and controller and sensor:
                time.sleep(0.5)  # let the last matches settle
                return
            time.sleep(0.05)
        if expected and not self.stop.is_set():
            self.get_logger().warning(f"started without all of {expected}: the press runs on "
                                      "its defaults where no command arrives")

    def _run(self) -> None:

        try:
            self._wait_for_graph()
            self.cycle.run_cycles(int(self.param("cycles")), self.scenarios(),
                                  self._workpiece_id, self._camera,
                                  self.plant.material.die.handling_time_s)
        except Exception as error:  # noqa: BLE001 - reported, then the node stays up
            self.get_logger().error(f"press cycle failed: {type(error).__name__}: {error}")
            self.diagnose(WARN, f"press cycle failed: {error}", self._values(), "cycles")
        finally:
            if not self.stop.is_set():
                self._flush_lab()
            self.done.set()
            if self.param("exit_when_done") and not self.stop.is_set():
                time.sleep(1.0)  # let reliable messages reach every subscriber
                self.get_logger().info("all cycles done: shutting down")
                self.context.try_shutdown()

    def _flush_lab(self) -> None:
        """The end of the run: publish every pending measurement and wait for its delivery."""
        pending = self.lab.flush(self.cycle.sim_ns)
        try:
            self._publish_measurements(pending)
            if self.lab.enabled and not self.measurement_pub.wait_for_all_acked(
                    Duration(nanoseconds=int(LAB_ACK_TIMEOUT_S * NS))):
                self.get_logger().warning("lab: not every subscriber acknowledged the last "
                                          f"measurements within {LAB_ACK_TIMEOUT_S:g} s")
        except Exception as error:  # noqa: BLE001 - the context may be shutting down
            self.get_logger().warning(f"lab: last measurements not published: {error}")

    def _workpiece_id(self, n: int) -> str:
        return f"{self.press}-{self.session}-{n + 1:06d}"

    def _camera(self, scenario: CycleRecipe, n: int) -> Any:
        from sim_plant.camera import IRCamera

        self.get_logger().info(f"{self._workpiece_id(n)}: {scenario.name}")
        settings = (self.press_variant or NOMINAL).camera_settings(
            float(getattr(scenario, "ir_noise_k", 0.0)))  # the press's emissivities
        return IRCamera(settings, seed=int(getattr(scenario, "seed", 0)) + n)

    # ------------------------------------------------------------------ status
    def _values(self) -> dict[str, Any]:
        lat = np.asarray(self.cycle.latencies_ms[-200:])
        counts = {**self.counts, "cycles": self.cycle.cycles_done,
                  "defaults": self.cycle.defaults}
        return {**counts, "sim_time_s": f"{self.cycle.sim_ns / NS:.3f}",
                "command_latency_median_ms": f"{np.median(lat):.2f}" if lat.size else "nan",
                "command_latency_max_ms": f"{lat.max():.2f}" if lat.size else "nan",
                "last_rejection": self.last_rejection}

    def no_command(self, workpiece: str, k: int, wait_s: float, detail: str) -> None:
        """Wait k ran without a command for it: count it and warn."""
        self.counts["waits_without_command"] += 1
        self.report(WARN, f"{workpiece} wait {k} ran {wait_s:g} s {detail}", self._values(),
                    "commands")

    def diagnose(self, level: int | bytes, message: str, values: dict[str, Any] | None = None,
                 what: str = "") -> None:
        """Every status of an unauthenticated press is at least a WARN and says so."""
        if not self.gate.authenticated:
            level = max(_level(level), _level(WARN))
            message = f"{message}; {NOT_AUTHENTICATED_WARNING}"
        super().diagnose(level, message, values, what)

    def graph_check(self) -> str:
        """What is wrong with the command path's graph ("" = nothing).

        More than one publisher of the press's command topic, or more than one node with the
        controller's name.
        """
        problems = []
        names = publisher_names(self, self.command_topic)
        if len(names) > 1:
            problems.append(f"{len(names)} publishers on {self.command_topic}: "
                            f"{', '.join(names)}")
        ns = self.get_namespace()
        controllers = sum(1 for name, space in self.get_node_names_and_namespaces()
                          if name == topics.MPC_NODE and space == ns)
        if controllers > 1:
            problems.append(f"{controllers} nodes named {ns.rstrip('/')}/{topics.MPC_NODE}")
        return "; ".join(problems)

    def on_diagnostics(self) -> None:
        """Check the command path's graph and publish the press's status."""
        problem = self.graph_check()
        if problem != self.graph_problem:
            if problem:
                self.get_logger().error(f"command path: {problem}")
            elif self.graph_problem:
                self.get_logger().info("command path: one publisher again")
            self.graph_problem = problem
        if problem:
            self.diagnose(ERROR, f"command path: {problem}", self._values(), "graph")
        level = (WARN if self.counts["rejected"] or self.cycle.defaults
                 or self.counts["waits_without_command"] else OK)
        if self.counts["unauthenticated"] or problem:
            level = ERROR
        self.diagnose(level, "cycles done" if self.done.is_set() else "running",
                      self._values())

    def close(self) -> None:
        """Stop the cycle's worker thread (waking it), then close the node."""
        self.stop.set()
        with self.cycle.lock:
            self.cycle.lock.notify_all()
        self.worker.join(timeout=5.0)
        super().close()


class CarriedDies:
    """The plant with its dies carried from part to part: the cycle's ``CyclePlant``.

    ``start`` forges from the dies the previous part left (after ``Plant.handle``), the first
    part from ``first_dies()`` (asked for when the first billet leaves the oven: steady
    production takes seconds to compute). A part whose cycle was stopped before its third wait
    leaves the dies as they were at its start.
    """

    def __init__(self, plant: Any, first_dies: Any) -> None:
        self.plant = plant
        self.first_dies = first_dies
        self.next_dies: Any = None
        self.parts = 0  # parts that left the press

    def start(self, oven_temperature_c: float, transport_time_s: float) -> Any:
        """A billet after its transport, on the carried dies."""
        if self.parts == 0 and self.next_dies is None:
            self.next_dies = self.first_dies()
        return self.plant.start(oven_temperature_c, transport_time_s, self.next_dies)

    def stroke(self, state: Any, upsetting_time_s: float) -> None:
        """The next stroke, in place."""
        self.plant.stroke(state, upsetting_time_s)

    def wait(self, state: Any, wait_time_s: float) -> None:
        """The next wait, in place; after the third the dies are handled for the next part."""
        self.plant.wait(state, wait_time_s)
        if state.waits_done == layout.N_STROKES:
            self.parts += 1
            if state.dies is not None:
                self.next_dies = self.plant.handle(state.dies)


def _level(level: int | bytes) -> int:
    return level[0] if isinstance(level, bytes) else int(level)


def _three(value: float) -> tuple[float, float, float]:
    return (value, value, value)


def main(args: list[str] | None = None) -> int:
    """Run ``plant_node``; returns the exit status."""
    help_text = usage("plant_node", topics.PLANT_NODE, PARAMS, __doc__ or "")
    return run_node(PlantNode, args, help_text)


if __name__ == "__main__":
    raise SystemExit(main())
