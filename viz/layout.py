"""The Foxglove layout of docs/foxglove-layout.json: the paper's Figs. 10-12 as panels.

Fig. 10: the 12 branch forces; Fig. 11: decoded vs reference linear (a) and angular (b)
acceleration; Fig. 12: their error per eq. 39 (% of the reference's range per axis).
Plus a 3D panel (the pedestal frame turning in a z-up world) and the status log. The
file is this module's output (`python -m viz.layout > docs/foxglove-layout.json`); a
test keeps the two the same and checks every message path against the channels'
schemas. Foxglove's classic layout format: Import it with Layouts > Import from file.
"""

from __future__ import annotations

import json
from typing import Any

from viz.channels import (
    FRAME_PEDESTAL,
    FRAME_WORLD,
    TOPIC_DECODED,
    TOPIC_ERROR,
    TOPIC_FORCES,
    TOPIC_REFERENCE,
    TOPIC_STATUS,
)

_AXIS_COLOURS = {"x": "#e6194b", "y": "#3cb44b", "z": "#4363d8"}


def _series(path: str, label: str, color: str | None = None, dashed: bool = False
            ) -> dict[str, Any]:
    s: dict[str, Any] = {"value": path, "enabled": True, "timestampMethod": "receiveTime",
                         "label": label}
    if color is not None:
        s["color"] = color
    if dashed:
        s["lineStyle"] = "dashed"
    return s


def _plot(title: str, series: list[dict[str, Any]], y_label: str) -> dict[str, Any]:
    return {"foxglovePanelTitle": title, "paths": series, "showXAxisLabels": True,
            "showYAxisLabels": True, "showLegend": True, "legendDisplay": "floating",
            "showPlotValuesInLegend": False, "isSynced": True, "xAxisVal": "timestamp",
            "sidebarDimension": 240, "yAxisLabel": y_label}


def _versus(field: str, unit: str) -> list[dict[str, Any]]:
    """Decoded (solid) against reference (dashed), per axis."""
    out = []
    for axis, colour in _AXIS_COLOURS.items():
        out.append(_series(f"{TOPIC_DECODED}.{field}.{axis}", f"decoded {axis} ({unit})", colour))
        out.append(_series(f"{TOPIC_REFERENCE}.{field}.{axis}", f"reference {axis}", colour,
                           dashed=True))
    return out


def _row(first: Any, second: Any, percent: float = 50) -> dict[str, Any]:
    return {"first": first, "second": second, "direction": "row", "splitPercentage": percent}


def _column(first: Any, second: Any, percent: float) -> dict[str, Any]:
    return {"first": first, "second": second, "direction": "column",
            "splitPercentage": percent}


def figures_layout() -> dict[str, Any]:
    """The layout as the JSON object Foxglove imports."""
    config: dict[str, Any] = {
        "Plot!fig10forces": _plot(
            "Fig. 10: axial branch forces", [
                _series(f"{TOPIC_FORCES}.f_n[{i}]", f"f{i + 1} (N)") for i in range(12)],
            "N"),
        "Plot!fig11a": _plot("Fig. 11a: linear acceleration, decoded vs reference",
                             _versus("acc", "m/s^2"), "m/s^2"),
        "Plot!fig11b": _plot("Fig. 11b: angular acceleration, decoded vs reference",
                             _versus("eps", "rad/s^2"), "rad/s^2"),
        "Plot!fig12a": _plot("Fig. 12a: linear acceleration error (eq. 39, %)", [
            _series(f"{TOPIC_ERROR}.acc_pct.{a}", f"{a} (%)", c)
            for a, c in _AXIS_COLOURS.items()], "%"),
        "Plot!fig12b": _plot("Fig. 12b: angular acceleration error (eq. 39, %)", [
            _series(f"{TOPIC_ERROR}.eps_pct.{a}", f"{a} (%)", c)
            for a, c in _AXIS_COLOURS.items()], "%"),
        "3D!pedestal": {
            "foxglovePanelTitle": "Pedestal attitude (/tf)", "followTf": FRAME_WORLD,
            "followMode": "follow-pose",
            "scene": {"transforms": {"showLabel": True, "axisScale": 3}},
            "transforms": {f"frame:{FRAME_PEDESTAL}": {"visible": True}},
            "cameraState": {"distance": 0.6, "perspective": True, "phi": 60,
                            "thetaOffset": 45, "target": [0, 0, 0],
                            "targetOffset": [0, 0, 0], "targetOrientation": [0, 0, 0, 1],
                            "fovy": 45, "near": 0.01, "far": 100},
        },
        "RosOut!status": {"foxglovePanelTitle": "Status and gaps", "topicToRender": TOPIC_STATUS,
                          "searchTerms": [], "minLogLevel": 1},
    }
    tree = _column(
        _row("Plot!fig10forces", _row("3D!pedestal", "RosOut!status"), 50),
        _column(_row("Plot!fig11a", "Plot!fig11b"), _row("Plot!fig12a", "Plot!fig12b"), 50),
        34)
    return {"configById": config, "globalVariables": {}, "userNodes": {},
            "playbackConfig": {"speed": 1}, "layout": tree}


def layout_json() -> str:
    return json.dumps(figures_layout(), indent=2) + "\n"


if __name__ == "__main__":
    print(layout_json(), end="")
