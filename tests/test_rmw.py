"""The rmw_zenoh wire: keys, hashes, tokens and attachments field by field against a ROS 2 node written
from rmw_zenoh's sources (`tests/ros2_node.py`), then the real services with that node on one bus."""

from __future__ import annotations

import json
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

from hil import rmw
from hil.bus import Attachment, BusConfig, open_session
from hil.errors import ConfigError
from hil.graph import Graph
from hil.keys import TOPICS, Role
from hil.kinematics import Kinematics, quat_xyzw
from hil.robot import read_urdf
from tests import ros2_node
from tests.conftest import Processes, free_port, hil_command, scaled, wait_alive, wait_for_port
from tests.ros2_node import (
    LATCHED_QOS,
    STORE,
    Ros2Node,
    attachment,
    gid_of,
    named_attachment,
    read_attachment,
    topic_key,
)

DESIGN_EXAMPLE = (
    "@ros2_lv/2/8b20917502ee955ac4476e0266340d5c/0/10/MP/%/%/talker/%chatter/std_msgs::msg::dds_::String_/"
    "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18/::,7:,:,:,,"
)
"""The talker's publisher token, as rmw_zenoh's design document (docs/design.md) shows it."""
DESIGN_NODE = "@ros2_lv/2/aac3178e146ba6f1fc6e6a4085e77f21/0/0/NN/%/%/listener"
DESIGN_SUBSCRIPTION = (
    "@ros2_lv/2/aac3178e146ba6f1fc6e6a4085e77f21/0/10/MS/%/%/listener/%chatter/std_msgs::msg::dds_::String_/"
    "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18/::,10:,:,:,,"
)
NAMES = [f"iiwa_joint_{i}" for i in range(1, 8)]


def test_every_type_hash_is_rosbags_jazzy_one() -> None:
    for topic, typename in [*rmw.ROS_TOPICS.values(), *rmw.EXTRA_TOPICS.values()]:
        assert rmw.type_hash(typename) == STORE.hash_rihs01(typename), topic
    # and std_msgs/String's is the one Jazzy nodes put in their keys (rmw_zenoh's design document)
    assert rmw.type_hash("std_msgs/msg/String") == DESIGN_EXAMPLE.split("/")[11]


def test_data_keys_are_rmw_zenohs_field_by_field() -> None:
    names = rmw.RosNames()
    for role, (topic, typename) in rmw.ROS_TOPICS.items():
        assert names.key(role) == topic_key(0, names.resolve(topic), typename)
    key = rmw.RosNames(domain=7, namespace="/lbr").key(Role.JOINTS)
    domain, topic, dds, hash_ = key.split("/")[0], "/".join(key.split("/")[1:-2]), *key.split("/")[-2:]
    assert (domain, topic, dds) == ("7", "lbr/joint_states", "sensor_msgs::msg::dds_::JointState_")
    assert hash_ == STORE.hash_rihs01("sensor_msgs/msg/JointState")
    assert rmw.RosNames(namespace="/lbr").topic(Role.CLOCK) == "/clock"  # absolute names stay
    assert rmw.parse_data_key(key) == (7, "/lbr/joint_states", "sensor_msgs/msg/JointState", hash_)


def test_remaps_rename_topics_as_ros2_users_write_them(tmp_path: Path) -> None:
    remap = tmp_path / "lbr.remap"
    remap.write_text("# a real arm under /lbr\njoint_states:=/lbr/joint_states\n/joint_command:=/lbr/command\n")
    names = rmw.RosNames(remap=rmw.read_remap(str(remap)))
    assert names.topic(Role.JOINTS) == "/lbr/joint_states"
    assert names.topic(Role.COMMAND) == "/lbr/command"
    assert names.topic(Role.EE_POSE) == "/vrpn_mocap/iiwa_ee/pose"
    remap.write_text("joint_states => /lbr/joint_states\n")
    with pytest.raises(ConfigError, match=r"lbr.remap:1: expected from:=to"):
        rmw.read_remap(str(remap))


