"""The controller and the arm within a round (`PairClock`): they hand each other the turn directly, with
a modelled bus delay, by the bus between processes or by a call when one container hosts both."""

from __future__ import annotations

import contextlib
import struct
import threading
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import ClassVar, Final

import zenoh

from hil.simtime.participant import SimClock
from hil.simtime.protocol import PAIR_WINDOW_NS, Grant, turn_key

__all__ = ["HostedEnd", "PairClock", "Turn", "hosting"]


TURNS_HELD: Final = 64
"""Turns a pair clock's channel holds: one at a time is ever outstanding."""


@dataclass(frozen=True)
class Turn:
    """The control loop's turn, handed from one end to the other within round `round`: the sender has
    run up to `t_ns` and published `published` samples per key by then. From the controller, also
    how far the arm may run (`until_ns`, when the controller wakes up anyway) and whether it waits for
    an acknowledgement (else for any state sample)."""

    round: int
    t_ns: int
    published: dict[str, int]
    until_ns: int = 0
    on_ack: bool = True

    # Binary, not JSON like the owner's rounds: two turns cross per probe, thousands a second.
    # round, t_ns, until_ns, on_ack, number of keys; then one int64 count per key; then the keys, NUL-separated.
    _HEADER: ClassVar = struct.Struct("<qqq?H")
    _keys_seen: ClassVar[dict[bytes, tuple[str, ...]]] = {}  # a sender's keys are the same every turn
    _KEY_SETS_HELD: ClassVar = 64

    def encode(self) -> bytes:
        n = len(self.published)
        head = self._HEADER.pack(self.round, self.t_ns, self.until_ns, self.on_ack, n)
        return head + struct.pack(f"<{n}q", *self.published.values()) + "\0".join(self.published).encode()

    @classmethod
    def decode(cls, data: bytes) -> Turn:
        round_, t_ns, until_ns, on_ack, n = cls._HEADER.unpack_from(data)
        counts = struct.unpack_from(f"<{n}q", data, cls._HEADER.size)
        names = data[cls._HEADER.size + 8 * n :]
        keys = cls._keys_seen.get(names)
        if keys is None:
            keys = tuple(names.decode().split("\0")) if n else ()
            if len(keys) != n:
                raise ValueError(f"a turn names {len(keys)} keys for {n} counts")
            if len(cls._keys_seen) >= cls._KEY_SETS_HELD:
                cls._keys_seen.clear()
            cls._keys_seen[names] = keys
        return cls(round_, t_ns, dict(zip(keys, counts, strict=True)), until_ns, on_ack)


