"""The live view against independent clients: the plain `websockets` library speaking Foxglove's
WebSocket protocol (JSON ops, then binary message frames of opcode 1, u32 subscription id, u64 log time
and the payload) under either of its names, `foxglove.sdk.v1` and `foxglove.websocket.v1`, and
Foxglove's own protocol library, `@foxglove/ws-protocol`, under Node.js (tests/foxglove-client)."""

from __future__ import annotations

import fcntl
import json
import math
import os
import shutil
import socket
import struct
import subprocess
import tempfile
import threading
import time
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import zenoh
from mcap.records import Schema
from mcap_ros2.decoder import DecoderFactory
from websockets.exceptions import ConnectionClosed, InvalidStatus
from websockets.sync.client import ClientConnection, connect
from websockets.typing import Subprotocol

from hil.bus import BusConfig
from hil.codec import msgdef
from hil.keys import TOPICS, Keys
from hil.recording import metadata, read_by_key
from hil.summary import STEADY_STATE_FROM, tracked_path, tracking_error
from services.recorder.sink import RECORDED_METADATA, KeyStats
from services.view.front import Handshake, answer, handshake
from services.view.layout import layout_json
from services.view.tracking import Tracking
from tests.conftest import (
    SHARE_DIR_ENV,
    Processes,
    free_port,
    hil_command,
    scaled,
    up_summary,
    wait_alive,
    wait_for_port,
)

SUBPROTOCOL = "foxglove.sdk.v1"
LEGACY = "foxglove.websocket.v1"
"""The protocol's name before foxglove-sdk, which Foxglove's own client library offers alone."""
MESSAGE_DATA = 1
NODE_CLIENT = Path(__file__).parent / "foxglove-client"


class Client:
    """A Foxglove WebSocket client: the channels advertised, subscriptions, and the messages that came."""

    def __init__(
        self, port: int, max_queue: int | None = 4096, close_timeout_s: float = 10.0, subprotocol: str = SUBPROTOCOL
    ) -> None:
        self._connection = connect(
            f"ws://127.0.0.1:{port}",
            subprotocols=[Subprotocol(subprotocol)],
            max_queue=max_queue,
            open_timeout=scaled(10),
            close_timeout=close_timeout_s,
        )
        self.ws: ClientConnection = self._connection.__enter__()
        assert self.ws.subprotocol == subprotocol
        self.closed = False
        self.channels: dict[str, dict[str, Any]] = {}
        self.status: list[dict[str, Any]] = []
        self.messages: dict[int, list[tuple[int, bytes]]] = defaultdict(list)
        self._next_id = 1
        self.subscribed: dict[str, int] = {}

    def read(self, seconds: float) -> None:
        deadline = time.monotonic() + seconds
        while (left := deadline - time.monotonic()) > 0:
            try:
                frame = self.ws.recv(timeout=left)
            except TimeoutError:
                return
            except ConnectionClosed:  # the server has stopped: the run is over
                self.closed = True
                return
            if isinstance(frame, bytes):
                op, sub, log_time = struct.unpack_from("<BIQ", frame)
                assert op == MESSAGE_DATA
                self.messages[sub].append((log_time, frame[13:]))
                continue
            message = json.loads(frame)
            if message["op"] == "advertise":
                self.channels.update({c["topic"]: c for c in message["channels"]})
            elif message["op"] == "status":
                self.status.append(message)

    def wait_for_topics(self, topics: set[str], timeout_s: float = 15.0) -> None:
        deadline = time.monotonic() + scaled(timeout_s)
        while not topics <= set(self.channels) and time.monotonic() < deadline:
            self.read(0.2)
        assert topics <= set(self.channels), sorted(topics - set(self.channels))

    def subscribe(self, topic: str) -> int:
        sub = self._next_id
        self._next_id += 1
        channel = self.channels[topic]["id"]
        self.ws.send(json.dumps({"op": "subscribe", "subscriptions": [{"id": sub, "channelId": channel}]}))
        self.subscribed[topic] = sub
        return sub

    def unsubscribe(self, topic: str) -> None:
        self.ws.send(json.dumps({"op": "unsubscribe", "subscriptionIds": [self.subscribed.pop(topic)]}))

    def decoder(self, topic: str) -> Any:
        c = self.channels[topic]
        schema = Schema(id=1, name=c["schemaName"], encoding=c["schemaEncoding"], data=c["schema"].encode())
        return DecoderFactory().decoder_for(c["encoding"], schema)

    def close(self) -> None:
        self._connection.__exit__(None, None, None)


