"""Three presses in one ROS domain at once, each a namespaced graph of four processes with its
own sim clock (``/clock`` remapped into the namespace) and its own bag: no cross-talk."""

from __future__ import annotations

import os
import time
from pathlib import Path

from deepforge_ros.commands.run import bag_messages
from deepforge_ros.graph import topics
from deepforge_ros.io import run_report
from deepforge_ros.launching import NodeGraph

PRESSES = ("press_a", "press_b", "press_c")
SCENARIO = {  # a different part on each press
    "press_a": {"oven_temperature_c": 1200.0, "forced_first_wait_s": -1.0},
    "press_b": {"oven_temperature_c": 1180.0, "forced_first_wait_s": 30.0},
    "press_c": {"oven_temperature_c": 1240.0, "forced_first_wait_s": 15.0},
}


def test_three_presses_in_one_domain_do_not_cross_talk(tmp_path: Path) -> None:
    graphs = {}
    try:
        for press in PRESSES:
            root = tmp_path / press
            graphs[press] = NodeGraph(root / "logs", dict(os.environ), press, {
                "plant": {"mode": "lockstep", "scenario": "custom", "cycles": 1,
                          "exit_when_done": True, "graph_wait_s": 120.0,
                          "expected_nodes": ["soft_sensor", "mpc", "recorder"],
                          "lab_every_n": 1, **SCENARIO[press]},  # every topic carries data
                "soft_sensor": {"use_sim_time": True},
                "mpc": {"use_sim_time": True,
                        "correction_file": str(root / "grain_correction.json")},
                "recorder": {"output_dir": str(root / "bag")}}, private_clock=True)
            graphs[press].start(["recorder", "mpc", "soft_sensor", "plant"])
        for graph in graphs.values():
            assert graph.wait("plant", 240.0) == 0, graph.processes["plant"].output()[-2000:]
        time.sleep(0.5)
    finally:
        for graph in graphs.values():
            graph.stop_all()
    oven = {}
    for press in PRESSES:
        graph = graphs[press]
        assert "command rejected" not in graph.processes["plant"].output(), press
        messages = list(bag_messages(tmp_path / press / "bag"))
        names = {m[0] for m in messages}
        own = {topics.resolve(t.name, press) for t in topics.TOPICS if not t.name.startswith("/")}
        assert own <= names, (press, names)
        foreign = {n for n in names if n.startswith("/press_") and not n.startswith(f"/{press}/")}
        assert not foreign, (press, foreign)
        assert "/clock" not in names and f"/{press}/clock" in names
        [cycle] = run_report.read_run(iter(messages))[f"/{press}"].cycles.values()
        assert cycle.workpiece_id.startswith(press) and cycle.quenched
        assert sorted(cycle.commands) == [1, 2, 3]
        assert all(c.workpiece_id == cycle.workpiece_id for c in cycle.commands.values())
        forced = SCENARIO[press]["forced_first_wait_s"]
        if forced > 0:
            assert cycle.applied_waits_s[1] == forced
        oven[press] = cycle.truth[3].data[0].mean()
    assert len({round(float(v), 1) for v in oven.values()}) == 3  # three different parts
