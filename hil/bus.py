"""The one place that builds Zenoh configurations and sessions, and the attachment every sample carries."""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import math
import os
import re
import struct
import threading
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Final

import zenoh

from hil.errors import BusError, ConfigError
from hil.keys import DEFAULT_NS, KEY_MAPS, Keys
from hil.rmw import WIRES, RmwAttachment, RosNames, close_graph, open_graph, read_remap
from hil.security import access_control, default_identity, tls_files

__all__ = [
    "DEFAULT_ROUTER",
    "SIM_DELAY_S",
    "Attachment",
    "BusConfig",
    "add_bus_arguments",
    "add_ros_arguments",
    "bus_config_from_args",
    "close_session",
    "open_session",
    "ros_from_args",
    "sim_delay_from_args",
    "zenoh_config",
]

DEFAULT_ROUTER: Final = "tcp/127.0.0.1:7447"
RMW_ZENOHD_LISTEN: Final = "tcp/[::]:7447"
"""Where ROS 2's router (`ros2 run rmw_zenoh_cpp rmw_zenohd`) listens, and ROS 2 nodes look for one
(tcp/localhost:7447): `hil router --wire rmw_zenoh` stands in for it."""
MODES: Final = ("peer", "client", "router")
CLOCKS: Final = ("real", "sim")
SIM_DELAY_S: Final = 1e-3
"""Virtual time a sample takes between the controller and the arm, by default: one cycle of KUKA FRI's
fastest interface, and about what a hop through the Python services takes on the wall clock."""
CONNECT_RETRY: Final = "{period_init_ms: 250, period_max_ms: 500, period_increase_factor: 2}"
"""How often a session tries its connect endpoints again once it has lost them: at most every 0.5 s, so a
restarted router has its sessions back within about half a second (Zenoh's default backs off to 4 s: a
recorder rejoined 3.4 s after a router's restart, and missed the first seconds of the services
restarted meanwhile)."""
SIM_WAIT_BEFORE_CLOSE_US: Final = 600_000_000
"""In virtual time, how long a publisher waits for a subscriber too slow to take its samples before Zenoh
closes the link between them (its default, 5 s, loses the samples queued: seen here as a recorder on a
busy machine missing a few hundred of a replay's burst, and waiting for them to the end)."""
_RUST_LOCATION = re.compile(r"\s+at /\S+\.rs:\d+\.?")
_NS = re.compile(r"[A-Za-z0-9_\-]+(/[A-Za-z0-9_\-]+)*")