def _arm_topics(ns: str) -> set[str]:
    keys = Keys(ns)
    return {"/" + keys.of(t.role) for t in TOPICS} | {f"/{ns}/view/tracking", f"/{ns}/view/joint_limits"}


def test_the_shipped_layout_is_the_one_the_view_writes(tmp_path: Path) -> None:
    """docs/foxglove-layout.json names the channels the view serves, and cannot drift from them."""
    shipped = Path(__file__).parent.parent / "docs" / "foxglove-layout.json"
    assert shipped.read_text() == layout_json(Keys())
    text = shipped.read_text()
    for topic in ("/hil/iiwa14/robot_description", "/hil/iiwa14/view/tracking.norm_m", "/hil/iiwa14/faults"):
        assert topic in text
    ros = layout_json(BusConfig(wire="rmw_zenoh", ros_namespace="/lbr").keys())
    assert "/lbr/robot_description" in ros and "/lbr/view/joint_limits.fraction[6]" in ros


def _request(*protocols: str) -> bytes:
    lines = ["GET / HTTP/1.1", "Host: 127.0.0.1:8765", "Upgrade: websocket", "Connection: Upgrade"]
    lines += ["Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==", "Sec-WebSocket-Version: 13"]
    lines += [f"Sec-WebSocket-Protocol: {p}" for p in protocols]
    return ("\r\n".join(lines) + "\r\n\r\n").encode()


def test_the_front_hands_either_name_to_the_sdk_and_answers_with_the_clients() -> None:
    for offered in (SUBPROTOCOL, f"{LEGACY}, {SUBPROTOCOL}", "foxglove.sdk.v1.1"):  # the SDK's: as it is
        assert handshake(_request(offered)) == Handshake(_request(offered))
    legacy = handshake(_request(LEGACY))
    assert legacy.legacy and legacy.request is not None
    kept = [line for line in _request(LEGACY).split(b"\r\n") if not line.startswith(b"Sec-WebSocket-Protocol")]
    assert legacy.request.split(b"\r\n") == [*kept[:-2], b"Sec-WebSocket-Protocol: foxglove.sdk.v1", b"", b""]
    two_headers = handshake(_request("foo", LEGACY))  # a header per name is a list too
    assert two_headers.legacy
    sdk_answer = (
        b"HTTP/1.1 101 Switching Protocols\r\nsec-websocket-protocol: foxglove.sdk.v1\r\nupgrade: websocket\r\n\r\n"
    )
    assert answer(sdk_answer) == sdk_answer.replace(b"foxglove.sdk.v1", LEGACY.encode())
    for offered in (("foxglove.websocket.v2",), (), ("Foxglove.SDK.v1",)):
        refused = handshake(_request(*offered))
        assert refused.request is None and refused.refusal.startswith(b"HTTP/1.1 400 Bad Request\r\n")
        assert SUBPROTOCOL.encode() in refused.refusal and LEGACY.encode() in refused.refusal


def test_tracking_sums_the_error_as_the_summary_does() -> None:
    rng = np.random.default_rng(3)
    t_ref = np.arange(0, 2_000_000_000, 1_000_000, dtype=np.int64) + 10**18
    x_ref = np.column_stack([np.sin(t_ref * 1e-9), np.cos(t_ref * 1e-9), np.full(t_ref.size, 0.5)])
    t_pose = t_ref[5:-1] + 300_000  # a pose 0.3 ms after each reference, lagging by 5 references
    x_pose = x_ref[:-6] + rng.normal(0, 1e-4, (t_pose.size, 3))
    _, err = tracking_error(t_ref.astype(np.float64), x_ref, t_pose.astype(np.float64), x_pose)
    for batch in (1, 7, 500, 5000):  # in batches of any size, the poses some batches behind the references
        tracking, last = Tracking(), None
        n = t_ref.size // batch + 4
        for k in range(n):
            r = slice(k * batch, (k + 1) * batch)
            p = slice(max(0, (k - 3) * batch), max(0, (k - 2) * batch))
            last = tracking.add(t_ref[r], x_ref[r], t_pose[p], x_pose[p], "truth") or last
        assert last is not None and last["count"] == err.size, batch
        assert last["rms_m"] == pytest.approx(math.sqrt(np.mean(err**2)), rel=1e-9)


