"""The relay process: serves an arm's contract under another key map, in front of the arm that serves it.

With `--keys ros2` in front of the emulator it is what a ROS 2 arm and pose sensor look like through
zenoh-bridge-ros2dds: the same CDR payloads on ROS 2 topic keys, and no acknowledgements, since a
bridge carries no Zenoh attachment. It is an independent endpoint for `hil conformance` and for
`hil up --arm external`. With `--upstream-ns`, `--forward-acks` and `--inject-state/--inject-commands`
it is a faulty link between an arm in one namespace and its controller in another.
"""

from __future__ import annotations

import argparse
import logging
import threading
import zlib
from collections.abc import Callable
from dataclasses import dataclass, field

import zenoh

from hil import injection
from hil.bus import Attachment, BusConfig
from hil.container import Component
from hil.errors import ConfigError
from hil.injection import Deliverer, Injection
from hil.keys import KEY_MAPS, Keys, Role
from hil.runtime import Alive, payload_of

__all__ = ["RelayConfig", "add_arguments", "config_from_args", "prepare"]

NAME = "relay"
DOWNSTREAM: tuple[str, ...] = (Role.JOINTS, Role.EE_POSE, Role.TF, Role.FAULTS, Role.DESCRIPTION)
"""Roles the arm publishes, forwarded from the upstream keys to the served ones."""
FAULTY_STATE: tuple[str, ...] = (Role.JOINTS, Role.EE_POSE, Role.TF)
"""Roles `inject_state` applies to."""


@dataclass(frozen=True)
class RelayConfig:
    upstream_keys: str = "hil"
    """Key map of the arm behind the relay."""
    forward_acks: bool = False
    """Keep every sample's sequence-number attachment, both ways; a ROS 2 bridge cannot."""
    upstream_ns: str | None = None
    """Namespace of the arm behind the relay; None for the relay's own."""
    inject_state: Injection = field(default_factory=Injection)
    """Bus faults on the joint states, poses and transforms forwarded."""
    inject_commands: Injection = field(default_factory=Injection)
    """Bus faults on the commands forwarded."""

    def __post_init__(self) -> None:
        Keys.mapped("x", self.upstream_keys)
        if self.upstream_ns is not None:
            BusConfig(ns=self.upstream_ns, key_map=self.upstream_keys)  # validates the namespace


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--upstream-keys",
        default="hil",
        metavar="MAP",
        help=f"key map of the arm behind the relay: {', '.join(KEY_MAPS)} or a TOML file (default %(default)s)",
    )
    parser.add_argument("--upstream-ns", metavar="NS", help="namespace of the arm behind the relay (default: --ns)")
    parser.add_argument("--forward-acks", action="store_true", help="keep the samples' sequence-number attachments")
    injection.add_arguments(parser)


def config_from_args(args: argparse.Namespace) -> RelayConfig:
    state, commands = injection.from_args(args)
    return RelayConfig(
        upstream_keys=args.upstream_keys,
        forward_acks=args.forward_acks,
        upstream_ns=args.upstream_ns,
        inject_state=state,
        inject_commands=commands,
    )


def prepare(config: RelayConfig, bus: BusConfig) -> Component:
    log = logging.getLogger(NAME)
    served, upstream = bus.keys(), Keys.mapped(config.upstream_ns or bus.ns, config.upstream_keys)
    routes = [(upstream.of(r), served.of(r)) for r in DOWNSTREAM if upstream.of(r) != served.of(r)]
    if served.command != upstream.command:
        routes.append((served.command, upstream.command))
    if not routes:
        raise ConfigError("keys", "the served and upstream key maps are the same: nothing to relay")
    description: list[bytes] = []
    block = zenoh.CongestionControl.BLOCK
    faulty = {served.command: config.inject_commands}
    faulty.update({served.of(r): config.inject_state for r in FAULTY_STATE})
    for what, spec in (("state", config.inject_state), ("commands", config.inject_commands)):
        if spec.active:
            log.warning("injecting bus faults on the %s: %s", what, spec.describe())

    def run(session: zenoh.Session, stop: threading.Event) -> int:
        subscribers, deliverers = [], []
        for source, target in routes:
            publisher = session.declare_publisher(target, congestion_control=block)
            is_command = source == served.command
            counter = [0]

            def put(sample: tuple[bytes, bytes | None], pub: zenoh.Publisher = publisher) -> None:
                pub.put(sample[0], attachment=sample[1])

            spec = faulty.get(source, faulty.get(target, Injection()))
            deliverer = Deliverer(spec, put, stream=zlib.crc32(target.encode())) if spec.active else None
            deliverers.append(deliverer)

            # Forwarding inside the callback, as zenoh-python's z_pong does: one put, no waiting in Python.
            def forward(
                sample: zenoh.Sample,
                send: Callable[[tuple[bytes, bytes | None]], None] = deliverer.push if deliverer else put,
                command: bool = is_command,
                n: list[int] = counter,
                key: str = target,
            ) -> None:
                payload, attachment = payload_of(sample)
                if command and not config.forward_acks:  # the arm behind acknowledges the relay's numbers
                    attachment = Attachment(n[0], n[0]).to_bytes()
                    n[0] += 1
                elif key == served.robot_description:
                    description[:] = [payload]
                send((payload, attachment if command or config.forward_acks else None))

            subscribers.append(session.declare_subscriber(source, forward))

        def on_description_query(query: zenoh.Query) -> None:
            if description:
                query.reply(served.robot_description, description[0])

        _queryable = session.declare_queryable(served.robot_description, on_description_query)
        _alive = Alive(session, bus, served.alive(NAME))
        for source, target in routes:
            log.info("relaying %s -> %s", source, target)
        stop.wait()
        for (_, target), deliverer in zip(routes, deliverers, strict=True):
            if deliverer is not None:
                deliverer.close()
                log.info("bus faults on %s: %s", target, deliverer.injector.stats)
        return 0

    return run