def test_tokens_are_rmw_zenohs_and_parse_back() -> None:
    entity = rmw.Entity.parse(DESIGN_EXAMPLE)
    assert (entity.domain, entity.kind, entity.node_name, entity.topic, entity.type) == (
        2, "MP", "/talker", "/chatter", "std_msgs::msg::dds_::String_"
    )  # fmt: skip
    assert entity.qos == rmw.Qos(depth=7)
    assert entity.gid == gid_of(DESIGN_EXAMPLE)
    for token in (DESIGN_EXAMPLE, DESIGN_NODE, DESIGN_SUBSCRIPTION):  # built back, character for character
        assert rmw.Entity.parse(token).keyexpr == token
    subscription = rmw.Entity.parse(DESIGN_SUBSCRIPTION)
    assert subscription.qos == rmw.STREAM_QOS and subscription.qos.to_keyexpr() == "::,10:,:,:,,"
    node = rmw.Entity.parse(DESIGN_NODE)
    assert (node.kind, node.node_name, node.topic) == ("NN", "/listener", None)
    assert rmw.LATCHED_QOS.to_keyexpr() == LATCHED_QOS
    assert rmw.STREAM_QOS.to_keyexpr() == ros2_node.VOLATILE_QOS
    for bad, reason in (
        ("@ros2_lv/0/zid/0/0/NN/%/%", "parts"),
        ("@ros2_lv/0/zid/0/0/XX/%/%/node", "unknown entity"),
        (DESIGN_EXAMPLE.rsplit("/", 1)[0] + "/1:2", "QoS"),
    ):
        with pytest.raises(ValueError, match=reason):
            rmw.Entity.parse(bad)


def test_attachments_are_rmw_zenohs_33_bytes() -> None:
    gid = bytes(range(16))
    encoded = rmw.RmwAttachment(5, 1_700_000_000_123_456_789, gid).to_bytes()
    assert encoded == attachment(5, 1_700_000_000_123_456_789, gid)
    assert read_attachment(encoded) == (5, 1_700_000_000_123_456_789, gid)
    parsed = Attachment.from_bytes(encoded)
    assert parsed == Attachment(5, -1, 1_700_000_000_123_456_789, gid)  # no acknowledgement on this wire
    assert rmw.RmwAttachment.from_bytes(encoded[:-1]) is None
    assert rmw.RmwAttachment.from_bytes(encoded[:16] + b"\x0f" + encoded[17:]) is None


def test_attachments_of_releases_before_0_2_4_are_read() -> None:
    """rmw_zenoh 0.2.0-0.2.3 and 0.3.0-0.5.0 named each field (attachment_helpers.cpp before PRs #605, #601)."""
    gid = bytes(range(16))
    stamp = 1_700_000_000_000_000_000
    written = named_attachment(5, stamp, gid)
    assert written.hex() == (  # as those sources serialize it, byte by byte
        "0f" + b"sequence_number".hex() + "0500000000000000"
        + "10" + b"source_timestamp".hex() + "00002a36fe9c9717"
        + "0a" + b"source_gid".hex() + "10" + gid.hex()
    )  # fmt: skip
    assert rmw.RmwAttachment.from_bytes(written) == rmw.RmwAttachment(5, stamp, gid)
    assert Attachment.from_bytes(written) == Attachment(5, -1, stamp, gid)
    renamed = written.replace(b"source_gid", b"source_xid")
    assert rmw.RmwAttachment.from_bytes(renamed) is None
    check = rmw.SampleCheck(rmw.RosNames().key(Role.COMMAND))
    assert check.refusal(check.key, written) is None
    assert check.refusal(check.key, named_attachment(6, stamp, gid)) is None
    assert check.refusal(check.key, attachment(7, stamp, gid)) is None  # one publisher, either layout
    code, reason = check.refusal(check.key, renamed)  # type: ignore[misc]
    assert code == "bad_attachment" and "77 with named fields" in reason and "0.2.4" in reason


