"""A hostile participant on the press's domain, in its own OS process (tests/test_command_auth.py).

    attacker.py forge NAMESPACE NODE_NAME WAIT_S [IGNORE_S ...]
        copies every wait-time command it sees, field by field (signature included), changes
        ``wait_time_s`` (and the plan's first entry, so the press's plan check passes) to
        WAIT_S and republishes it 50 ms later, once per (workpiece, wait); commands whose wait
        is WAIT_S or one of IGNORE_S (other attackers' forgeries) are not copied.
    attacker.py replay NAMESPACE NODE_NAME [IGNORE_S ...]
        keeps every signed command it sees; when the command for wait k arrives, it publishes
        the recorded one for wait k-1 again, unchanged (a replay of a genuine signed command).

Prints "ready" once its endpoints exist, then one JSON line per message it sent. Exits on
SIGINT/SIGTERM or after 300 s, so a broken test cannot leave it running.
"""

from __future__ import annotations

import array
import copy
import json
import signal
import sys
import time

import rclpy
from deepforge_msgs.msg import WaitTimeCommand
from rclpy.executors import ExternalShutdownException

from deepforge_ros.graph import topics
from deepforge_ros.nodes.common import qos_profile

LIFETIME_S = 300.0
DELAY_S = 0.05


def main() -> int:
    mode, namespace, name = sys.argv[1], sys.argv[2], sys.argv[3]
    rest = [float(v) for v in sys.argv[4:]]
    forged_wait = rest[0] if mode == "forge" else None
    ignore = set(rest)
    rclpy.init()
    node = rclpy.create_node(name, namespace=namespace)
    qos = qos_profile(topics.WAIT_TIME_CMD.qos)
    pub = node.create_publisher(WaitTimeCommand, topics.WAIT_TIME_CMD.name, qos)
    done: set[tuple[str, int]] = set()
    kept: dict[tuple[str, int], WaitTimeCommand] = {}

    def send(msg: WaitTimeCommand, what: str) -> None:
        time.sleep(DELAY_S)
        pub.publish(msg)
        print(json.dumps({"sent": what, "workpiece_id": msg.workpiece_id,
                          "stroke_index": int(msg.stroke_index),
                          "wait_time_s": float(msg.wait_time_s),
                          "sequence": int(msg.sequence)}), flush=True)

    def on_command(msg: WaitTimeCommand) -> None:
        key = (msg.workpiece_id, int(msg.stroke_index))
        if float(msg.wait_time_s) in ignore:
            return
        if forged_wait is not None:
            if key in done:
                return
            done.add(key)
            forged = copy.deepcopy(msg)
            forged.wait_time_s = forged_wait
            plan = list(msg.planned_wait_times_s) or [forged_wait]
            forged.planned_wait_times_s = array.array("d", [forged_wait, *plan[1:]])
            send(forged, "forged")
        elif len(msg.signature) and key not in kept:
            kept[key] = copy.deepcopy(msg)
            old = kept.get((key[0], key[1] - 1))
            if old is not None:
                send(old, "replayed")

    node.create_subscription(WaitTimeCommand, topics.WAIT_TIME_CMD.name, on_command, qos)
    signal.signal(signal.SIGTERM, lambda *_: rclpy.try_shutdown())
    print("ready", flush=True)
    deadline = time.monotonic() + LIFETIME_S
    try:
        while rclpy.ok() and time.monotonic() < deadline:
            rclpy.spin_once(node, timeout_sec=0.1)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
