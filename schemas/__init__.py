"""The message definitions of the bus, shipped as data: the project's own ROS 2 package `hil_msgs`,
and the ROS 2 Jazzy standard types the services send (`ros2_jazzy/`, written by scripts/ros2-msgs
from rosbags' store)."""

from importlib import resources
from importlib.resources.abc import Traversable

__all__ = ["msg_files"]


def msg_files() -> dict[str, str]:
    """ROS 2 type name (`package/msg/Name`) to the text of its `.msg` file."""
    root: Traversable = resources.files(__name__)
    packages = [root / "hil_msgs", *(p for p in (root / "ros2_jazzy").iterdir() if p.is_dir())]
    return {
        f"{package.name}/msg/{entry.name.removesuffix('.msg')}": entry.read_text(encoding="utf-8")
        for package in packages
        for entry in (package / "msg").iterdir()
        if entry.name.endswith(".msg")
    }
