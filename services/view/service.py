"""The live view: a Foxglove WebSocket server (Foxglove's own SDK, foxglove-sdk) showing the bus while
a run goes on, behind a front that takes clients of either name of the protocol (`services.view.front`).

Every key of every arm the view sees on the bus is advertised with the topic name, schema name and
ros2msg schema text the recorder writes (`hil.channels`), and sent as the raw CDR bytes from the bus.
Nothing is subscribed on the bus until a client subscribes to a channel, each channel is thinned to a
rate a browser can draw, and a client that falls behind loses its oldest messages: the bus never waits
for a browser. A derived channel per arm carries the tracking error and the controller's step rate.
"""

from __future__ import annotations

import argparse
import functools
import logging
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Final
from urllib.parse import quote

import foxglove
import numpy as np

from hil.bus import BusConfig
from hil.channels import MESSAGE_ENCODING, SCHEMA_ENCODING, channel_spec
from hil.codec import MsgType, codec, header_stamp_ns
from hil.errors import ConfigError, DecodeError, HilError, MessageError
from hil.executor import Context, Delivery, Newest, Node
from hil.keys import TOPICS, Keys, Role
from hil.messages import joint_positions, pose_layout, read_pose, stamp_ns
from hil.rmw import EXTRA_TOPICS
from hil.robot import ArmSpec, read_urdf
from services.view.front import Front
from services.view.tracking import TRACKING_SCHEMA, Tracking

__all__ = ["DEFAULT_RATES_HZ", "ViewConfig", "add_arguments", "config_from_args", "prepare"]

NAME = "view"
DEFAULT_RATES_HZ: Final = {
    Role.JOINTS: 60.0,
    Role.EE_POSE: 60.0,
    Role.TRUTH: 60.0,
    Role.REFERENCE: 60.0,
    Role.COMMAND: 60.0,
    Role.STATUS: 60.0,
    Role.TF: 30.0,
    Role.CLOCK: 10.0,
}
"""Most messages per second each role's channel sends a client; the others (faults, diagnostics, the
description) go out as they come."""
TRACKING_RATE_HZ: Final = 60.0
LIMITS_RATE_HZ: Final = 30.0
QUERY_TIMEOUT_S: Final = 1.0
LIMITS_SCHEMA: Final = {
    "type": "object",
    "title": "hil.JointLimits",
    "properties": {
        "stamp_ns": {"type": "integer"},
        "names": {"type": "array", "items": {"type": "string"}},
        "position_rad": {"type": "array", "items": {"type": "number"}},
        "lower_rad": {"type": "array", "items": {"type": "number"}},
        "upper_rad": {"type": "array", "items": {"type": "number"}},
        "fraction": {
            "type": "array",
            "items": {"type": "number"},
            "description": "each joint within its range: -1 at the lower limit, +1 at the upper",
        },
    },
}
APP_URL: Final = "https://app.foxglove.dev?ds=foxglove-websocket&ds.url="
"""The Foxglove app's link that opens a WebSocket connection, the server's URL quoted after it."""
LOOK_S: Final = 0.05
"""How often the view looks for new arms and for channels a client has subscribed to or left."""
PUMP_S: Final = 0.008
"""How often the view takes what is due from the bus: half the fastest channel's period."""
EVENTS_HELD: Final = 1024
SAMPLES_HELD: Final = 65_536
"""What a FIFO holds between two pumps: far more than 8 ms of an arm brings."""


@dataclass(frozen=True)
class ViewConfig:
    port: int = 8765
    host: str = "127.0.0.1"
    rates: tuple[tuple[str, float], ...] = field(default=())
    """(role, Hz) overriding `DEFAULT_RATES_HZ`; 0 sends every message."""
    backlog: int = 1024
    """Messages the server holds for one client before it drops the oldest."""
    layout_out: str | None = None
    """A file to write the Foxglove layout for this arm into (`services.view.layout`)."""

    def __post_init__(self) -> None:
        if not 0 < self.port < 65536:
            raise ConfigError("port", f"must be within [1, 65535], got {self.port}")
        known = {t.role for t in TOPICS} | set(EXTRA_TOPICS) | {"tracking", "joint_limits"}
        for role, hz in self.rates:
            if role not in known:
                raise ConfigError("rate", f"unknown role {role!r}; expected one of {', '.join(sorted(known))}")
            if not 0 <= hz <= 10_000:
                raise ConfigError("rate", f"{role}: must be within [0, 10000] Hz, got {hz}")
        if not 1 <= self.backlog <= 1_000_000:
            raise ConfigError("backlog", f"must be within [1, 1000000], got {self.backlog}")

    def rate_hz(self, role: str) -> float:
        rates = {**DEFAULT_RATES_HZ, "tracking": TRACKING_RATE_HZ, "joint_limits": LIMITS_RATE_HZ, **dict(self.rates)}
        return rates.get(role, 0.0)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    d = ViewConfig()
    parser.add_argument("--port", type=int, default=d.port, help="WebSocket port (default %(default)s)")
    parser.add_argument("--host", default=d.host, help="address to listen on (default %(default)s)")
    parser.add_argument(
        "--rate",
        action="append",
        default=[],
        metavar="ROLE=HZ",
        help="most messages per second a client gets of a role (joints, tf, tracking, ...; 0: all), repeatable "
        "(defaults: 60 Hz, tf 30 Hz, clock 10 Hz, events as they come)",
    )
    parser.add_argument(
        "--backlog", type=int, default=d.backlog, help="messages held per client before the oldest are dropped"
    )
    parser.add_argument(
        "--layout-out", metavar="FILE", help="write the Foxglove layout for this arm's names into FILE, and serve"
    )


