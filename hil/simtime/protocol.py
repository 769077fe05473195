"""The rounds of virtual time on the bus: their keys, the grant and the report, and the owner's `Schedule`
(pure)."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from typing import Final

from hil.errors import HilError

__all__ = [
    "LOOKAHEAD_NS",
    "PAIR_WINDOW_NS",
    "SIM_EPOCH_NS",
    "Grant",
    "Ready",
    "Schedule",
    "grant_key",
    "participant_key",
    "ready_key",
    "turn_key",
]


SIM_EPOCH_NS: Final = 1_000_000_000 * 1_000_000_000
"""Virtual time's start, ns since the epoch (2001-09-09): the same in every run, far from zero."""


MAX_DELTA_ROUNDS: Final = 10_000
"""Rounds at one instant before the owner gives up: the participants keep reacting to each other."""


PAIR_WINDOW_NS: Final = 250_000_000
"""Virtual time the controller and the arm run per round of the owner, handing the turn to each other
within it. Shorter than `LOOKAHEAD_NS`, so every reference due in a round was published in a round
before it."""


LOOKAHEAD_NS: Final = 2 * PAIR_WINDOW_NS
"""How far ahead of the time granted a source of references (the trajectory, a replay) publishes them,
each stamped and timed as when it is due, so a controller taking the newest at any time of the next
round has it."""


def _sync(ns: str) -> str:
    return f"hil_sim/{ns}"  # outside the arm's namespace: not recorded, not replayed


def grant_key(ns: str) -> str:
    return f"{_sync(ns)}/grant"


def ready_key(ns: str, name: str) -> str:
    return f"{_sync(ns)}/ready/{name}"


def turn_key(ns: str, name: str) -> str:
    """Where one end of the control loop is handed the turn by the other (`PairClock`)."""
    return f"{_sync(ns)}/turn/{name}"


def participant_key(ns: str, name: str) -> str:
    """Liveliness token of a participant, declared once it listens to grants and its inputs."""
    return f"{_sync(ns)}/participant/{name}"


@dataclass(frozen=True)
class Grant:
    """Round `round`: run up to `t_ns`, once `expected[key]` samples have come on each key listened to."""

    round: int
    t_ns: int
    expected: dict[str, int]
    end: bool = False
    """No more time: stop."""

    def encode(self) -> bytes:
        return json.dumps({"round": self.round, "t": self.t_ns, "expected": self.expected, "end": self.end}).encode()

    @classmethod
    def decode(cls, data: bytes) -> Grant:
        d = json.loads(data)
        return cls(int(d["round"]), int(d["t"]), {str(k): int(v) for k, v in d["expected"].items()}, bool(d["end"]))


@dataclass(frozen=True)
class Ready:
    """A participant done with round `round`: its samples so far per key, and when it next has work."""

    round: int
    name: str
    published: dict[str, int]
    next_ns: int | None

    def encode(self) -> bytes:
        d = {"round": self.round, "name": self.name, "published": self.published, "next": self.next_ns}
        return json.dumps(d).encode()

    @classmethod
    def decode(cls, data: bytes) -> Ready:
        d = json.loads(data)
        published = {str(k): int(v) for k, v in d["published"].items()}
        return cls(int(d["round"]), str(d["name"]), published, None if d["next"] is None else int(d["next"]))


@dataclass
class Schedule:
    """The owner's decisions: the next grant once every participant is ready with the current round."""

    participants: frozenset[str]
    start_ns: int = SIM_EPOCH_NS
    until_ns: int | None = None
    idle_step_ns: int = 10_000_000
    """How far time moves when no one has anything due (so a run without events still reaches its end)."""
    round: int = 0
    t_ns: int = field(init=False)
    _ready: dict[str, Ready] = field(default_factory=dict)
    _published: dict[str, int] = field(default_factory=dict)
    _deltas: int = 0

    def __post_init__(self) -> None:
        self.t_ns = self.start_ns

    def first(self, own: dict[str, int]) -> Grant:
        return Grant(0, self.t_ns, dict(own))

    def on_ready(self, ready: Ready, own: dict[str, int]) -> Grant | None:
        """The next grant once the round is complete (`own`: the owner's samples per key); else None."""
        if ready.round != self.round or ready.name not in self.participants:
            return None
        self._ready[ready.name] = ready
        if set(self._ready) != self.participants:
            return None
        published: dict[str, int] = dict(own)
        for r in self._ready.values():
            for key, n in r.published.items():
                published[key] = published.get(key, 0) + n
        changed = published != self._published
        self._published = published
        dues = [r.next_ns for r in self._ready.values() if r.next_ns is not None]
        self._ready = {}
        self.round += 1
        previous = self.t_ns
        due = min(dues) if dues else self.t_ns + self.idle_step_ns
        if due <= self.t_ns and changed:  # asked for: someone may react to it at this same instant
            self._deltas += 1
            if self._deltas > MAX_DELTA_ROUNDS:
                raise HilError(f"virtual time is stuck at {self.t_ns} ns: {MAX_DELTA_ROUNDS} rounds without an end")
        else:  # a time already granted, with nothing new, is the next instant
            self._deltas = 0
            self.t_ns = max(self.t_ns + 1, due)
        if self.until_ns is not None and self.t_ns > self.until_ns:
            if previous < self.until_ns:  # the time up to the end is still run
                self.t_ns = self.until_ns
                return Grant(self.round, self.t_ns, published)
            return Grant(self.round, self.until_ns, published, end=True)
        return Grant(self.round, self.t_ns, published)