def test_the_live_view_serves_a_run_to_a_foxglove_client(tmp_path: Path) -> None:
    view_port, router = free_port(), f"tcp/127.0.0.1:{free_port()}"
    record = tmp_path / "run.mcap"
    up = subprocess.Popen(
        hil_command(
            "up", "--controller", "pinv", "--duration", "8", "--record", str(record), "--router", router,
            "--view", str(view_port),
        ),
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, start_new_session=True,
    )  # fmt: skip
    client = legacy = None
    try:
        wait_for_port(view_port, timeout_s=60)
        client = Client(view_port)
        legacy = Client(view_port, subprotocol=LEGACY)  # a second client, under the protocol's older name
        client.wait_for_topics(_arm_topics("hil/iiwa14"))
        legacy.wait_for_topics(_arm_topics("hil/iiwa14"))
        assert legacy.channels == client.channels
        legacy_joints = legacy.subscribe("/hil/iiwa14/state/joints")
        legacy_tracking = legacy.subscribe("/hil/iiwa14/view/tracking")
        for t in TOPICS:  # every key with the recorder's schema
            c = client.channels["/hil/iiwa14/" + t.suffix]
            assert (c["schemaName"], c["schemaEncoding"], c["encoding"]) == (t.typename, "ros2msg", "cdr")
            assert c["schema"] == msgdef(t.typename)
        joints_topic, tracking_topic = "/hil/iiwa14/state/joints", "/hil/iiwa14/view/tracking"
        joints, tracking = client.subscribe(joints_topic), client.subscribe(tracking_topic)
        client.read(scaled(3.0))
        assert len(client.messages[joints]) > 20
        decode = client.decoder(joints_topic)
        positions = [decode(payload).position for _, payload in client.messages[joints][:5]]
        assert all(len(p) == 7 for p in positions)
        legacy.read(0.5)
        assert len(legacy.messages[legacy_joints]) > 20
        assert all(len(decode(payload).position) == 7 for _, payload in legacy.messages[legacy_joints][:5])
        assert json.loads(legacy.messages[legacy_tracking][-1][1])["count"] > 0
        legacy.unsubscribe("/hil/iiwa14/state/joints")
        legacy.read(1.0)  # what was on its way
        legacy_stopped_at = len(legacy.messages[legacy_joints])
        legacy.read(1.0)
        assert len(legacy.messages[legacy_joints]) == legacy_stopped_at, "frames still came after unsubscribing"
        legacy.close()
        legacy = None
        client.unsubscribe(joints_topic)
        client.read(1.0)  # what was on its way
        stopped_at = len(client.messages[joints])
        while up.poll() is None and not client.closed:
            client.read(0.5)
        assert len(client.messages[joints]) <= stopped_at + 1, "frames still came after unsubscribing"
        output = up.communicate(timeout=scaled(60))[0]
    finally:
        for each in (client, legacy):
            if each is not None:
                each.close()
        if up.poll() is None:
            up.kill()
            up.wait()
    assert up.returncode == 0, output
    assert f"live view for Foxglove on ws://127.0.0.1:{view_port}" in output
    summary = json.loads(record.with_suffix(".json").read_text())
    derived = [json.loads(payload) for _, payload in client.messages[tracking]]
    # the measured pose until the true one comes (the emulator publishes the truth once its thread is
    # idle: later than the measured pose on a busy machine), then the truth and nothing else
    sources = [d["pose"] for d in derived]
    truth_from = sources.index("hil/iiwa14/truth/ee_pose")
    assert set(sources[:truth_from]) <= {"hil/iiwa14/state/ee_pose"}, sources
    assert set(sources[truth_from:]) == {"hil/iiwa14/truth/ee_pose"}, sources
    derived = derived[truth_from:]
    assert len(derived) > 50
    keys = Keys()
    recorded = read_by_key(record, [keys.reference_pose, keys.truth_ee_pose])
    path = tracked_path(recorded, keys.reference_pose, keys.truth_ee_pose)  # as the summary computes it
    assert path is not None
    duration_ns = summary["duration_s"] * 1e9
    start = next(d for d in derived if d["stamp_ns"] - path.t0_ns >= STEADY_STATE_FROM * duration_ns)
    end = [d for d in derived if d["stamp_ns"] - path.t0_ns <= duration_ns][-1]
    rms = math.sqrt((end["sum_sq_m2"] - start["sum_sq_m2"]) / (end["count"] - start["count"]))
    # the summary's RMS over the same poses: those after the first message of the window, up to the last
    # (the channel's messages are 1/60 s apart, and the error may change fast there, as the arm converges)
    stamps = path.t_s * 1e9 + path.t0_ns
    half_period = 400_000  # poses are 1 ms apart; float64 stamps are good to 256 ns
    window = (stamps > start["stamp_ns"] + half_period) & (stamps <= end["stamp_ns"] + half_period)
    assert int(window.sum()) == end["count"] - start["count"]  # every pose, none twice
    assert rms == pytest.approx(math.sqrt(float(np.mean(path.error[window] ** 2))), rel=0.01)
    # and the summary's RMS is the same path's over its own window, which differs from the view's by the
    # view's first message period: exact each, not within a margin of each other (the error converging
    # fast at the window's start, a busy machine's run, moved the two RMS 27% apart)
    steady = path.error[path.t_s >= STEADY_STATE_FROM * path.duration_s]
    assert summary["rms_error_m"] == pytest.approx(float(np.sqrt(np.mean(steady**2))), rel=1e-9)
    assert derived[-1]["steps_per_s"] > 10