class PairClock(SimClock):
    """Virtual time for the two ends of the control loop: the controller (the Clock methods) and the
    arm (`take_turn`, `give_turn`).

    A probe is a command and the pose that answers it; a round through the owner for each would cost
    two more trips over the bus. So within each round of the owner (`PAIR_WINDOW_NS` of virtual time)
    the two hand a turn to each other directly: only one of them runs at a time, and it hands over
    with the count of samples it has published, so the other sees exactly those, however fast the bus
    is. The controller runs until it waits (for a pose, a reference, a period); the arm then runs up
    to the controller's wake-up, or until what the controller waits for has been published and had
    `delay_ns` to reach it, and hands back. A sample is seen `delay_ns` after it was published, so
    neither end can see anything the other publishes later: the run is the same to the byte. The
    owner's rounds keep the trajectory and the recorder in step.
    """

    def __init__(
        self, session: zenoh.Session, ns: str, name: str, peer: str, stop: threading.Event, delay_ns: int = 0
    ) -> None:
        super().__init__(session, ns, name, stop)
        self.local_ns = 0
        """Where this end has run to (within the round granted)."""
        self.delay_ns = delay_ns
        self.acknowledged = True
        """The controller's waits end with the arm's acknowledgement (False: with any state sample)."""
        self._seen: dict[str, int] = {}
        self._turn_pub = session.declare_publisher(
            turn_key(ns, peer), congestion_control=zenoh.CongestionControl.BLOCK, express=True
        )  # sent at once, not held for a batch: the other end waits for it
        # The thread that waits for a turn takes it from the channel itself: no callback to hand it over.
        self._turn_sub = session.declare_subscriber(turn_key(ns, name), zenoh.handlers.FifoChannel(TURNS_HELD))
        self._own_key = turn_key(ns, name)
        self._soon: list[Callable[[], None]] = []
        self._peer = getattr(_hosted, "ends", {}).get(peer)
        """The other end, when this thread runs it too (`hosting`): a hand-over is then a call."""
        threading.Thread(target=self._wake_when_stopped, name=f"{name}-stop", daemon=True).start()

    def _wake_when_stopped(self) -> None:
        """A wait for a turn blocks in the channel: once stopped, an empty sample ends it."""
        self._stop.wait()
        with contextlib.suppress(zenoh.ZError):  # the session is closed already: no one waits
            self._session.put(self._own_key, b"")

    def _begin(self) -> Grant | None:
        if self.grant is None and self.step(None) is not None:
            assert self.grant is not None
            self.local_ns = self.grant.t_ns
        return self.grant

    def soon(self, publish: Callable[[], None]) -> None:
        self._soon.append(publish)

    def _publish_soon(self) -> None:
        """What `soon` holds: after a hand-over, while the other end works, or before a round ends."""
        self.flush()
        for publish in self._soon:
            publish()
        self._soon.clear()

    def _end_round(self) -> bool:
        """Report the round done once this end has run all of it; False when time has ended. A hosted
        other end has run all of it too, and takes the next grant with this one."""
        assert self.grant is not None
        if self._peer is not None:
            self._peer.end_round()
        self._publish_soon()  # every sample of a round is published within it
        ended = self.step(self.grant.t_ns + PAIR_WINDOW_NS) is None
        if self._peer is not None:
            self._peer.next_round()
        return not ended

    def hosted(self, turn: Callable[[Turn], Turn | None], ready: Callable[[], object]) -> HostedEnd:
        """The arm's end as the controller's thread runs it: `turn` for each turn; `ready` waits until
        the arm is set up (it has taken the first grant)."""

        def end_round() -> None:
            ready()
            if self._begin() is not None:
                assert self.grant is not None
                self._publish_soon()
                self._report(self.grant.t_ns + PAIR_WINDOW_NS)

        def next_round() -> None:
            ready()
            self._take_grant()

        return HostedEnd(turn, end_round, next_round)

    def _turn(self, until_ns: int = 0) -> Turn:
        """The turn this end hands over, having run to `local_ns`: what it has published by then."""
        assert self.grant is not None
        self.flush()  # the samples it counts go out before it
        return Turn(self.grant.round, self.local_ns, self._published(), until_ns, self.acknowledged)

    def _hand_over(self, until_ns: int = 0) -> None:
        self._turn_pub.put(self._turn(until_ns).encode())
        self._publish_soon()

    def _take_over(self) -> Turn | None:
        """The other end's turn, once every sample it counts has come; None when stopped."""
        if self._stop.is_set():
            return None
        payload = self._turn_sub.recv().payload.to_bytes()
        if not payload:
            return None
        return self.take(Turn.decode(payload))

    def take(self, turn: Turn) -> Turn | None:
        """Take `turn` from the other end, once every sample it counts has come; None when stopped."""
        if self._begin() is None:
            return None
        with self._lock:
            while self._missing(turn.published):  # they came before it on the same link: rarely waits
                if self._stop.is_set():
                    return None
                self._waiting_for = turn.published
                self._lock.wait(self._poll_s())
            self._waiting_for = None
        self.local_ns = turn.t_ns
        self._seen.update(turn.published)
        for callback in self._on_round:
            callback()
        return turn

    def visible(self, key: str) -> int:
        return max(super().visible(key), self._seen.get(key, 0))

    # The controller's side

    def _run_until(self, deadline_ns: int, event: threading.Event | None) -> bool:
        """Let the arm run until `event` is set or `deadline_ns`; True if stopped or time has ended."""
        if self._begin() is None:
            return True
        while event is None or not event.is_set():
            if self.local_ns >= deadline_ns:
                return False
            assert self.grant is not None
            if self.local_ns >= self.grant.t_ns:
                if not self._end_round():
                    return True
                continue
            until = min(deadline_ns, self.grant.t_ns)
            if self._peer is None:
                self._hand_over(until)
                if self._take_over() is None:
                    return True
                continue
            turn = self._turn(until)
            self._publish_soon()
            back = self._peer.turn(turn)  # the arm runs its turn on this thread
            if back is None or self.take(back) is None:
                return True
        return False

    def now_ns(self) -> int:
        self._begin()
        return self.local_ns

    def sleep_until(self, t_ns: int, stop: threading.Event) -> bool:
        return self._run_until(t_ns, None) or stop.is_set()

    def wait_for(self, event: threading.Event, timeout_s: float) -> bool:
        return self.wait_until(event, self.now_ns() + round(timeout_s * 1e9))

    def wait_until(self, event: threading.Event, t_ns: int) -> bool:
        self._run_until(t_ns, event)
        return event.is_set()

    def idle(self, stop: threading.Event, poll_s: float) -> bool:
        return self._run_until(self.now_ns() + round(poll_s * 1e9), None) or stop.is_set()

    # The arm's side

    def take_turn(self) -> Turn | None:
        """The controller's turn: the commands it counts are here; run up to its `until_ns` at most,
        then `give_turn`. None when time has ended or on stop."""
        if self._begin() is None:
            return None
        assert self.grant is not None
        while self.local_ns >= self.grant.t_ns:
            if not self._end_round():
                return None
        return self._take_over()

    def give_turn(self, t_ns: int) -> None:
        """Hand the turn back, having run up to `t_ns`."""
        self.local_ns = t_ns
        self._hand_over()

    def hand_back(self, t_ns: int) -> Turn:
        """Hosted: the turn to hand back, having run up to `t_ns` (what `give_turn` sends)."""
        self.local_ns = t_ns
        turn = self._turn()
        self._publish_soon()
        return turn


@dataclass(frozen=True)
class HostedEnd:
    """The arm's end of the control loop, run on the controller's thread (`PairClock.hosted`)."""

    turn: Callable[[Turn], Turn | None]
    """Take the controller's turn, run, and give the one it hands back; None when stopped."""
    end_round: Callable[[], None]
    """Report the round done: the controller has run all of it, so the arm has too."""
    next_round: Callable[[], None]
    """Take the next grant, once the controller has taken it."""


_hosted = threading.local()


@contextlib.contextmanager
def hosting(ends: dict[str, HostedEnd]) -> Iterator[None]:
    """Within the block, a pair clock opened on this thread whose peer is in `ends` calls it directly."""
    previous = getattr(_hosted, "ends", {})
    _hosted.ends = {**previous, **ends}
    try:
        yield
    finally:
        _hosted.ends = previous