def test_sample_check_refuses_what_rmw_zenoh_would_not_send() -> None:
    key = rmw.RosNames().key(Role.COMMAND)
    check = rmw.SampleCheck(key)
    assert check.pattern == "0/joint_command/*/*"
    gid = bytes(16)
    assert check.refusal(key, attachment(1, 0, gid)) is None
    assert check.refusal(key, attachment(2, 0, gid)) is None
    other = key.rsplit("/", 1)[0] + "/RIHS01_" + "0" * 64
    assert check.refusal(other, attachment(3, 0, gid))[0] == "wrong_type"  # type: ignore[index]
    assert check.refusal(key, None)[0] == "bad_attachment"  # type: ignore[index]
    assert check.refusal(key, b"\x01\x02")[0] == "bad_attachment"  # type: ignore[index]
    assert check.refusal(key, attachment(2, 0, gid))[0] == "sequence_backwards"  # type: ignore[index]
    assert check.refusal(key, attachment(1, 0, bytes(15) + b"\x01")) is None  # another publisher counts apart


def test_graph_lists_nodes_topics_and_type_mismatches() -> None:
    sub = DESIGN_SUBSCRIPTION.replace("RIHS01_df66", "RIHS01_0000")
    graph = Graph.of([DESIGN_NODE, DESIGN_EXAMPLE, sub, "@ros2_lv/2/x/0/0/NN/%/%"])
    text = "\n".join(graph.lines())
    assert "  /listener" in text and "/chatter [std_msgs/msg/String, std_msgs/msg/String]" in text
    assert "WARNING: 2 types on one topic" in text
    assert "not a valid token" in text


@pytest.mark.parametrize(
    ("argv", "error"),
    [
        (["emulator", "--wire", "rmw_zenoh", "--keys", "ros2"], "--ros-remap"),
        (["emulator", "--ros-namespace", "/lbr"], "need --wire rmw_zenoh"),
        (["emulator", "--wire", "rmw_zenoh", "--ros-namespace", "lbr"], "absolute ROS 2 namespace"),
        (["emulator", "--wire", "rmw_zenoh", "--ros-domain", "300"], "ros_domain"),
        (["controller", "--wire", "rmw_zenoh", "--match", "ack"], "no acknowledgement"),
        (["emulator", "--wire", "rmw_zenoh", "--ros-remap", "/nonexistent/file"], "cannot read"),
        (["controller", "--command-as", "array"], "give --wire rmw_zenoh"),
    ],
)
def test_bad_ros_flags_get_one_line(argv: list[str], error: str) -> None:
    result = subprocess.run(hil_command(*argv), capture_output=True, text=True, timeout=scaled(60))
    assert result.returncode == 2, result.stderr
    assert result.stderr.count("\n") == 1 and result.stderr.startswith("ERROR:") and error in result.stderr


def test_hil_router_stands_in_for_rmw_zenohd() -> None:
    """Where ROS 2 nodes look for their router with rmw_zenoh's default session config."""
    from hil.bus import bus_config_from_args
    from hil.commands.cli import build_parser

    bus = bus_config_from_args(build_parser("router").parse_args(["router", "--wire", "rmw_zenoh"]))
    assert (bus.mode, bus.listen) == ("router", ("tcp/[::]:7447",))
    conf = json.loads(zenoh_config_json(bus))
    assert conf["scouting"]["multicast"]["enabled"] is False
    assert conf["timestamping"]["enabled"] is True  # as rmw_zenohd's, for transient-local caches


def _token(session: zenoh.Session, part: str) -> str:
    """The rmw_zenoh liveliness token whose key holds `part`, asked for until it answers (a busy machine
    can take longer than one query's second)."""
    deadline = time.monotonic() + scaled(10)
    while True:
        replies = session.liveliness().get("@ros2_lv/0/**", timeout=1.0)
        tokens = [str(r.ok.key_expr) for r in replies if r.ok]
        found = [t for t in tokens if part in t]
        if found or time.monotonic() > deadline:
            assert found, f"no token with {part} among {tokens}"
            return found[0]


def zenoh_config_json(bus: BusConfig) -> str:
    from hil.bus import zenoh_config

    return str(zenoh_config(bus))