def _up(tmp_path: Path, name: str, *extra: str) -> dict[str, Any]:
    return up_summary(tmp_path / f"{name}.mcap", "--controller", "pinv", "--duration", "6", *extra)


@pytest.mark.alone  # it compares the steps/s of two runs
def test_a_stalled_client_costs_the_run_nothing(tmp_path: Path) -> None:
    """A client that subscribes to everything and never reads, for a whole 6 s run: the run records
    everything and steps as fast as without a view, within noise. It offers the protocol's older name, so
    the view's front relays it. What it does not read waits in the kernel's socket buffers toward it (the
    send queue grows by about 115 KB/s at the default rates, up to 4 MB here: about 35 s), then the front
    reads no more from the SDK's server than its 64 KB buffer holds, and the server drops the oldest
    beyond its backlog; either way nothing waits for the client."""
    view_port = free_port()
    stalled: list[Client] = []

    def stall() -> None:
        wait_for_port(view_port, timeout_s=60)
        # it reads one frame ahead, then leaves the socket unread, so it never reads the server's close:
        # closing it waits out its close timeout
        client = Client(view_port, max_queue=1, close_timeout_s=0.5, subprotocol=LEGACY)  # through the front
        client.wait_for_topics(_arm_topics("hil/iiwa14"))
        for topic in list(client.channels):
            client.subscribe(topic)
        stalled.append(client)

    thread = threading.Thread(target=stall, daemon=True)
    thread.start()
    with_client = _up(tmp_path, "stalled", "--view", str(view_port))
    thread.join(timeout=5)
    assert stalled, "the stalled client did not connect"
    stalled[0].close()
    alone = _up(tmp_path, "alone")
    for name, run in (("stalled", with_client), ("alone", alone)):  # nothing published is lost either way
        counts = metadata(tmp_path / f"{name}.mcap")[RECORDED_METADATA]
        published = {k: KeyStats.published_of(v) for k, v in counts.items()}
        shared = {Keys().faults, Keys().diagnostics}  # published by every service, each numbering its own
        lost = {k: n - run["recorded_messages"][k] for k, n in published.items() if n is not None and k not in shared}
        assert lost and all(n == 0 for n in lost.values()), lost
    assert with_client["recorded_messages"].keys() == alone["recorded_messages"].keys()
    assert with_client["iteration_rate_hz"] > 0.5 * alone["iteration_rate_hz"]


