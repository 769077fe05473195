"""Bus faults on purpose: samples dropped, duplicated, reordered, delayed, and lost in bursts.

`Injector` is the pure model (a seeded random stream in, a schedule out), so what it does to a stream
is tested without Zenoh; `Deliverer` hands its schedule on at its times, by the executor's timers. The
emulator applies one to the state it publishes and one to the commands it receives, the relay one to
each direction it forwards, as `tc netem` would on a real link.
"""

from __future__ import annotations

import argparse
import heapq
import math
import zlib
from collections.abc import Callable
from dataclasses import dataclass, fields
from typing import TYPE_CHECKING, Generic, TypeVar

import numpy as np

from hil.errors import ConfigError

if TYPE_CHECKING:
    from hil.executor import Context, Publisher, Sample

__all__ = ["Deliverer", "Injection", "InjectionStats", "Injector", "add_arguments", "from_args", "inject"]

T = TypeVar("T")


@dataclass(frozen=True)
class Injection:
    """What happens to each sample, with probabilities per sample. Written `drop=0.05,delay=0.1,...`."""

    drop: float = 0.0
    """Lost on its own."""
    burst: float = 0.0
    """Starts a burst: this sample and the `burst_length - 1` after it are lost."""
    burst_length: int = 10
    duplicate: float = 0.0
    """Delivered twice."""
    reorder: float = 0.0
    """Held back and delivered after the next sample (or after `delay_max_s`, if none comes)."""
    delay: float = 0.0
    """Delayed by a time uniform in [0, `delay_max_s`]; later samples may overtake it."""
    delay_max_s: float = 0.005
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("drop", "burst", "duplicate", "reorder", "delay"):
            value = getattr(self, name)
            if not (math.isfinite(value) and 0.0 <= value <= 1.0):
                raise ConfigError(f"inject.{name}", f"must be a probability within [0, 1], got {value}")
        if not 1 <= self.burst_length <= 100_000:
            raise ConfigError("inject.burst_length", f"must be within [1, 100000], got {self.burst_length}")
        if not (math.isfinite(self.delay_max_s) and 0.0 <= self.delay_max_s <= 10.0):
            raise ConfigError("inject.delay_max_s", f"must be within [0, 10] s, got {self.delay_max_s}")

    @property
    def active(self) -> bool:
        return any((self.drop, self.burst, self.duplicate, self.reorder, self.delay))

    @classmethod
    def parse(cls, text: str, option: str = "inject") -> Injection:
        """From `name=value,...`; every name a field of this class."""
        types = {f.name: f.type for f in fields(cls)}
        values: dict[str, float | int] = {}
        for item in filter(None, (part.strip() for part in text.split(","))):
            name, sep, raw = item.partition("=")
            name = name.strip()
            if not sep or name not in types:
                known = ", ".join(types)
                raise ConfigError(option, f"expected NAME=VALUE with NAME one of {known}, got {item!r}")
            try:
                values[name] = int(raw) if types[name] in ("int", int) else float(raw)
            except ValueError:
                raise ConfigError(f"{option}.{name}", f"not a number: {raw!r}") from None
        try:
            return cls(**values)  # type: ignore[arg-type]
        except ConfigError as exc:
            raise ConfigError(exc.field.replace("inject", option, 1), exc.problem) from None

    def describe(self) -> str:
        values = [(f.name, getattr(self, f.name), f.default) for f in fields(self)]
        changed = [(name, value) for name, value, default in values if value != default]
        return ",".join(f"{name}={value:g}" for name, value in changed) or "none"


@dataclass
class InjectionStats:
    """What an injector did, counted per sample that came in."""

    received: int = 0
    dropped: int = 0
    burst_dropped: int = 0
    duplicated: int = 0
    reordered: int = 0
    delayed: int = 0
    delivered: int = 0
    """Samples let out so far (the others that came in are lost, or still held back)."""


