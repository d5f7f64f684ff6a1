"""`deepforge measure FILE.csv`: send measured parts to a press's controller.

The lab's grain sizes of finished parts (metallography, hours after forging) go onto
``quality/part_measurements`` of the press's namespace, one ``deepforge_msgs/PartMeasurement``
per part, reliable and transient local. The controller (``mpc_node``) compares each with the
soft sensor's final prediction of the part and updates the press's correction
(``deepforge/grain_correction``).

The CSV file, one row per measured position (``control.correction.read_measurements_csv``)::

    workpiece_id,row,col,grain_size_um,method,measured_at,press_id
    press1-20261222T051025-000001,10,0,33.4,ASTM E112 linear intercept,2026-12-22T09:00:00Z,
    press1-20261222T051025-000001,10,5,34.1,ASTM E112 linear intercept,2026-12-22T09:00:00Z,

``workpiece_id``, ``row`` (node row, 0 at the lower die .. 20 at the top), ``col`` (node
column, 0 on the axis .. 10 at the outer surface) and ``grain_size_um`` (the mean grain size
at that node, um) are required; ``method``, ``measured_at`` (ISO 8601 or Unix seconds) and
``press_id`` (empty: the receiving press) are optional. The rows of one workpiece form one
measurement, in the file's order; only positions in field A count for the correction.

The file is read and checked completely before anything is sent: a bad file is one line on
stderr and exit status 2, and nothing is published. Then the command joins the ROS graph of
the environment (``ROS_DOMAIN_ID``, ``ROS_AUTOMATIC_DISCOVERY_RANGE``), waits until the
controller (a subscriber node named ``mpc`` in the namespace; ``--controller ''``: any
subscriber) is matched, publishes the measurements, waits until every matched subscriber has
acknowledged them, prints one line per measurement and exits 0; exit status 1 when no
controller was matched or the delivery was not acknowledged within ``--timeout``.

``--key LAB.key`` signs every measurement with the lab's Ed25519 private key (``deepforge keys
generate DIR --name lab``); a controller started with ``measurement_public_keys`` (the lab's
``.pub``) applies only measurements that verify with it. A signed row without ``press_id`` is
signed for the press of ``--namespace`` (``press1``), so that no other press trusting the same
lab key applies it; give ``press_id`` in the file when the controller's ``press_id`` is not
its namespace. A key file that cannot be used is exit status 2, and nothing is published.
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import replace
from typing import Any

from deepforge_ros.graph import topics

NODE_NAME = "deepforge_measure"
SETTLE_S = 0.3  # after matching: let the subscriber's side of discovery finish too


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the options of ``deepforge measure`` to its parser."""
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.description = (__doc__ or "").split("\n", 2)[2].strip()
    parser.add_argument("csv", metavar="FILE.csv", help="the measurements: columns "
                        "workpiece_id,row,col,grain_size_um[,method,measured_at,press_id]")
    parser.add_argument("--namespace", default="press1",
                        help="ROS namespace of the press (default press1)")
    parser.add_argument("--timeout", type=float, default=30.0, metavar="S",
                        help="give up after this many seconds without a controller or "
                        "without the acknowledgements (default 30)")
    parser.add_argument("--controller", default=topics.MPC_NODE, metavar="NODE",
                        help="wait for a subscriber node of this name in the namespace "
                        f"(default {topics.MPC_NODE}; '' = any subscriber)")
    parser.add_argument("--key", default="", metavar="LAB.key",
                        help="sign the measurements with this Ed25519 private key file (mode "
                        "0600); default: unsigned")


def _controller_matched(node: Any, topic: str, controller: str, namespace: str) -> bool:
    """Whether the controller's subscription of ``topic`` is there (any one without a name)."""
    infos = node.get_subscriptions_info_by_topic(topic)
    if not controller:
        return bool(infos)
    return any(info.node_name == controller and info.node_namespace.rstrip("/")
               == namespace.rstrip("/") for info in infos)