def test_the_view_sees_arms_started_before_and_after_it_and_survives_garbage(
    router: str, session: zenoh.Session, processes: Processes
) -> None:
    processes.start("arm_a", hil_command("emulator", "--connect", router, "--ns", "hil/a", "--profile", "ideal"))
    wait_alive(session, "hil/a/alive/emulator")
    port = free_port()
    processes.start("view", hil_command("view", "--connect", router, "--port", str(port)))
    wait_for_port(port, timeout_s=30)
    client = Client(port, subprotocol=LEGACY)
    try:
        client.wait_for_topics(_arm_topics("hil/a"))
        processes.start("arm_b", hil_command("emulator", "--connect", router, "--ns", "hil/b", "--profile", "ideal"))
        client.wait_for_topics(_arm_topics("hil/b"))
        client.ws.send("{not json")
        client.ws.send(json.dumps({"op": "subscribe", "subscriptions": [{"id": 99, "channelId": 123456}]}))
        sub = client.subscribe("/hil/b/state/joints")
        limits = client.subscribe("/hil/b/view/joint_limits")
        client.read(scaled(2.0))
        assert len(client.messages[sub]) > 10  # the server goes on, and so does the flow
        joint_limits = json.loads(client.messages[limits][-1][1])  # the arm's own URDF, by query
        assert len(joint_limits["fraction"]) == 7 and all(-1 <= f <= 1 for f in joint_limits["fraction"])
        assert joint_limits["names"] == [f"iiwa_joint_{i}" for i in range(1, 8)]
        assert len(client.status) >= 2 and all(s["level"] == 2 for s in client.status)
    finally:
        client.close()
    assert processes.children["view"].poll() is None


@pytest.fixture(scope="session")
def foxglove_client() -> Path:
    """tests/foxglove-client/client.js, its packages installed from its lock (npm ci, once per lock, shared
    by the run's workers); skips, naming what is missing, where Node.js or npm is not there."""
    if shutil.which("node") is None:
        pytest.skip("node is missing: Foxglove's client library runs under Node.js")
    installed, lock = NODE_CLIENT / "node_modules" / ".package-lock.json", NODE_CLIENT / "package-lock.json"
    with open(Path(os.environ.get(SHARE_DIR_ENV, tempfile.gettempdir())) / "foxglove-client.lock", "a") as held:
        fcntl.flock(held, fcntl.LOCK_EX)
        if not installed.exists() or installed.stat().st_mtime < lock.stat().st_mtime:
            if shutil.which("npm") is None:
                pytest.skip("npm is missing: it installs Foxglove's client library (tests/foxglove-client)")
            result = subprocess.run(
                ["npm", "ci", "--no-audit", "--no-fund", "--prefix", str(NODE_CLIENT)],
                capture_output=True, text=True, timeout=scaled(300),
            )  # fmt: skip
            assert result.returncode == 0, result.stdout + result.stderr
    return NODE_CLIENT / "client.js"


def test_clients_of_either_protocol_name_share_one_view_and_others_get_a_reason(
    router: str, session: zenoh.Session, processes: Processes, foxglove_client: Path
) -> None:
    """Foxglove's own client library as its example uses it (foxglove.websocket.v1), a client offering
    only foxglove.sdk.v1 and one offering only foxglove.websocket.v1, on one view at once: each lists
    the channels and receives joint states it decodes. A client offering neither gets HTTP 400 naming both."""
    processes.start("emulator", hil_command("emulator", "--connect", router, "--profile", "ideal"))
    wait_alive(session, "hil/iiwa14/alive/emulator")
    port = free_port()
    processes.start("view", hil_command("view", "--connect", router, "--port", str(port)))
    wait_for_port(port, timeout_s=30)
    topic, url = "/hil/iiwa14/state/joints", f"ws://127.0.0.1:{port}"
    node = processes.start("node", ["node", str(foxglove_client), url, topic, str(scaled(5.0))])
    clients = [Client(port), Client(port, subprotocol=LEGACY)]
    try:
        subscriptions = []
        for client in clients:
            client.wait_for_topics(_arm_topics("hil/iiwa14"))
            subscriptions.append(client.subscribe(topic))
        for client, sub in zip(clients, subscriptions, strict=True):
            client.read(scaled(1.5))
            assert len(client.messages[sub]) > 20
            decode = client.decoder(topic)
            assert all(len(decode(payload).position) == 7 for _, payload in client.messages[sub])
    finally:
        for client in clients:
            client.close()
    assert node.wait(timeout=scaled(30)) == 0, processes.log("node")
    events = [json.loads(line) for line in processes.log("node").splitlines() if line.startswith("{")]
    assert events[0] == {"event": "open", "protocol": LEGACY}, events
    advertised = set().union(*(e["topics"] for e in events if e["event"] == "advertise"))
    assert _arm_topics("hil/iiwa14") <= advertised
    done = events[-1]
    assert done["event"] == "done" and done["messages"] > 20 and done["decoded"] == done["messages"], done
    assert done["first"]["name"] == [f"iiwa_joint_{i}" for i in range(1, 8)] and len(done["first"]["position"]) == 7
    assert not [e for e in events if e["event"] == "error"], events

    for offered in (["foxglove.websocket.v2"], None):  # neither name, or no subprotocol at all
        with pytest.raises(InvalidStatus) as refused:
            connect(url, subprotocols=[Subprotocol(p) for p in offered] if offered else None, open_timeout=scaled(10))
        assert refused.value.response.status_code == 400
        body = refused.value.response.body.decode()
        assert SUBPROTOCOL in body and LEGACY in body, body
    assert processes.children["view"].poll() is None