class Injector(Generic[T]):
    """Decides the fate of each sample pushed in and holds the ones due later; pops them when due.

    Not thread-safe: a `Deliverer` uses it on its executor's thread.
    """

    def __init__(self, spec: Injection, stream: int = 0) -> None:
        self.spec = spec
        self.stats = InjectionStats()
        self._rng = np.random.default_rng([spec.seed, stream])  # one stream per key, from one seed
        self._due: list[tuple[int, int, T]] = []  # heap of (due, order, item)
        self._order = 0
        self._held: tuple[int, T] | None = None  # a reordered sample: (deadline, item)
        self._burst_left = 0
        self._delay_max_ns = round(spec.delay_max_s * 1e9)

    def _schedule(self, due_ns: int, item: T) -> None:
        heapq.heappush(self._due, (due_ns, self._order, item))
        self._order += 1

    def push(self, t_ns: int, item: T) -> None:
        """A sample offered at t_ns."""
        s, u = self.spec, self._rng.random(5)
        self.stats.received += 1
        if self._burst_left:
            self._burst_left -= 1
            self.stats.burst_dropped += 1
            return
        if u[0] < s.burst:
            self._burst_left = s.burst_length - 1
            self.stats.burst_dropped += 1
            return
        if u[1] < s.drop:
            self.stats.dropped += 1
            return
        due = t_ns
        if u[2] < s.delay:
            due += round(self._rng.random() * self._delay_max_ns)
            self.stats.delayed += 1
        copies = 2 if u[3] < s.duplicate else 1
        self.stats.duplicated += copies - 1
        held, self._held = self._held, None
        if u[4] < s.reorder and held is None:
            self._held = (t_ns + self._delay_max_ns, item)
            self.stats.reordered += 1
            copies -= 1
        for _ in range(copies):
            self._schedule(due, item)
        if held is not None:  # after this sample
            self._schedule(due, held[1])

    def pop_due(self, now_ns: int) -> list[T]:
        """Samples whose time has come, in the order they are to be delivered."""
        if self._held is not None and self._held[0] <= now_ns:
            self._schedule(self._held[0], self._held[1])
            self._held = None
        out: list[T] = []
        while self._due and self._due[0][0] <= now_ns:
            out.append(heapq.heappop(self._due)[2])
        self.stats.delivered += len(out)
        return out

    def next_due_ns(self) -> int | None:
        times = [self._due[0][0]] if self._due else []
        if self._held is not None:
            times.append(self._held[0])
        return min(times) if times else None


class Deliverer(Generic[T]):
    """Hands on what an injector lets through: at once if it is due now, else at its time, by a timer of
    the node's executor (`hil.executor.Context.at`), on the executor's thread like everything else."""

    def __init__(self, spec: Injection, sink: Callable[[T], None], ctx: Context, stream: int = 0) -> None:
        self.injector: Injector[T] = Injector(spec, stream)
        self._sink, self._ctx = sink, ctx
        self._timer = -1
        """When the timer set for the next item held is due (-1: none set)."""
        self._closed = False

    def push(self, item: T) -> None:
        self.injector.push(self._ctx.now_ns(), item)
        self._release()

    def _release(self) -> None:
        if self._closed:
            return
        now = self._ctx.now_ns()
        for item in self.injector.pop_due(now):
            self._sink(item)
        due = self.injector.next_due_ns()
        if due is not None and due != self._timer:
            self._timer = due
            self._ctx.at(due, self._on_timer)

    def _on_timer(self) -> None:
        self._timer = -1
        self._release()

    def close(self) -> None:
        """What is still held is lost, as on a link that goes down."""
        self._closed = True


def inject(publisher: Publisher, spec: Injection, ctx: Context) -> Deliverer[Sample]:
    """Bus faults on `publisher`'s samples, numbered before them (a duplicate carries its original's number)."""
    executor_publish = ctx.release
    deliverer: Deliverer[Sample] = Deliverer(
        spec, lambda s: executor_publish(*s), ctx, zlib.crc32(publisher.key.encode())
    )
    publisher.route = deliverer.push
    return deliverer


SPEC_HELP = "NAME=VALUE,... with NAME one of drop, burst, burst_length, duplicate, reorder, delay, delay_max_s, seed"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    group = parser.add_argument_group("bus faults (for tests of what is downstream; off by default)")
    group.add_argument("--inject-state", default="", metavar="SPEC", help=f"on the state published: {SPEC_HELP}")
    group.add_argument("--inject-commands", default="", metavar="SPEC", help="on the commands received, the same")


def from_args(args: argparse.Namespace) -> tuple[Injection, Injection]:
    """(state, commands) injections of `add_arguments`' flags."""
    return (
        Injection.parse(args.inject_state, "inject_state"),
        Injection.parse(args.inject_commands, "inject_commands"),
    )