def config_from_args(args: argparse.Namespace) -> ViewConfig:
    rates = []
    for item in args.rate:
        role, sep, hz = item.partition("=")
        try:
            rates.append((role.strip(), float(hz)))
        except ValueError:
            sep = ""
        if not sep:
            raise ConfigError("rate", f"expected ROLE=HZ, got {item!r}")
    return ViewConfig(
        port=args.port, host=args.host, rates=tuple(rates), backlog=args.backlog, layout_out=args.layout_out
    )


class Thinned:
    """One role's channel, while a client listens: the newest sample, taken at most `rate_hz` times a
    second by the view's timer (no Python runs per sample from the bus); a role sent in full (rate 0:
    faults, diagnostics) as every sample came."""

    def __init__(self, channel: foxglove.Channel, key: str, rate_hz: float) -> None:
        self.channel, self.key = channel, key
        self.period_ns = round(1e9 / rate_hz) if rate_hz else 0
        self._next_ns = 0
        self._ctx: Context | None = None
        self._newest: Newest | None = None
        self._sent: bytes | None = None
        self._every: object = None
        self._came: deque[bytes] = deque(maxlen=EVENTS_HELD)

    @property
    def is_open(self) -> bool:
        return self._ctx is not None

    def open(self, ctx: Context) -> None:
        self._ctx = ctx
        if self.period_ns:
            self._newest = ctx.newest(self.key)
        else:
            self._every = ctx.observe(self.key, lambda s: self._came.append(s.payload))

    def pump(self, now_ns: int) -> None:
        if self._ctx is None or now_ns < self._next_ns:
            return
        if self._newest is not None:
            payload = self._newest.poll()
            if payload is not None and payload is not self._sent:
                self.channel.log(payload, log_time=time.time_ns())
                self._sent = payload
                self._next_ns = now_ns + self.period_ns
            return
        while self._came:
            self.channel.log(self._came.popleft(), log_time=time.time_ns())

    def close(self) -> None:
        if self._ctx is not None:
            self._ctx.drop(self._newest if self._newest is not None else self._every)
            self._ctx, self._newest, self._every, self._sent = None, None, None, None
            self._came.clear()


class Derived:
    """An arm's tracking channel, while a client listens: every reference, pose and controller status,
    taken from FIFOs by the view's thread; the true pose when the arm publishes one (as the summary
    takes it), else the measured one."""

    def __init__(self, channel: foxglove.Channel, keys: Keys, rate_hz: float) -> None:
        self.channel, self.keys = channel, keys
        self.period_ns = round(1e9 / rate_hz) if rate_hz else 0
        self._next_ns = 0
        self._layout = pose_layout()
        self._tracking = Tracking()
        self._source: str | None = None
        self._latest: dict[str, Any] | None = None
        self._ctx: Context | None = None
        self._handles: list[object] = []
        self._came: dict[str, deque[bytes]] = {}

    @property
    def is_open(self) -> bool:
        return self._ctx is not None

    def open(self, ctx: Context) -> None:
        self._tracking, self._source, self._latest = Tracking(), None, None
        self._ctx = ctx
        k = self.keys
        self._came = {
            key: deque(maxlen=SAMPLES_HELD) for key in (k.reference_pose, k.truth_ee_pose, k.ee_pose, k.status)
        }
        self._handles = [ctx.observe(key, functools.partial(_hold, held)) for key, held in self._came.items()]

    def close(self) -> None:
        if self._ctx is not None:
            for handle in self._handles:
                self._ctx.drop(handle)
        self._ctx, self._handles = None, []

    def pump(self, now_ns: int) -> None:
        k = self.keys
        taken = {key: list(held) for key, held in self._came.items()}
        for held in self._came.values():
            held.clear()
        for payload in taken.get(k.status, []):
            stamp = header_stamp_ns(payload)
            self._tracking.step(stamp if stamp is not None else time.time_ns())
        if taken.get(k.truth_ee_pose) and self._source != k.truth_ee_pose:  # the truth, once there is one
            self._tracking.restart_sums()
            self._source = k.truth_ee_pose
        elif self._source is None and taken.get(k.ee_pose):
            self._source = k.ee_pose
        t_ref, x_ref = self._positions(taken.get(k.reference_pose, []), k.reference_pose)
        t_pose, x_pose = self._positions(taken.get(self._source or "", []), self._source or "")
        message = self._tracking.add(t_ref, x_ref, t_pose, x_pose, self._source or "")
        if message is not None:
            self._latest = message
        if self._latest is not None and now_ns >= self._next_ns:
            self.channel.log(self._latest, log_time=time.time_ns())
            self._latest, self._next_ns = None, now_ns + self.period_ns

    def _positions(self, payloads: list[bytes], key: str) -> tuple[Any, Any]:
        """Stamps and positions of pose payloads, read at once when all have the contract's shape."""
        if not payloads:
            return np.zeros(0, dtype=np.int64), np.zeros((0, 3))
        decoded = self._layout.decode_many(payloads)
        if decoded is not None:
            return decoded[0], decoded[1][:, :3]
        read = []
        for payload in payloads:
            try:
                stamp, position, _ = read_pose(payload, key, self._layout)
            except (DecodeError, MessageError):
                continue  # refused and reported by the services that act on it
            read.append((stamp, position))
        return np.array([r[0] for r in read], dtype=np.int64), np.array([r[1] for r in read]).reshape(-1, 3)


