"""The project's own ROS 2 message definitions (package `hil_msgs`), shipped as data."""

from importlib import resources
from importlib.resources.abc import Traversable

__all__ = ["msg_files"]


def msg_files() -> dict[str, str]:
    """ROS 2 type name (`hil_msgs/msg/Name`) to the text of its `.msg` file."""
    folder: Traversable = resources.files(__name__) / "hil_msgs" / "msg"
    return {
        f"hil_msgs/msg/{entry.name.removesuffix('.msg')}": entry.read_text(encoding="utf-8")
        for entry in folder.iterdir()
        if entry.name.endswith(".msg")
    }
