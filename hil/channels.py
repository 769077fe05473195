"""How a key is shown outside the bus, as an MCAP channel and as a Foxglove channel alike: its topic name,
its type and the ros2msg schema text. One source for the recorder and the live view, so a recording and
a live run read the same in Foxglove."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Final

from hil.codec import msgdef
from hil.keys import Keys

__all__ = ["MESSAGE_ENCODING", "SCHEMA_ENCODING", "ChannelSpec", "channel_spec"]

MESSAGE_ENCODING: Final = "cdr"
SCHEMA_ENCODING: Final = "ros2msg"


@dataclass(frozen=True)
class ChannelSpec:
    topic: str
    """`/` and the key (on the rmw_zenoh wire, the ROS 2 topic)."""
    typename: str | None
    """The ROS 2 type (`sensor_msgs/msg/JointState`); None for a key outside the contract."""

    @property
    def schema(self) -> bytes:
        """The concatenated ROS 2 definition, as an MCAP `ros2msg` schema and Foxglove hold it."""
        assert self.typename is not None
        return msgdef(self.typename).encode()


def channel_spec(keys: Keys, key: str) -> ChannelSpec:
    return ChannelSpec("/" + keys.topic_of(key).lstrip("/"), keys.type_of(key))