@dataclass(frozen=True)
class BusConfig:
    """How a process joins the bus: its Zenoh mode, endpoints and the arm's namespace."""

    mode: str = "peer"
    connect: tuple[str, ...] = (DEFAULT_ROUTER,)
    listen: tuple[str, ...] = field(default=())
    ns: str = DEFAULT_NS
    connect_timeout_s: float = 5.0
    key_map: str = "hil"
    """Where each role's key lives: `hil`, `ros2`, or a TOML file (see `hil.keys`)."""
    tls: str | None = None
    """Directory of the deployment's certificates (`hil certs`) for mutual TLS; None for plain links."""
    identity: str = ""
    """With `tls`: the certificate presented, whose Common Name the router's access control knows."""
    clock: str = "real"
    """`real` (the wall clock) or `sim` (virtual time owned by `hil clock`, see `hil.lockstep`)."""
    sim_delay_s: float = SIM_DELAY_S
    """With the `sim` clock: the virtual time a sample takes from one end of the control loop to the
    other (controller to arm, arm to controller), s. The wall clock has the real one."""
    health_file: str | None = None
    """A file the process rewrites every second while it is on the bus (`hil.runtime.declare_alive`):
    a container's healthcheck looks at its age."""
    wire: str = "hil"
    """`hil` (the project's keys and attachment) or `rmw_zenoh` (ROS 2's, see `hil.rmw`)."""
    ros_domain: int = 0
    ros_namespace: str = "/"
    ros_remap: tuple[tuple[str, str], ...] = field(default=())
    """On the rmw_zenoh wire: the ROS 2 domain, the nodes' namespace and the topic remaps."""

    def __post_init__(self) -> None:
        if self.clock not in CLOCKS:
            raise ConfigError("clock", f"must be one of {', '.join(CLOCKS)}, got {self.clock!r}")
        if not (math.isfinite(self.sim_delay_s) and 0.0 <= self.sim_delay_s <= 0.1):
            raise ConfigError("sim_delay", f"must be within [0, 0.1] s, got {self.sim_delay_s}")
        if self.mode not in MODES:
            raise ConfigError("mode", f"must be one of {', '.join(MODES)}, got {self.mode!r}")
        if not _NS.fullmatch(self.ns):
            raise ConfigError("ns", f"must be slash-separated names without wildcards, got {self.ns!r}")
        if self.mode == "router" and not self.listen:
            raise ConfigError("listen", "a router needs at least one listen endpoint")
        if not self.connect_timeout_s > 0:
            raise ConfigError("connect_timeout", "must be positive")
        if self.wire not in WIRES:
            raise ConfigError("wire", f"must be one of {', '.join(WIRES)}, got {self.wire!r}")
        if self.wire == "rmw_zenoh" and self.key_map != "hil":
            raise ConfigError("keys", "is the hil wire's key map: on the rmw_zenoh wire rename topics with --ros-remap")
        if self.wire == "rmw_zenoh" and self.tls is not None:
            raise ConfigError("tls", "access control grants the hil wire's keys: --tls is not yet for --wire rmw_zenoh")
        if self.wire == "hil" and (self.ros_namespace != "/" or self.ros_remap):
            raise ConfigError("wire", "--ros-namespace and --ros-remap need --wire rmw_zenoh")
        self.keys()  # refuse a bad key map before joining the bus
        if self.health_file is not None and not os.path.isdir(os.path.dirname(os.path.abspath(self.health_file))):
            raise ConfigError("health_file", f"{self.health_file}: its folder does not exist")
        if self.tls is not None:
            if self.mode == "peer":
                raise ConfigError(
                    "mode", "with --tls a session must be a client of the router (--mode client): peers would "
                    "exchange samples over direct links, around the router's access control"
                )  # fmt: skip
            plain = [e for e in (*self.connect, *self.listen) if not e.startswith(("tls/", "quic/"))]
            if plain:
                raise ConfigError("endpoint", f"with --tls every endpoint must be tls/ or quic/, got {plain[0]!r}")
            tls_files(self.tls, self.identity)

    def keys(self) -> Keys:
        if self.wire == "rmw_zenoh":
            return Keys(self.ns, tuple(sorted(self.ros_names().keys_by_role().items())), ros=self.ros_names())
        return Keys.mapped(self.ns, self.key_map)

    def ros_names(self) -> RosNames:
        return RosNames(self.ros_domain, self.ros_namespace, self.ros_remap)


def zenoh_config(bus: BusConfig) -> zenoh.Config:
    """Zenoh configuration: multicast scouting off, explicit endpoints, fail fast if none is reachable.

    Peers connect to the router to discover each other, then talk over direct links (gossip), which
    halves the round trip compared with routing every sample through the router. In virtual time a peer
    that reaches the bus through a router is that router's client instead: the router brokers between
    two peers until it learns of their direct link, and samples in flight when the route changes can be
    lost, which would stall time (a participant waits for every sample counted to it).
    """
    conf = zenoh.Config()
    mode = bus.mode
    if bus.clock == "sim" and mode == "peer" and bus.connect and not bus.listen:
        mode = "client"
    try:
        conf.insert_json5("mode", json.dumps(mode))
        conf.insert_json5("scouting/multicast/enabled", "false")
        conf.insert_json5("connect/endpoints", json.dumps(list(bus.connect)))
        listen = list(bus.listen) or (["tcp/127.0.0.1:0"] if mode == "peer" else [])
        conf.insert_json5("listen/endpoints", json.dumps(listen))
        if bus.wire == "rmw_zenoh":  # as rmw_zenoh configures every session, rmw_zenohd's included
            conf.insert_json5("timestamping/enabled", "true")
        if bus.clock == "sim":  # time waits for everyone: a slow subscriber is waited for, never cut off
            conf.insert_json5(
                "transport/link/tx/queue/congestion_control/block/wait_before_close", str(SIM_WAIT_BEFORE_CLOSE_US)
            )
        if bus.connect:
            conf.insert_json5("connect/retry", CONNECT_RETRY)
        if bus.connect and bus.mode != "router":
            conf.insert_json5("connect/exit_on_failure", "true")
            conf.insert_json5("connect/timeout_ms", str(int(bus.connect_timeout_s * 1000)))
        if bus.tls is not None:
            files = tls_files(bus.tls, bus.identity)
            conf.insert_json5("transport/link/tls/root_ca_certificate", json.dumps(str(files.ca)))
            conf.insert_json5("transport/link/tls/enable_mtls", "true")  # a client sends its certificate only so
            for side in ("connect", "listen"):
                conf.insert_json5(f"transport/link/tls/{side}_certificate", json.dumps(str(files.certificate)))
                conf.insert_json5(f"transport/link/tls/{side}_private_key", json.dumps(str(files.key)))
            if bus.mode == "router":
                conf.insert_json5("access_control", json.dumps(access_control(bus.keys())))
    except zenoh.ZError as exc:
        raise ConfigError("endpoint", _clean(exc)) from None
    return conf


