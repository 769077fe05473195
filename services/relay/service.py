"""The relay process: serves an arm's contract under another key map, in front of the arm that serves it.

With `--keys ros2` in front of the emulator it is what a ROS 2 arm and pose sensor look like through
zenoh-bridge-ros2dds: the same CDR payloads on ROS 2 topic keys, and no acknowledgements, since a
bridge carries no Zenoh attachment. It is an independent endpoint for `hil conformance` and for
`hil up --arm external`. With `--upstream-ns`, `--forward-acks` and `--inject-state/--inject-commands`
it is a faulty link between an arm in one namespace and its controller in another.
"""

from __future__ import annotations

import argparse
import functools
import logging
import zlib
from collections.abc import Callable
from dataclasses import dataclass, field

from hil import injection
from hil.bus import Attachment, BusConfig
from hil.errors import ConfigError
from hil.executor import Context, Delivery, Node, Publisher
from hil.injection import Deliverer, Injection
from hil.keys import KEY_MAPS, Keys, Role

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


def prepare(config: RelayConfig, bus: BusConfig) -> list[Node]:
    served, upstream = bus.keys(), Keys.mapped(config.upstream_ns or bus.ns, config.upstream_keys)
    routes = [(upstream.of(r), served.of(r)) for r in DOWNSTREAM if upstream.of(r) != served.of(r)]
    if served.command != upstream.command:
        routes.append((served.command, upstream.command))
    if not routes:
        raise ConfigError("keys", "the served and upstream key maps are the same: nothing to relay")
    faulty = {served.command: config.inject_commands}
    faulty.update({served.of(r): config.inject_state for r in FAULTY_STATE})
    specs = [faulty.get(source, faulty.get(target, Injection())) for source, target in routes]
    return [RelayNode(routes, specs, served, config)]


class RelayNode:
    """Each source key's samples on its target key, through bus faults if any: a command renumbered by
    the relay (the arm behind acknowledges the relay's numbers), the rest without their attachment, as
    a ROS 2 bridge carries none, unless `forward_acks`. The arm's description is answered from the last
    one relayed."""

    name = NAME

    def __init__(
        self, routes: list[tuple[str, str]], specs: list[Injection], served: Keys, config: RelayConfig
    ) -> None:
        self.routes, self.specs, self.served, self.config = routes, specs, served, config
        self.log = logging.getLogger(NAME)
        self._description: list[bytes] = []
        self._deliverers: list[tuple[str, Deliverer[tuple[bytes, bytes | None]]]] = []

    def start(self, ctx: Context) -> None:
        for what, spec in (("state", self.config.inject_state), ("commands", self.config.inject_commands)):
            if spec.active:
                self.log.warning("injecting bus faults on the %s: %s", what, spec.describe())
        for (source, target), spec in zip(self.routes, self.specs, strict=True):
            publisher = ctx.publisher(target)
            send: Callable[[tuple[bytes, bytes | None]], None] = functools.partial(_forward, publisher)
            if spec.active:
                deliverer = Deliverer(spec, send, ctx, zlib.crc32(target.encode()))
                self._deliverers.append((target, deliverer))
                send = deliverer.push
            ctx.subscribe(source, self._forwarder(source == self.served.command, target, send))
            self.log.info("relaying %s -> %s", source, target)
        ctx.queryable(self.served.robot_description, self._described)

    def _forwarder(
        self, command: bool, target: str, send: Callable[[tuple[bytes, bytes | None]], None]
    ) -> Callable[[Delivery], None]:
        counter = [0]
        forward_acks = self.config.forward_acks

        def forward(sample: Delivery) -> None:
            payload, attachment = sample.payload, sample.attachment
            if command and not forward_acks:  # the arm behind acknowledges the relay's numbers
                attachment = Attachment(counter[0], counter[0]).to_bytes()
                counter[0] += 1
            elif target == self.served.robot_description:
                self._description[:] = [payload]
            send((payload, attachment if command or forward_acks else None))

        return forward

    def _described(self) -> bytes | None:
        return self._description[0] if self._description else None

    def close(self) -> int:
        for target, deliverer in self._deliverers:
            deliverer.close()
            self.log.info("bus faults on %s: %s", target, deliverer.injector.stats)
        return 0


def _forward(publisher: Publisher, sample: tuple[bytes, bytes | None]) -> None:
    publisher.forward(*sample)
