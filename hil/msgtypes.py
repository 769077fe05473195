"""The ROS 2 names of the types that cross the bus, apart from their codecs (`hil.codec`): the key map
and a process that only routes need them without loading rosbags and numpy."""

from __future__ import annotations

from typing import Final

__all__ = ["MsgType"]


class MsgType:
    """ROS 2 names of the types that cross the bus."""

    POSE_STAMPED: Final = "geometry_msgs/msg/PoseStamped"
    JOINT_STATE: Final = "sensor_msgs/msg/JointState"
    STRING: Final = "std_msgs/msg/String"
    CONTROLLER_STATUS: Final = "hil_msgs/msg/ControllerStatus"
    FAULT: Final = "hil_msgs/msg/Fault"
    TF: Final = "tf2_msgs/msg/TFMessage"
    CLOCK: Final = "rosgraph_msgs/msg/Clock"
    DIAGNOSTICS: Final = "diagnostic_msgs/msg/DiagnosticArray"