def _describe(measurement: Any) -> str:
    values = measurement.grain_size_um
    method = f", {measurement.method}" if measurement.method else ""
    signed = (f", signed by key {measurement.key_id} for press "
              f"{measurement.press_id or 'any'}" if measurement.key_id else ", unsigned")
    return (f"{measurement.workpiece_id}: {len(values)} position(s), {min(values):.2f}-"
            f"{max(values):.2f} um{method}{signed}")


def run(args: argparse.Namespace) -> int:
    """Read the CSV, publish its measurements and wait for their delivery.

    Exit status: 0 when delivered, 1 when no controller was matched or the delivery was not
    acknowledged in time, 2 for a bad file or bad options.
    """
    from deepforge_ros.control.correction import MeasurementError, read_measurements_csv
    from deepforge_ros.graph.auth import KeyFileError, MeasurementSigner
    from deepforge_ros.graph.learning import press_id_of

    try:
        if not args.timeout > 0:
            raise MeasurementError(f"--timeout must be > 0, got {args.timeout:g}")
        measurements = read_measurements_csv(args.csv)
        if args.key:
            # A signature binds the press: a row without press_id is signed for the press of
            # --namespace, so the signed measurement is refused by every other press.
            signer = MeasurementSigner.from_file(args.key)
            press = press_id_of("/" + args.namespace.strip("/"))
            measurements = [signer.sign(replace(m, press_id=m.press_id or press))
                            for m in measurements]
    except (MeasurementError, KeyFileError) as error:
        print(f"deepforge measure: {error}", file=sys.stderr)
        return 2
    import rclpy

    namespace = "/" + args.namespace.strip("/") if args.namespace.strip("/") else "/"
    rclpy.init(args=None)
    try:
        node = rclpy.create_node(NODE_NAME, namespace=namespace)
        try:
            return _send(node, measurements, args, namespace)
        finally:
            node.destroy_node()
    except KeyboardInterrupt:
        return 130
    finally:
        rclpy.try_shutdown()


def _send(node: Any, measurements: list[Any], args: argparse.Namespace, namespace: str) -> int:
    from deepforge_msgs.msg import PartMeasurement
    from rclpy.duration import Duration

    from deepforge_ros.nodes import convert
    from deepforge_ros.nodes.common import qos_profile

    topic = topics.PART_MEASUREMENTS
    publisher = node.create_publisher(PartMeasurement, topic.name, qos_profile(topic.qos))
    resolved = publisher.topic_name
    who = f"{namespace.rstrip('/')}/{args.controller}" if args.controller else "a subscriber"
    deadline = time.monotonic() + float(args.timeout)
    # The controller is in the graph, and every subscriber the graph shows is matched.
    while not (_controller_matched(node, resolved, args.controller, namespace)
               and publisher.get_subscription_count() >= max(node.count_subscribers(resolved),
                                                             1)):
        if time.monotonic() > deadline:
            print(f"deepforge measure: no {who} subscribed to {resolved} within "
                  f"{args.timeout:g} s (is the controller running in this namespace and on "
                  "this ROS_DOMAIN_ID?); nothing was published", file=sys.stderr)
            return 1
        time.sleep(0.05)
    time.sleep(SETTLE_S)
    for measurement in measurements:
        msg = convert.measurement_to_msg(measurement, time.time_ns(), "lab")
        publisher.publish(msg)
        # One at a time: a reliable history holds the last 50 only.
        left = max(deadline - time.monotonic(), 0.1)
        if not publisher.wait_for_all_acked(Duration(nanoseconds=int(left * 1e9))):
            print(f"deepforge measure: {measurement.workpiece_id}: not acknowledged by every "
                  f"subscriber of {resolved} within {args.timeout:g} s", file=sys.stderr)
            return 1
        print(f"{_describe(measurement)} -> {resolved}", flush=True)
    return 0