class Limits:
    """An arm's joints against their limits, while a client listens: the newest joint state at most
    `rate_hz` times a second, each position as a fraction of its range (-1 at the lower limit, +1 at the
    upper), the limits from the arm's robot_description when it answers, else the project's iiwa 14."""

    def __init__(self, channel: foxglove.Channel, keys: Keys, rate_hz: float) -> None:
        self.channel, self.keys = channel, keys
        self.period_ns = round(1e9 / rate_hz) if rate_hz else 0
        self._next_ns = 0
        self._ctx: Context | None = None
        self._newest: Newest | None = None
        self._sent: bytes | None = None
        self._arm = ArmSpec.from_urdf(read_urdf())
        self._codec = codec(MsgType.JOINT_STATE)

    @property
    def is_open(self) -> bool:
        return self._ctx is not None

    def open(self, ctx: Context) -> None:
        self._ctx = ctx
        ctx.query(self.keys.robot_description, self._described, QUERY_TIMEOUT_S)
        self._newest = ctx.newest(self.keys.joints)

    def _described(self, payload: bytes | None) -> None:
        if payload is None:
            return
        try:
            self._arm = ArmSpec.from_urdf(codec(MsgType.STRING).decode(payload).data)
        except HilError:
            pass  # the project's iiwa 14 stands in

    def close(self) -> None:
        if self._ctx is not None:
            self._ctx.drop(self._newest)
        self._ctx, self._newest, self._sent = None, None, None

    def pump(self, now_ns: int) -> None:
        if self._newest is None or now_ns < self._next_ns:
            return
        payload = self._newest.poll()
        if payload is None or payload is self._sent:
            return
        self._sent = payload
        self._next_ns = now_ns + self.period_ns
        try:
            msg = self._codec.decode(payload)
            q = joint_positions(msg, self._arm.joint_names)
        except (DecodeError, MessageError):
            return
        arm = self._arm
        fraction = 2 * (q - arm.lower) / (arm.upper - arm.lower) - 1
        self.channel.log(
            {
                "stamp_ns": stamp_ns(msg),
                "names": list(arm.joint_names),
                "position_rad": q.tolist(),
                "lower_rad": arm.lower.tolist(),
                "upper_rad": arm.upper.tolist(),
                "fraction": fraction.tolist(),
            },
            log_time=time.time_ns(),
        )


Feed = Thinned | Derived | Limits


@dataclass
class Arm:
    keys: Keys
    feeds: list[Feed]


def prepare(config: ViewConfig, bus: BusConfig) -> list[Node]:
    if config.layout_out is not None:
        from services.view.layout import layout_json

        try:
            Path(config.layout_out).write_text(layout_json(bus.keys()))
        except OSError as exc:
            raise ConfigError("layout_out", f"cannot write {config.layout_out}: {exc.strerror}") from None
    return [ViewNode(config, bus.keys(), bus.wire != "hil")]


