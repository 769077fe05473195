"""What a replay publishes and when, free of Zenoh: the selection of a recording's messages by time,
key and service, the renaming into another namespace, and the schedule at a given rate."""

from __future__ import annotations

import fnmatch
import math
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field

from hil.errors import ConfigError
from hil.keys import SERVICE_ROLES, Keys

__all__ = ["SERVICE_ROLES", "RawMessage", "ReplayPlan", "Selected"]


@dataclass(frozen=True)
class RawMessage:
    """One recorded message as it crossed the bus."""

    key: str
    log_time_ns: int
    sequence: int
    payload: bytes


@dataclass(frozen=True)
class Selected:
    """A message to publish `due_s` after the replay started, on `key`."""

    due_s: float
    key: str
    sequence: int
    payload: bytes
    log_time_ns: int


@dataclass(frozen=True)
class ReplayPlan:
    rate: float = 1.0
    """Speed over the recording's own timing; 0 publishes as fast as possible."""
    start_s: float = 0.0
    end_s: float | None = None
    """Seconds from the recording's first message; None to its end."""
    key_globs: tuple[str, ...] = ()
    """Only keys matching one of these shell patterns (empty: every key)."""
    from_ns: str = ""
    to_ns: str | None = None
    """Replay keys under `from_ns` under `to_ns` instead."""
    replace: str | None = None
    """Replay only this service's keys, for the rest of the system to run live."""
    keys: Keys = field(default_factory=Keys)
    """The recording's keys, to find a service's."""
    roles: tuple[tuple[str, str], ...] = ()
    """(recorded key, bus key) of each role, when the recording and the bus name them differently (a
    ROS 2 bag replayed on the hil wire, a recording replayed on the rmw_zenoh wire): only those keys are
    replayed, each on its role's key."""
    restamp: bool = False
    """Shift header stamps into the replay's time (on the replay's clock, scaled by the rate), so that
    live services take the messages as current; payloads otherwise stay byte-identical."""

    def restamped(self, stamp_ns: int, recording_start_ns: int, replay_start_ns: int) -> int:
        """A header stamp moved from the recording's time into the replay's."""
        offset = stamp_ns - recording_start_ns
        return replay_start_ns + (round(offset / self.rate) if self.rate else offset)

    def __post_init__(self) -> None:
        if not (math.isfinite(self.rate) and 0 <= self.rate <= 1000):
            raise ConfigError("rate", f"must be within [0, 1000] (0: as fast as possible), got {self.rate}")
        if not (math.isfinite(self.start_s) and self.start_s >= 0):
            raise ConfigError("start", f"must be a non-negative number of seconds, got {self.start_s}")
        if self.end_s is not None and not (math.isfinite(self.end_s) and self.end_s > self.start_s):
            raise ConfigError("end", f"must be after --start ({self.start_s} s), got {self.end_s}")
        if self.replace is not None and self.replace not in SERVICE_ROLES:
            known = ", ".join(SERVICE_ROLES)
            raise ConfigError("replace", f"unknown service {self.replace!r}; expected one of {known}")

    def wanted(self, key: str) -> bool:
        if self.roles and key not in dict(self.roles):
            return False
        if self.replace is not None and key not in {self.keys.of(r) for r in SERVICE_ROLES[self.replace]}:
            return False
        return not self.key_globs or any(fnmatch.fnmatchcase(key, g) for g in self.key_globs)

    def rename(self, key: str) -> str:
        if self.roles:
            return dict(self.roles).get(key, key)
        if self.to_ns is not None and key.startswith(self.from_ns + "/"):
            return self.to_ns + key[len(self.from_ns) :]
        return key

    def due_ns(self, log_time_ns: int, first_log_time_ns: int) -> int:
        """When a message logged at `log_time_ns` is due after the replay's start, ns: the exact integer
        of `Selected.due_s`, for virtual time."""
        offset = log_time_ns - first_log_time_ns - round(self.start_s * 1e9)
        return 0 if self.rate == 0 else (offset if self.rate == 1 else round(offset / self.rate))

    def schedule(self, messages: Iterable[RawMessage], first_log_time_ns: int) -> Iterator[Selected]:
        """The selected messages, in log-time order, each with its time after the replay's start."""
        start_ns = first_log_time_ns + round(self.start_s * 1e9)
        end_ns = None if self.end_s is None else first_log_time_ns + round(self.end_s * 1e9)
        for m in messages:
            if m.log_time_ns < start_ns or not self.wanted(m.key):
                continue
            if end_ns is not None and m.log_time_ns > end_ns:
                break
            due = 0.0 if self.rate == 0 else (m.log_time_ns - start_ns) * 1e-9 / self.rate
            yield Selected(due, self.rename(m.key), m.sequence, m.payload, m.log_time_ns)
