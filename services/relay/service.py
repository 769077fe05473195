"""The relay process: serves an arm's contract under another key map, in front of the arm that serves it.

With `--keys ros2` in front of the emulator it is what a ROS 2 arm and pose sensor look like through
zenoh-bridge-ros2dds: the same CDR payloads on ROS 2 topic keys, and no acknowledgements, since a
bridge carries no Zenoh attachment. It is an independent endpoint for `hil conformance` and for
`hil up --arm external`.
"""

from __future__ import annotations

import argparse
import threading
from dataclasses import dataclass

import zenoh

from hil.bus import Attachment, BusConfig, open_session
from hil.clock import Clock
from hil.errors import ConfigError
from hil.keys import KEY_MAPS, Keys, Role
from hil.runtime import setup_logging

__all__ = ["RelayConfig", "add_arguments", "config_from_args", "main"]

NAME = "relay"
DOWNSTREAM: tuple[str, ...] = (Role.JOINTS, Role.EE_POSE, Role.TF, Role.FAULTS, Role.DESCRIPTION)
"""Roles the arm publishes, forwarded from the upstream keys to the served ones."""


@dataclass(frozen=True)
class RelayConfig:
    upstream_keys: str = "hil"
    """Key map of the arm behind the relay."""
    forward_acks: bool = False
    """Keep the arm's sequence-number attachments; a ROS 2 bridge cannot."""

    def __post_init__(self) -> None:
        Keys.mapped("x", self.upstream_keys)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--upstream-keys",
        default="hil",
        metavar="MAP",
        help=f"key map of the arm behind the relay: {', '.join(KEY_MAPS)} or a TOML file (default %(default)s)",
    )
    parser.add_argument("--forward-acks", action="store_true", help="keep the arm's acknowledgement attachments")


def config_from_args(args: argparse.Namespace) -> RelayConfig:
    return RelayConfig(upstream_keys=args.upstream_keys, forward_acks=args.forward_acks)


def main(config: RelayConfig, bus: BusConfig, stop: threading.Event, clock: Clock | None = None) -> int:
    log = setup_logging(NAME)
    served, upstream = bus.keys(), Keys.mapped(bus.ns, config.upstream_keys)
    routes = [(upstream.of(r), served.of(r)) for r in DOWNSTREAM if upstream.of(r) != served.of(r)]
    if served.command != upstream.command:
        routes.append((served.command, upstream.command))
    if not routes:
        raise ConfigError("keys", "the served and upstream key maps are the same: nothing to relay")
    description: list[bytes] = []
    block = zenoh.CongestionControl.BLOCK

    with open_session(bus) as session:
        subscribers = []
        for source, target in routes:
            publisher = session.declare_publisher(target, congestion_control=block)
            is_command = source == served.command
            counter = [0]

            # Forwarding inside the callback, as zenoh-python's z_pong does: one put, no waiting in Python.
            def forward(
                sample: zenoh.Sample,
                pub: zenoh.Publisher = publisher,
                command: bool = is_command,
                n: list[int] = counter,
                key: str = target,
            ) -> None:
                payload = sample.payload.to_bytes()
                if command:  # the arm behind acknowledges by the relay's own sequence numbers
                    pub.put(payload, attachment=Attachment(n[0], n[0]).to_bytes())
                    n[0] += 1
                    return
                if key == served.robot_description:
                    description[:] = [payload]
                if config.forward_acks and sample.attachment is not None:
                    pub.put(payload, attachment=sample.attachment)
                else:
                    pub.put(payload)

            subscribers.append(session.declare_subscriber(source, forward))

        def on_description_query(query: zenoh.Query) -> None:
            if description:
                query.reply(served.robot_description, description[0])

        _queryable = session.declare_queryable(served.robot_description, on_description_query)
        _token = session.liveliness().declare_token(served.alive(NAME))
        for source, target in routes:
            log.info("relaying %s -> %s", source, target)
        stop.wait()
    return 0