@contextlib.contextmanager
def open_session(bus: BusConfig) -> Iterator[zenoh.Session]:
    """A Zenoh session for `with`: BusError if no endpoint answers; closed on exit, within a time limit."""
    try:
        session = zenoh.open(zenoh_config(bus))
    except zenoh.ZError as exc:
        raise BusError(f"cannot join the bus: {_clean(exc)}") from None
    if bus.wire == "rmw_zenoh":
        open_graph(session, bus.ros_names())
    try:
        yield session
    finally:
        close_graph(session)
        close_session(session)


CLOSE_TIMEOUT_S: Final = 0.8
"""So that a process still exits within a second of SIGTERM when Zenoh's close hangs."""


def close_session(session: zenoh.Session, timeout_s: float = CLOSE_TIMEOUT_S) -> bool:
    """Close `session` from a helper thread and give up after `timeout_s`.

    Closing can block for seconds (seen here about once in 40 runs, on the recorder and the router at
    the end of a run; see also eclipse-zenoh/zenoh#2675); a service that has finished its work must
    still exit promptly (`hil.commands.cli.main` ends the process with os._exit). False if it did not
    close in time.
    """
    closed = threading.Event()

    def close() -> None:
        try:
            session.close()  # type: ignore[no-untyped-call]
        except zenoh.ZError:
            pass
        finally:
            closed.set()

    threading.Thread(target=close, name="zenoh-close", daemon=True).start()
    if closed.wait(timeout_s):
        return True
    logging.getLogger("hil.bus").warning("Zenoh session did not close within %.0f s; exiting without it", timeout_s)
    return False


def _clean(exc: Exception) -> str:
    """Zenoh's message without the Rust source location it appends."""
    text = str(exc)
    if "Endpoints must be" in text:
        return text.split(" at /")[0].split('msg: "')[-1]
    return _RUST_LOCATION.sub("", text).strip()


def add_bus_arguments(parser: argparse.ArgumentParser, mode: str = "peer") -> None:
    group = parser.add_argument_group("bus")
    group.add_argument("--ns", default=DEFAULT_NS, help="namespace of the arm's keys (default %(default)s)")
    group.add_argument(
        "--keys",
        default="hil",
        metavar="MAP",
        help=f"key map: {', '.join(KEY_MAPS)} or a TOML file with a [keys] table (default %(default)s)",
    )
    group.add_argument("--mode", choices=MODES, default=mode, help="Zenoh mode (default %(default)s)")
    group.add_argument(
        "--connect",
        action="append",
        metavar="ENDPOINT",
        help=f"Zenoh endpoint to connect to, repeatable (default {DEFAULT_ROUTER}; none for a router)",
    )
    group.add_argument("--listen", action="append", metavar="ENDPOINT", help="Zenoh endpoint to listen on, repeatable")
    group.add_argument(
        "--clock",
        choices=CLOCKS,
        default="real",
        help="the wall clock, or virtual time granted by `hil clock` on this namespace (default %(default)s)",
    )
    group.add_argument(
        "--sim-delay",
        type=float,
        metavar="S",
        help="with --clock sim: virtual time a sample takes between the controller and the arm, s "
        f"(default {SIM_DELAY_S:g})",
    )
    group.add_argument(
        "--tls",
        metavar="DIR",
        help="mutual TLS with the certificates in DIR (`hil certs`); a router also enforces access control",
    )
    group.add_argument(
        "--identity",
        metavar="NAME",
        help="with --tls: the certificate to present (default: the service's name, e.g. controller)",
    )
    group.add_argument(
        "--health-file",
        metavar="PATH",
        help="rewrite PATH every second once this process is on the bus (for a container's healthcheck)",
    )
    add_ros_arguments(group)
    group.add_argument(
        "--connect-timeout",
        type=float,
        default=5.0,
        metavar="S",
        help="give up if no connect endpoint answers within this time, s (default %(default)s)",
    )


def add_ros_arguments(group: argparse._ActionsContainer) -> None:
    """--wire and the ROS 2 names of the rmw_zenoh wire: every service command and `hil up` take them."""
    group.add_argument(
        "--wire",
        choices=WIRES,
        default="hil",
        help="the project's keys and attachment, or ROS 2's own (rmw_zenoh: ROS 2 nodes join the run) "
        "(default %(default)s)",
    )
    group.add_argument(
        "--ros-domain",
        type=int,
        default=_env_domain(),
        metavar="N",
        help="with --wire rmw_zenoh: the ROS 2 domain (default ROS_DOMAIN_ID, or 0)",
    )
    group.add_argument(
        "--ros-namespace",
        default="/",
        metavar="NS",
        help="with --wire rmw_zenoh: the namespace of the nodes and their relative topics (default %(default)s)",
    )
    group.add_argument(
        "--ros-remap",
        metavar="FILE",
        help="with --wire rmw_zenoh: topic remaps, one from:=to per line",
    )


