"""rmw_zenoh's wire protocol: what ROS 2's Zenoh middleware puts on the bus, so ROS 2 nodes and the
services share one bus with no bridge.

Read from rmw_zenoh's sources (`rmw_zenoh_cpp/src/detail/`):

- a topic's data key is `<domain>/<topic without its leading slash>/<DDS type name>/<type hash>`
  (`TopicInfo`, liveliness_utils.cpp), the hash RIHS01 of the message definition (REP-2011);
- every sample carries an attachment of (sequence number, source timestamp in ns since the epoch,
  16-byte publisher gid) in zenoh-ext's serialization (attachment_helpers.cpp); sequence numbers
  count from 1 per publisher;
- the graph is a set of liveliness tokens, one per node (`NN`), publisher (`MP`) and subscription
  (`MS`), under `@ros2_lv/<domain>/<zid>/<node id>/<entity id>/<kind>/<enclave>/<namespace>/<node>`,
  then `/<topic>/<type>/<hash>/<qos>` for a topic's endpoints; a `/` inside a field is written `%`
  and the QoS is colon-separated with the defaults left empty (liveliness_utils.cpp, qos.cpp);
- an entity's gid is XXH3-128 of its token, low 64 bits then high 64 bits, little-endian;
- a transient-local publisher is an advanced publisher with a cache of its depth and publisher
  detection, found by advanced subscribers that query late publishers' history
  (rmw_publisher_data.cpp).

`names` holds the topics, types and keys; `tokens` the graph's tokens; `attachment` the attachment;
`graph` a session's entities in the graph.
"""

from hil.rmw.attachment import RmwAttachment, SampleCheck
from hil.rmw.graph import RosGraph, close_graph, graph_of, open_graph
from hil.rmw.names import (
    ADMIN_SPACE,
    COMMAND_ARRAY,
    DEFAULT_COMMAND_CONTROLLER,
    EXTRA_TOPICS,
    OWNERS,
    ROS_TOPICS,
    SERVICE_SUBSCRIPTIONS,
    TF_STATIC,
    TRANSIENT_LOCAL,
    WIRES,
    RosNames,
    data_key,
    dds_type_name,
    demangle,
    mangle,
    parse_data_key,
    read_remap,
    ros_type_name,
    type_hash,
)
from hil.rmw.tokens import GID_SIZE, LATCHED_QOS, STREAM_QOS, Entity, EntityKind, Qos, entities

__all__ = [
    "ADMIN_SPACE",
    "COMMAND_ARRAY",
    "DEFAULT_COMMAND_CONTROLLER",
    "EXTRA_TOPICS",
    "GID_SIZE",
    "LATCHED_QOS",
    "OWNERS",
    "ROS_TOPICS",
    "SERVICE_SUBSCRIPTIONS",
    "STREAM_QOS",
    "TF_STATIC",
    "TRANSIENT_LOCAL",
    "WIRES",
    "Entity",
    "EntityKind",
    "Qos",
    "RmwAttachment",
    "RosGraph",
    "RosNames",
    "SampleCheck",
    "close_graph",
    "data_key",
    "dds_type_name",
    "demangle",
    "entities",
    "graph_of",
    "mangle",
    "open_graph",
    "parse_data_key",
    "read_remap",
    "ros_type_name",
    "type_hash",
]