def _emulator(processes: Processes, router: str, *extra: str) -> None:
    processes.start(
        "emulator", hil_command("emulator", "--wire", "rmw_zenoh", "--connect", router, "--profile", "ideal", *extra)
    )


def test_a_ros2_node_reads_the_emulator_and_a_late_one_gets_the_latched_topics(
    router: str, session: zenoh.Session, processes: Processes, tmp_path: Path
) -> None:
    _emulator(processes, router)
    wait_alive(session, "hil/iiwa14/alive/emulator")
    node = Ros2Node(session, "ros2_double")
    joints = node.subscribe("/joint_states", "sensor_msgs/msg/JointState")
    received = joints.wait(50, timeout_s=scaled(10))
    publisher = _token(session, "/MP/%/%/emulator/%joint_states/")
    numbers = []
    for r in received[:50]:
        assert r.key == topic_key(0, "/joint_states", "sensor_msgs/msg/JointState")
        assert r.attachment is not None
        seq, stamp, gid = read_attachment(r.attachment)
        assert gid == gid_of(publisher)
        assert abs(stamp - r.at_ns) < 5e9
        numbers.append(seq)
    assert np.all(np.diff(numbers) == 1) and numbers[0] >= 1
    msg = joints.messages()[0]
    assert list(msg.name) == NAMES and len(msg.position) == 7

    late = Ros2Node(session, "late_joiner")
    description = late.subscribe("/robot_description", "std_msgs/msg/String", LATCHED_QOS)
    tf_static = late.subscribe("/tf_static", "tf2_msgs/msg/TFMessage", LATCHED_QOS)
    tf_static.wait(1, timeout_s=scaled(5))  # published once, as the emulator started: from the cache
    transform = tf_static.messages()[0].transforms[0]
    assert transform.header.frame_id == "world" and transform.child_frame_id
    description.wait(1, timeout_s=scaled(5))
    assert "<robot" in description.messages()[0].data

    out = tmp_path / "graph.json"
    result = subprocess.run(
        hil_command("graph", "--connect", router, "--json", str(out), "--wait", str(scaled(3))),
        capture_output=True,
        text=True,
        timeout=scaled(60),
    )
    assert result.returncode == 0, result.stderr
    graph = json.loads(out.read_text())
    assert {"/emulator", "/ros2_double", "/late_joiner"} <= set(graph["nodes"])
    joint_states = graph["topics"]["/joint_states"]
    assert [p["node"] for p in joint_states["publishers"]] == ["/emulator"]
    assert "/ros2_double" in [s["node"] for s in joint_states["subscribers"]]
    assert joint_states["types"] == [{"type": "sensor_msgs/msg/JointState", "hash": publisher.split("/")[11]}]
    node.close()
    late.close()