def test_the_view_refuses_a_port_in_use_and_an_unreachable_bus_in_one_line(router: str) -> None:
    with socket.socket() as held:
        held.bind(("127.0.0.1", 0))
        held.listen()
        port = held.getsockname()[1]
        result = subprocess.run(
            hil_command("view", "--connect", router, "--port", str(port)),
            capture_output=True, text=True, timeout=scaled(60),
        )  # fmt: skip
    assert result.returncode == 2 and result.stderr.startswith("ERROR: port: cannot listen on"), result.stderr
    assert result.stderr.count("\n") == 1
    result = subprocess.run(
        hil_command("view", "--connect", f"tcp/127.0.0.1:{free_port()}", "--connect-timeout", "1"),
        capture_output=True, text=True, timeout=scaled(60),
    )  # fmt: skip
    assert result.returncode == 1 and result.stderr.startswith("ERROR: cannot join the bus"), result.stderr


def test_a_replay_is_served_live_and_ends_with_its_view(pinv_run: Path, router: str, processes: Processes) -> None:
    port = free_port()
    replay = processes.start(
        "replay",
        hil_command(
            "replay", str(pinv_run), "--connect", router, "--view", str(port), "--end", "3", "--rate", "0.5",
            "--no-progress",
        ),
    )  # fmt: skip
    wait_for_port(port, timeout_s=30)
    client = Client(port, subprotocol=LEGACY)
    try:
        client.wait_for_topics({"/hil/iiwa14/state/joints"})
        sub = client.subscribe("/hil/iiwa14/state/joints")
        # the channel is there from the replay's start, its messages once it plays (it waits up to 1 s for
        # a listener, then reads the file): 2 s from the first, of the 6 s it plays
        deadline = time.monotonic() + scaled(15.0)
        while not client.messages[sub] and not client.closed and time.monotonic() < deadline:
            client.read(0.1)
        assert client.messages[sub], "no joint state came"
        client.read(2.0)
        assert len(client.messages[sub]) > 20
    finally:
        client.close()
    assert replay.wait(timeout=scaled(30)) == 0, processes.log("replay")  # ends by itself, view and all


def test_the_view_on_the_ros2_wire_names_topics_as_ros2_does(
    router: str, session: zenoh.Session, processes: Processes
) -> None:
    processes.start("emulator", hil_command("emulator", "--connect", router, "--wire", "rmw_zenoh"))
    port = free_port()
    processes.start("view", hil_command("view", "--connect", router, "--port", str(port), "--wire", "rmw_zenoh"))
    wait_for_port(port, timeout_s=30)
    client = Client(port)
    try:
        client.wait_for_topics({"/joint_states", "/tf_static", "/robot_description", "/view/tracking"})
        sub = client.subscribe("/joint_states")
        client.read(scaled(2.0))
        assert len(client.decoder("/joint_states")(client.messages[sub][0][1]).position) == 7
    finally:
        client.close()
