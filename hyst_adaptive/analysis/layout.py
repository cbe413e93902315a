"""A Foxglove layout for hyst_adaptive recordings and live stacks: Plot panels of the tracking
error z1, the commands u_c, the actuator outputs u and the estimates, each series labelled with
its signal name (record/topics.py ``signal_names``) and addressed by its index in the topic's
JointState ``position`` (``/controller/tracking_error.position[0]``).

Built with the layout classes of the pinned ``foxglove-sdk`` (``foxglove.layouts``), so the JSON
is the app's own layout format. The shipped ``foxglove/hyst_adaptive_layout.json`` is this
layout for the paper's shape (n = 1, m = 2, p = 1: every ``paper_*`` scenario);
``hyst-adaptive foxglove-layout SCENARIO`` writes it for any other (docs/recording.md,
"Viewing in Foxglove").
"""
from __future__ import annotations

import json
import re

from hyst_adaptive.record import (TOPIC_COMMAND, TOPIC_ESTIMATES, TOPIC_TRACKING_ERROR,
                                  actuator_topic, in_namespace, normalize_namespace,
                                  signal_names)

__all__ = ["PAPER_SHAPE", "foxglove_layout", "layout_paths", "PATH_RE"]

#: (n, m, p) of the paper's Sect. IV scenarios
PAPER_SHAPE = (1, 2, 1)
#: a series path: topic, field, index
PATH_RE = re.compile(r"^(?P<topic>/[A-Za-z0-9_/]+)\.(?P<field>[a-z_]+)\[(?P<index>[0-9]+)\]$")


def _series(topic: str, names: list[str], which=None):
    import foxglove.layouts as fl
    idx = range(len(names)) if which is None else which
    return [fl.PlotSeries(value=f"{topic}.position[{k}]", label=names[k]) for k in idx]


def foxglove_layout(n: int, m: int, p: int, namespace: str = "/") -> str:
    """The layout (JSON text, sorted and indented, so the shipped file diffs cleanly); the
    topics under ``namespace`` (a recording's or a live stack's, "/" for none)."""
    import foxglove.layouts as fl
    names = signal_names(n, m, p)
    ns = normalize_namespace(namespace)

    def full(topic: str) -> str:
        return in_namespace(ns, topic)
    panels = [
        ("Tracking error z1 (Figs. 1, 4)", _series(full(TOPIC_TRACKING_ERROR),
                                                   names[TOPIC_TRACKING_ERROR], [0])),
        ("Commands u_c (Figs. 2, 5)", _series(full(TOPIC_COMMAND), names[TOPIC_COMMAND])),
        ("Actuator outputs u (Figs. 3, 6)",
         [fl.PlotSeries(value=f"{full(actuator_topic(i))}.position[0]", label=f"u{i}")
          for i in range(1, m + 1)]),
        ("Estimates", _series(full(TOPIC_ESTIMATES), names[TOPIC_ESTIMATES])),
    ]
    layout = fl.Layout(content=fl.SplitContainer(direction="column", items=[
        fl.SplitItem(content=fl.PlotPanel(title=title, config=fl.PlotConfig(
            paths=series, show_legend=True, legend_display="left")))
        for title, series in panels]))
    return json.dumps(json.loads(layout.to_json()), indent=2, sort_keys=True) + "\n"


def layout_paths(doc) -> list[tuple[str, str]]:
    """Every (message path, label) a layout's Plot panels name (``doc``: parsed JSON)."""
    out = []

    def walk(node):
        if isinstance(node, dict):
            if node.get("panelType") == "Plot":
                for s in node.get("config", {}).get("paths", []):
                    out.append((s["value"], s.get("label", "")))
            for v in node.values():
                walk(v)
        elif isinstance(node, list):
            for v in node:
                walk(v)
    walk(doc)
    return out