def test_bad_input_on_the_ros2_wire_is_a_fault_and_the_arm_runs_on(
    router: str, session: zenoh.Session, processes: Processes
) -> None:
    _emulator(processes, router)
    wait_alive(session, "hil/iiwa14/alive/emulator")
    node = Ros2Node(session, "bad_driver")
    faults = node.subscribe("/hil/faults", "hil_msgs/msg/Fault")
    joints = node.subscribe("/joint_states", "sensor_msgs/msg/JointState")
    joints.wait(10, timeout_s=scaled(10))
    time.sleep(0.3)  # the emulator's session learns of the new publishers
    good = node.publisher("/joint_command", "sensor_msgs/msg/JointState")
    other_distro = node.publisher("/joint_command", "sensor_msgs/msg/JointState", type_hash="RIHS01_" + "0" * 64)
    array = node.publisher("/forward_position_controller/commands", "std_msgs/msg/Float64MultiArray")
    time.sleep(0.5)
    cls = STORE.types
    stamp = cls["builtin_interfaces/msg/Time"](sec=int(time.time()), nanosec=0)
    command = cls["sensor_msgs/msg/JointState"](
        header=cls["std_msgs/msg/Header"](stamp=stamp, frame_id=""),
        name=NAMES, position=np.full(7, 0.1), velocity=np.zeros(0), effort=np.zeros(0),
    )  # fmt: skip
    payload = bytes(STORE.serialize_cdr(command, "sensor_msgs/msg/JointState"))
    layout = cls["std_msgs/msg/MultiArrayLayout"](dim=[], data_offset=0)

    def multiarray(values: list[float]) -> object:
        return cls["std_msgs/msg/Float64MultiArray"](layout=layout, data=np.array(values))

    other_distro.publish(command)
    good.publish_raw(payload, attach=None)
    good.publish_raw(payload, attach=b"\x01\x02")
    good.publish_raw(payload, attach=attachment(5, time.time_ns(), good.gid))
    good.publish_raw(payload, attach=attachment(3, time.time_ns(), good.gid))
    good.publish_raw(b"\x00\x01\x00\x00garbage", attach=attachment(6, time.time_ns(), good.gid))
    array.publish(multiarray([0.2] * 6))
    before = len(joints.samples)
    expected = {"wrong_type", "bad_attachment", "sequence_backwards", "undecodable", "wrong_joint_count"}
    deadline = time.monotonic() + scaled(10)
    while time.monotonic() < deadline and not expected <= {f.code for f in faults.messages()}:
        time.sleep(0.05)
    codes = [f.code for f in faults.messages()]
    assert expected <= set(codes), codes
    assert codes.count("bad_attachment") == 2
    wrong = next(f for f in faults.messages() if f.code == "wrong_type")
    assert "RIHS01_0000" in wrong.reason and "/joint_command" in wrong.reason

    target = [0.3, -0.2, 0.1, -0.4, 0.2, 0.3, -0.1]
    # as a forward_position_controller on rmw_zenoh before 0.2.4 sends it, named fields and all: the arm goes there
    target_cdr = bytes(STORE.serialize_cdr(multiarray(target), "std_msgs/msg/Float64MultiArray"))
    array.publish_raw(target_cdr, attach=named_attachment(array.seq, time.time_ns(), array.gid))
    deadline = time.monotonic() + scaled(10)
    while time.monotonic() < deadline:
        if np.allclose(joints.messages()[-1].position, target, atol=1e-6):
            break
        time.sleep(0.05)
    assert np.allclose(joints.messages()[-1].position, target, atol=1e-6)
    joints.wait(before + 100, timeout_s=scaled(10))  # and publishing on: 100 states more, however fast they came
    assert processes.children["emulator"].poll() is None
    node.close()


def test_the_controller_says_why_an_arm_of_another_distro_is_never_heard(
    router: str, session: zenoh.Session, processes: Processes
) -> None:
    """Samples of another type hash never reach its subscription; the graph shows their publisher."""
    node = Ros2Node(session, "humble_driver")
    faults = node.subscribe("/hil/faults", "hil_msgs/msg/Fault")
    stale = node.publisher("/joint_states", "sensor_msgs/msg/JointState", type_hash="RIHS01_" + "1" * 64)
    processes.start("controller", hil_command("controller", "--wire", "rmw_zenoh", "--connect", router))
    deadline = time.monotonic() + scaled(20)
    while time.monotonic() < deadline and not any(f.code == "wrong_type" for f in faults.messages()):
        time.sleep(0.05)
    wrong = [f for f in faults.messages() if f.code == "wrong_type"]
    assert wrong and "/humble_driver publishes" in wrong[0].reason and "RIHS01_1111" in wrong[0].reason
    assert wrong[0].source == "controller"
    assert processes.children["controller"].poll() is None
    del stale
    node.close()