def ros_from_args(args: argparse.Namespace) -> dict[str, object]:
    """The BusConfig fields of the ROS 2 flags."""
    return {
        "wire": args.wire,
        "ros_domain": args.ros_domain,
        "ros_namespace": args.ros_namespace,
        "ros_remap": read_remap(args.ros_remap) if args.ros_remap else (),
    }


def _env_domain() -> int:
    """ROS_DOMAIN_ID, as ROS 2 reads it; 0 when unset or not a number (a bad value is then refused by
    --ros-domain's own check only if given)."""
    value = os.environ.get("ROS_DOMAIN_ID", "")
    return int(value) if value.isdigit() else 0


def sim_delay_from_args(args: argparse.Namespace) -> float:
    """`--sim-delay`, or its default; ConfigError if it is given without virtual time."""
    if args.sim_delay is None:
        return SIM_DELAY_S
    if args.clock != "sim":
        raise ConfigError("sim_delay", "is a delay in virtual time: give it with --clock sim")
    return float(args.sim_delay)


def bus_config_from_args(args: argparse.Namespace) -> BusConfig:
    connect = args.connect if args.connect is not None else ([] if args.mode == "router" else [DEFAULT_ROUTER])
    listen = args.listen or ([RMW_ZENOHD_LISTEN] if args.mode == "router" and args.wire == "rmw_zenoh" else [])
    return BusConfig(
        mode=args.mode,
        connect=tuple(connect),
        listen=tuple(listen),
        ns=args.ns,
        connect_timeout_s=args.connect_timeout,
        key_map=args.keys,
        tls=args.tls,
        identity=args.identity or default_identity(args.command),
        clock=args.clock,
        sim_delay_s=sim_delay_from_args(args),
        health_file=args.health_file,
        **ros_from_args(args),  # type: ignore[arg-type]
    )


_ATTACHMENT = struct.Struct("<qq")
_TIMED_ATTACHMENT = struct.Struct("<qqq")


@dataclass(frozen=True, slots=True)
class Attachment:
    """Sequence numbers carried as the Zenoh attachment of every sample.

    Two little-endian int64, the zenoh-ext serialization of an (int64, int64) tuple:
    `seq` counts the publisher's samples on its key; `command_seq` is, on a command, its own
    sequence number, and on a state sample the sequence of the last command the state reflects
    (-1 before the first). In virtual time a third int64, `time_ns`, is when the sample was
    published, for the recorder's log time.
    """

    seq: int
    command_seq: int = -1
    time_ns: int | None = None
    gid: bytes | None = None
    """On the rmw_zenoh wire: the publisher's gid (the attachment is rmw_zenoh's, `hil.rmw.RmwAttachment`:
    `seq` is its sequence number, `time_ns` its source timestamp, and no command is acknowledged)."""

    def to_bytes(self) -> bytes:
        return self.pack(self.seq, self.command_seq, self.time_ns)

    @staticmethod
    def pack(seq: int, command_seq: int = -1, time_ns: int | None = None) -> bytes:
        """`Attachment(seq, command_seq, time_ns).to_bytes()` without the object, for every sample put."""
        if time_ns is None:
            return _ATTACHMENT.pack(seq, command_seq)
        return _TIMED_ATTACHMENT.pack(seq, command_seq, time_ns)

    @staticmethod
    def time_of(data: bytes | None) -> int | None:
        """`from_bytes(data).time_ns` without the object, for every sample taken in."""
        if data is not None and len(data) == _TIMED_ATTACHMENT.size:
            return int(_TIMED_ATTACHMENT.unpack(data)[2])
        att = Attachment.from_bytes(data)
        return None if att is None else att.time_ns

    @classmethod
    def from_bytes(cls, data: bytes | None) -> Attachment | None:
        if data is None:
            return None
        if len(data) == _ATTACHMENT.size:
            return cls(*_ATTACHMENT.unpack(data))
        if len(data) == _TIMED_ATTACHMENT.size:
            return cls(*_TIMED_ATTACHMENT.unpack(data))
        rmw = RmwAttachment.from_bytes(data)
        if rmw is not None:
            return cls(rmw.sequence_number, -1, rmw.source_timestamp, rmw.source_gid)
        return None
