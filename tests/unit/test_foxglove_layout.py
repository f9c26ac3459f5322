"""docs/foxglove-layout.json names only topics and fields the view and the export produce."""

from __future__ import annotations

import json
import re
from pathlib import Path

from drho_world.foxglove import scene, series
from protocol.scenario import load_scenario

LAYOUT = Path(__file__).resolve().parents[2] / "docs" / "foxglove-layout.json"


def _topics_for(names) -> set[str]:
    fixed = {
        scene.TOPIC_OBSTACLES,
        scene.TOPIC_ROBOTS,
        scene.TOPIC_PLANS,
        scene.TOPIC_GOALS,
        scene.TOPIC_REGIONS,
        scene.TOPIC_LOCAL_MAP,
        scene.TOPIC_PREDICTIONS,
        scene.TOPIC_TF,
        scene.TOPIC_EVENTS,
    }
    for n in names:
        fixed |= {scene.scan_topic(n), scene.motion_topic(n), scene.planner_topic(n)}
    return fixed


def test_layout_topics_and_plot_fields_exist_for_the_default_scenario():
    layout = json.loads(LAYOUT.read_text())
    names = [r.name for r in load_scenario("default").robots]
    known = _topics_for(names)
    panels = layout["configById"]
    scene_panel = panels["3D!scene"]
    assert scene_panel["followTf"] == scene.WORLD_FRAME
    assert set(scene_panel["topics"]) <= known
    assert {
        scene.TOPIC_OBSTACLES,
        scene.TOPIC_ROBOTS,
        scene.TOPIC_PLANS,
        *scene.DEBUG_TOPICS,
    } <= set(scene_panel["topics"])
    fields = {
        "motion": set(series.MOTION_SCHEMA["properties"]),
        "planner": set(series.PLANNER_SCHEMA["properties"]),
    }
    plotted = 0
    for pid, cfg in panels.items():
        if not pid.startswith("Plot!"):
            continue
        for path in cfg["paths"]:
            m = re.fullmatch(r"(/robot/([^/]+)/(motion|planner))\.(\w+)", path["value"])
            assert m, path["value"]
            assert m.group(1) in known and m.group(4) in fields[m.group(3)], path["value"]
            plotted += 1
    assert plotted >= 5 * len(names)
    assert panels["RosOut!events"]["topicToRender"] == scene.TOPIC_EVENTS

    def leaves(node):
        if isinstance(node, str):
            return {node}
        return leaves(node["first"]) | leaves(node["second"])

    assert leaves(layout["layout"]) == set(panels)
