"""The Foxglove layout for a run: the arm in 3D from its URDF and transforms with the reference and the
measured poses, the tracking error and step rate, the joints against their limits, and the faults.
Built with foxglove-sdk's layout types from the same names the view advertises (`docs/foxglove-layout.json`
is this layout for the default arm)."""

from __future__ import annotations

import json

import foxglove.layouts as fl

from hil.keys import Keys
from services.view.service import view_topic

__all__ = ["layout_json"]

JOINTS = 7


def layout_json(keys: Keys) -> str:
    """The layout, as Foxglove imports it (Layouts > Import from file), indented."""
    topic = {role: "/" + keys.topic_of(keys.of(role)).lstrip("/") for role, _ in _roles(keys)}
    tracking, limits = view_topic(keys, "tracking"), view_topic(keys, "joint_limits")
    arm = fl.ThreeDeePanel(
        title="arm",
        config=fl.ThreeDeeConfig(
            fixed_frame="world",
            follow_tf="world",
            topics={
                topic["robot_description"]: fl.BaseRendererUrdfTopicSettings(visible=True, control_mode="transforms"),
                topic["reference"]: fl.BaseRendererPoseTopicSettings(visible=True, color="#2ca02c", axis_scale=0.1),
                topic["ee_pose"]: fl.BaseRendererPoseTopicSettings(visible=True, color="#d62728", axis_scale=0.1),
            },
        ),
    )
    error = fl.PlotPanel(
        title="tracking error (m) and steps/s",
        config=fl.PlotConfig(
            paths=[
                fl.PlotSeries(value=f"{tracking}.norm_m", label="|reference - position|"),
                fl.PlotSeries(value=f"{tracking}.rms_m", label="RMS since the start"),
                fl.PlotSeries(value=f"{tracking}.steps_per_s", label="controller steps/s", use_right_y_axis=True),
            ],
            show_legend=True,
        ),
    )
    joints = fl.PlotPanel(
        title="joints within their limits (-1 lower, +1 upper)",
        config=fl.PlotConfig(
            paths=[fl.PlotSeries(value=f"{limits}.fraction[{i}]", label=f"joint {i + 1}") for i in range(JOINTS)],
            min_y_value=-1.0,
            max_y_value=1.0,
            show_legend=True,
        ),
    )
    faults = fl.RawMessagesPanel(title="faults", config=fl.RawMessagesConfig(topic_path=topic["faults"]))
    content = fl.SplitContainer(
        direction="row",
        items=[
            fl.SplitItem(proportion=3, content=arm),
            fl.SplitItem(
                proportion=2,
                content=fl.SplitContainer(
                    direction="column",
                    items=[
                        fl.SplitItem(content=error),
                        fl.SplitItem(content=joints),
                        fl.SplitItem(proportion=0.6, content=faults),
                    ],
                ),
            ),
        ],
    )
    return json.dumps(json.loads(fl.Layout(content=content).to_json()), indent=2) + "\n"


def _roles(keys: Keys) -> list[tuple[str, str]]:
    return [(role, keys.of(role)) for role in ("robot_description", "reference", "ee_pose", "faults")]