class Ros2Arm:
    """A position-controlled ROS 2 arm on rmw_zenoh: it goes where `/joint_command` says, and publishes
    `/joint_states` and a motion-capture pose of its flange at `rate_hz`."""

    def __init__(self, session: zenoh.Session, rate_hz: float = 250.0) -> None:
        self.node = Ros2Node(session, "lbr_driver")
        self.commands = self.node.subscribe("/joint_command", "sensor_msgs/msg/JointState")
        self.joints = self.node.publisher("/joint_states", "sensor_msgs/msg/JointState")
        self.pose = self.node.publisher("/vrpn_mocap/iiwa_ee/pose", "geometry_msgs/msg/PoseStamped")
        self.kinematics = Kinematics(read_urdf(None))  # the arm's physics, not its wire
        self.q = np.array([0.0, 0.4, 0.0, -1.2, 0.0, 0.6, 0.0])
        self.period_s = 1.0 / rate_hz
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        taken = 0
        while not self.stop.wait(self.period_s):
            with self.commands.lock:
                new = self.commands.samples[taken:]
                taken += len(new)
            if new:
                msg = STORE.deserialize_cdr(new[-1].payload, "sensor_msgs/msg/JointState")
                self.q = np.array(msg.position, dtype=np.float64)
            self.joints.publish_raw(self.joints_payload())
            self.pose.publish_raw(self.pose_payload())

    def _header(self) -> object:
        cls, now = STORE.types, time.time_ns()
        stamp = cls["builtin_interfaces/msg/Time"](sec=now // 10**9, nanosec=now % 10**9)
        return cls["std_msgs/msg/Header"](stamp=stamp, frame_id="world")

    def joints_payload(self) -> bytes:
        msg = STORE.types["sensor_msgs/msg/JointState"](
            header=self._header(), name=NAMES, position=self.q, velocity=np.zeros(0), effort=np.zeros(0)
        )
        return bytes(STORE.serialize_cdr(msg, "sensor_msgs/msg/JointState"))

    def pose_payload(self) -> bytes:
        cls = STORE.types
        oMee = self.kinematics.ee_pose(self.q)
        p, quat = oMee.translation, quat_xyzw(oMee.rotation)
        msg = cls["geometry_msgs/msg/PoseStamped"](
            header=self._header(),
            pose=cls["geometry_msgs/msg/Pose"](
                position=cls["geometry_msgs/msg/Point"](x=p[0], y=p[1], z=p[2]),
                orientation=cls["geometry_msgs/msg/Quaternion"](x=quat[0], y=quat[1], z=quat[2], w=quat[3]),
            ),
        )
        return bytes(STORE.serialize_cdr(msg, "geometry_msgs/msg/PoseStamped"))

    def close(self) -> None:
        self.stop.set()
        self.thread.join()
        self.node.close()


def test_the_controller_refuses_an_arms_samples_that_break_the_wire(
    router: str, session: zenoh.Session, processes: Processes
) -> None:
    arm = Ros2Arm(session)
    try:
        faults = arm.node.subscribe("/hil/faults", "hil_msgs/msg/Fault")
        status = arm.node.subscribe("/controller/status", "hil_msgs/msg/ControllerStatus")
        for name in ("controller", "trajectory"):
            processes.start(name, hil_command(name, "--wire", "rmw_zenoh", "--connect", router))
        status.wait(10, timeout_s=scaled(30))  # running against the arm
        payload = arm.joints_payload()
        arm.pose.publish_raw(arm.pose_payload(), attach=None)
        arm.joints.publish_raw(payload, attach=b"\x00" * 33)
        arm.joints.publish_raw(payload, attach=attachment(1, time.time_ns(), arm.joints.gid))  # long since sent
        expected = {"bad_attachment", "sequence_backwards"}
        deadline = time.monotonic() + scaled(10)
        while time.monotonic() < deadline and not expected <= {f.code for f in faults.messages()}:
            time.sleep(0.05)
        codes = [f.code for f in faults.messages() if f.source == "controller"]
        assert expected <= set(codes) and codes.count("bad_attachment") == 2, codes
        before = len(status.samples)
        time.sleep(scaled(1.0))
        assert len(status.samples) > before  # stepping on
    finally:
        arm.close()


def test_a_ros2_arm_replaces_the_emulator_and_the_run_records_as_ros2_bag_does(tmp_path: Path) -> None:
    port = free_port()
    router = f"tcp/127.0.0.1:{port}"
    record = tmp_path / "run.mcap"
    up = subprocess.Popen(
        hil_command(
            "up", "--wire", "rmw_zenoh", "--arm", "external", "--router", router, "--duration", "4",
            "--record", str(record),
        ),
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, start_new_session=True,
    )  # fmt: skip
    arm = None
    try:
        wait_for_port(port, timeout_s=30)
        with open_session(BusConfig(connect=(router,))) as session:
            arm = Ros2Arm(session)
            output = up.communicate(timeout=scaled(120))[0]
            commands = [read_attachment(r.attachment) for r in arm.commands.samples if r.attachment]
            arm.close()
            arm = None
    finally:
        if arm is not None:
            arm.close()
        if up.poll() is None:
            up.kill()
            up.wait()
    assert up.returncode == 0, output
    assert len(commands) >= 20 and commands[0][0] == 1
    assert [c[0] for c in commands] == list(range(1, len(commands) + 1))  # counted from 1, none lost
    summary = json.loads(record.with_suffix(".json").read_text())
    assert summary["iterations"] >= 20, output
    assert summary["rms_error_m"] is not None

    with record.open("rb") as f:  # read as a `ros2 bag record -s mcap` file is: ROS 2 topics, ros2msg schemas
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        summary_record = reader.get_summary()
        assert summary_record is not None
        channels = {c.topic: summary_record.schemas[c.schema_id] for c in summary_record.channels.values()}
        assert channels["/joint_command"].name == "sensor_msgs/msg/JointState"
        assert channels["/controller/status"].name == "hil_msgs/msg/ControllerStatus"
        assert {s.encoding for s in channels.values()} == {"ros2msg"}
        decoded = [m for _, _, _, m in reader.iter_decoded_messages(topics=["/joint_command"])]
    assert len(decoded) >= 20 and len(decoded[0].position) == 7


def test_virtual_time_gives_the_same_run_on_either_wire(tmp_path: Path) -> None:
    """Settling, as a ROS 2 arm needs, in lockstep: the same steps, errors and counts on both wires, and
    composed in one container as in separate processes."""
    summaries = []
    for wire, compose in (("rmw_zenoh", []), ("rmw_zenoh", ["--compose", "all"]), ("hil", [])):
        record = tmp_path / f"{wire}{len(compose)}.mcap"
        result = subprocess.run(
            hil_command(
                "up", "--wire", wire, "--match", "settle", "--clock", "sim", "--duration", "2",
                "--record", str(record), "--router", f"tcp/127.0.0.1:{free_port()}", *compose,
            ),
            capture_output=True, text=True, timeout=scaled(180),
        )  # fmt: skip
        assert result.returncode == 0, result.stdout + result.stderr
        summaries.append(json.loads(record.with_suffix(".json").read_text()))
    ros2, composed, hil = summaries
    assert ros2["iterations"] == composed["iterations"] == hil["iterations"] > 5
    assert ros2["rms_error_m"] == composed["rms_error_m"] == hil["rms_error_m"]
    renamed = {rmw.RosNames().topic(t.role)[1:]: f"hil/iiwa14/{t.suffix}" for t in TOPICS}
    for run in (ros2, composed):
        counts = {k: n for k, n in run["recorded_messages"].items() if k in renamed}
        assert {renamed[k]: n for k, n in counts.items()} == hil["recorded_messages"]


def _write_bag(path: Path, names: list[str], seconds: float = 3.0) -> Path:
    """A `ros2 bag record -s mcap` of a real arm, as rosbags' rosbag2 writer makes it: its joint states
    under /lbr at 100 Hz and a motion-capture pose of its flange."""
    from rosbags.rosbag2 import StoragePlugin, Writer

    cls = STORE.types
    kinematics = Kinematics(read_urdf(None))
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        joints = writer.add_connection("/lbr/joint_states", "sensor_msgs/msg/JointState", typestore=STORE)
        pose = writer.add_connection("/vrpn_mocap/iiwa_ee/pose", "geometry_msgs/msg/PoseStamped", typestore=STORE)
        t0 = time.time_ns()
        for i in range(int(seconds * 100)):
            t = t0 + i * 10_000_000
            header = cls["std_msgs/msg/Header"](
                stamp=cls["builtin_interfaces/msg/Time"](sec=t // 10**9, nanosec=t % 10**9), frame_id="world"
            )
            q = 0.3 * np.sin(np.arange(7) + i * 0.02)
            state = cls["sensor_msgs/msg/JointState"](
                header=header, name=names, position=q, velocity=np.zeros(7), effort=np.zeros(7)
            )
            writer.write(joints, t, STORE.serialize_cdr(state, "sensor_msgs/msg/JointState"))
            p = kinematics.ee_pose(q).translation
            msg = cls["geometry_msgs/msg/PoseStamped"](
                header=header,
                pose=cls["geometry_msgs/msg/Pose"](
                    position=cls["geometry_msgs/msg/Point"](x=p[0], y=p[1], z=p[2]),
                    orientation=cls["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0),
                ),
            )
            writer.write(pose, t, STORE.serialize_cdr(msg, "geometry_msgs/msg/PoseStamped"))
    return next(path.glob("*.mcap"))


def test_analyze_reads_a_ros2_bag_of_a_real_arm_and_says_what_it_lacks(tmp_path: Path) -> None:
    bag = _write_bag(tmp_path / "bag", [f"lbr_A{i}" for i in range(1, 8)])
    result = subprocess.run(
        hil_command("analyze", str(bag), "--out", str(tmp_path / "out"), "--no-figures", "--ros-namespace", "/lbr"),
        capture_output=True, text=True, timeout=scaled(120),
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    out = result.stdout
    assert "/lbr/joint_states: 300 messages, 100.0 Hz (joints)" in out
    assert "/vrpn_mocap/iiwa_ee/pose: 300 messages, 100.0 Hz (ee_pose)" in out
    assert "joints: 300 samples, 0 beyond the position limits" in out
    assert "names lbr_A1" in out  # the driver's own names, taken in joint order
    assert "tracking error: not given, the recording has no /lbr/reference_pose (reference)" in out
    assert "control steps: not given, the recording has no /lbr/controller/status (status)" in out
    summary = json.loads((tmp_path / "out" / "bag.json").read_text())
    assert summary["contents"]["joints"]["max_speed_ratio"] > 0
    assert summary["contents"]["pose_path"]["length_m"] > 0.01
    # without the namespace, it says the joint states are what it lacks
    result = subprocess.run(
        hil_command("analyze", str(bag), "--out", str(tmp_path / "out2"), "--no-figures"),
        capture_output=True, text=True, timeout=scaled(120),
    )  # fmt: skip
    assert result.returncode == 0 and "joint positions and speeds: not given, the recording has no /joint_states" in (
        result.stdout
    )


@pytest.mark.parametrize("wire", ["hil", "rmw_zenoh"])
def test_a_ros2_bag_of_a_real_arm_stands_in_for_the_emulator(
    wire: str, router: str, session: zenoh.Session, processes: Processes, tmp_path: Path
) -> None:
    bag = _write_bag(tmp_path / "bag", NAMES, seconds=2.0)
    node = Ros2Node(session, "watcher")
    seen: list[str] = []
    if wire == "rmw_zenoh":
        joints = node.subscribe("/joint_states", "sensor_msgs/msg/JointState")
    else:
        _sub = session.declare_subscriber("hil/iiwa14/state/joints", lambda s: seen.append(str(s.key_expr)))
    processes.start(
        "replay",
        hil_command(
            "replay", str(bag), "--replace", "emulator", "--from-ros-namespace", "/lbr", "--no-progress",
            "--connect", router, "--wire", wire,
        ),
    )  # fmt: skip
    assert processes.children["replay"].wait(timeout=scaled(60)) == 0, processes.log("replay")
    if wire == "rmw_zenoh":
        received = joints.wait(150, timeout_s=scaled(5))
        assert [read_attachment(r.attachment)[0] for r in received[:3]] == [1, 2, 3]  # type: ignore[arg-type]
        assert list(joints.messages()[0].name) == NAMES
    else:
        assert len(seen) >= 150
    node.close()


if __name__ == "__main__":
    sys.exit(pytest.main([__file__]))