class ViewNode:
    """The view: Foxglove's server behind the front, every arm the bus shows (by its services' tokens; on
    the rmw_zenoh wire, the arm of `keys`), each channel open while a client listens to it."""

    name = NAME

    def __init__(self, config: ViewConfig, keys: Keys, ros: bool) -> None:
        self.config, self.keys, self.ros = config, keys, ros
        self.log = logging.getLogger(NAME)
        self.arms: dict[str, Arm] = {}
        self._seen: set[str] = set()
        """The namespaces of the services on the bus."""
        self._ctx: Context | None = None
        self._next_look = 0
        self._front: Front | None = None
        self._server: Any = None
        self.follows: str | None = None
        """A node whose end ends the view too (a replay's, with `hil replay --view`)."""

    def start(self, ctx: Context) -> None:
        config = self.config
        self._ctx = ctx
        self._context = foxglove.Context()
        try:
            front = Front(config.host, config.port)
        except OSError as exc:
            raise ConfigError("port", f"cannot listen on {config.host}:{config.port}: {exc.strerror}") from None
        try:  # the SDK's server, on loopback behind the front (services.view.front)
            server = foxglove.start_server(
                name="baornn-hil", host="127.0.0.1", port=0, context=self._context, message_backlog_size=config.backlog
            )
        except RuntimeError as exc:
            front.stop()
            raise ConfigError("port", f"cannot start Foxglove's server: {exc}") from None
        front.start(server.port)
        self._front, self._server = front, server
        if self.ros:  # on ROS 2's wire, the arm of the names given
            self._seen.add(self.keys.ns)
        else:  # every arm, by its services' tokens
            ctx.liveliness("**/alive/*", self._on_alive)
        url = f"ws://{config.host}:{front.port}"
        self.log.info("Foxglove: open a connection to %s (%s%s)", url, APP_URL, quote(url, safe=""))
        ctx.at(ctx.now_ns(), self._look)

    def _on_alive(self, key: str) -> None:
        if "/alive/" in key:
            self._seen.add(key.rsplit("/alive/", 1)[0])

    def _look(self) -> None:
        """New arms, and channels a client has come to or left; then take what is due every PUMP_S while a
        client listens to something, else look again in LOOK_S."""
        assert self._ctx is not None
        ctx, now = self._ctx, self._ctx.now_ns()
        if now >= self._next_look:
            self._next_look = now + round(LOOK_S * 1e9)
            for ns in sorted(self._seen - set(self.arms)):
                keys = self.keys if self.ros else Keys(ns)
                self.arms[ns] = Arm(keys, _feeds(keys, self.config, self._context, self.ros))
                self.log.info("showing the arm on %s", ns)
            for arm in self.arms.values():
                for feed in arm.feeds:
                    listened = feed.channel.has_sinks()
                    if listened and not feed.is_open:
                        feed.open(ctx)
                    elif feed.is_open and not listened:
                        feed.close()
        pumping = False
        for arm in self.arms.values():
            for feed in arm.feeds:
                if feed.is_open:
                    feed.pump(now)
                    pumping = True
        ctx.at(now + round((PUMP_S if pumping else LOOK_S) * 1e9), self._look)

    def close(self) -> int:
        for arm in self.arms.values():
            for feed in arm.feeds:
                feed.close()
        if self._front is not None:
            self._front.stop()
        if self._server is not None:
            self._server.stop()
        return 0


def _feeds(keys: Keys, config: ViewConfig, context: foxglove.Context, ros: bool) -> list[Feed]:
    roles: list[str] = [t.role for t in TOPICS] + (list(EXTRA_TOPICS) if ros else [])
    feeds: list[Feed] = []
    for role in roles:
        key = keys.of(role)
        spec = channel_spec(keys, key)
        assert spec.typename is not None
        schema = foxglove.Schema(name=spec.typename, encoding=SCHEMA_ENCODING, data=spec.schema)
        channel = foxglove.Channel(spec.topic, schema=schema, message_encoding=MESSAGE_ENCODING, context=context)
        feeds.append(Thinned(channel, key, config.rate_hz(role)))
    channel = foxglove.Channel(view_topic(keys, "tracking"), schema=TRACKING_SCHEMA, context=context)
    feeds.append(Derived(channel, keys, config.rate_hz("tracking")))
    channel = foxglove.Channel(view_topic(keys, "joint_limits"), schema=LIMITS_SCHEMA, context=context)
    feeds.append(Limits(channel, keys, config.rate_hz("joint_limits")))
    return feeds


def _hold(held: deque[bytes], sample: Delivery) -> None:
    held.append(sample.payload)


def view_topic(keys: Keys, name: str) -> str:
    """A derived channel of an arm: beside its keys (`/hil/iiwa14/view/tracking`), or on the rmw_zenoh
    wire under the nodes' namespace (`/view/tracking`)."""
    if keys.ros is not None:
        return keys.ros.resolve(f"view/{name}")
    return f"/{keys.ns}/view/{name}"
